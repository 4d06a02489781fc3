"""Which real-world effects a town is made with: generator version 3's, each one switchable for ablation.

Version 2 towns have none of them; version 3 towns have all unless switched off (``g2s synth --without NAME``).
Each effect lives in the module named beside it and draws from its own seeded stream, so switching one off leaves
the others' draws unchanged.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass, fields, replace

#: The generator versions ``g2s synth`` writes.
GENERATOR_VERSIONS: tuple[int, ...] = (2, 3)


@dataclass(frozen=True)
class WorldEffects:
    """The switches of generator version 3's effects (``True``: the town has it)."""

    relief: bool = True  # an off-nadir satellite: roofs, canopies and cars lean, facades show (relief.py)
    satellite_day: bool = True  # the satellite's other day: materials, markings, patches, cars (satellite_day.py)
    real_camera: bool = True  # white balance, clipping, motion blur, noise and JPEG of a car's camera (real_camera.py)
    occluders: bool = True  # a vehicle close ahead of the camera for stretches of the drive (occluders.py)
    street_furniture: bool = True  # poles, signs, bollards, fences, hedges, shelters by the road (street_furniture.py)
    suspension: bool = True  # the body pitches and rolls as it accelerates, turns and rides the road (suspension.py)
    terrain: bool = True  # hills, grades, crowned roads and kerbs with height under everything (terrain.py)
    road_variety: bool = True  # longer blocks; markings and surfaces that change along a road (ground_texture.py)

    @staticmethod
    def names() -> tuple[str, ...]:
        return tuple(f.name for f in fields(WorldEffects))

    @staticmethod
    def for_version(version: int) -> WorldEffects:
        """Version 3: every effect; version 2: none."""
        if version not in GENERATOR_VERSIONS:
            raise ValueError(f"generator version {version}: expected one of {', '.join(map(str, GENERATOR_VERSIONS))}")
        on = version >= 3
        return WorldEffects(**{n: on for n in WorldEffects.names()})

    def without(self, names: Iterable[str]) -> WorldEffects:
        """These effects switched off; an unknown name raises ``ValueError`` naming the known ones."""
        names = list(names)
        unknown = [n for n in names if n not in self.names()]
        if unknown:
            raise ValueError(f"unknown world effect {', '.join(unknown)}: expected any of {', '.join(self.names())}")
        return replace(self, **{n: False for n in names})

    def as_dict(self) -> dict[str, bool]:
        return asdict(self)
