"""What a refinement looks like: rerun recordings (``rerun``), plots (``plots``), frames rendered from a recording
(``render_recording``)."""

from fusion.viz.rerun import NullRecorder, RerunRecorder, entity_paths, heat, similarity_overlay

__all__ = ["NullRecorder", "RerunRecorder", "entity_paths", "heat", "similarity_overlay"]
