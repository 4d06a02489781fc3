"""Registrations become pose factors, fused with odometry in a GTSAM factor graph.

The library: ``measurement`` (a registration -> a pose measurement with its covariance), ``measurement_io``,
``calibration``, ``odometry``, ``graph``, ``metrics``, ``simulate``. The application: ``pipeline`` (refine, fuse
files, demo), ``viz`` (rerun, plots), ``cli`` (the ``g2s`` command).
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("g2s-refine")
except PackageNotFoundError:  # run from a source tree that was not installed
    __version__ = "0+unknown"
