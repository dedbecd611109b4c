"""hybridloc: monocular camera localization from CNN pose estimates, refined by an SE(3)
particle filter and smoothed by a sliding-window iSAM2 factor graph.

The centre is :class:`hybridloc.Localizer` (one frame in, its causal pose and covariance out;
:mod:`hybridloc.app.localizer`), fed :class:`hybridloc.Frame` values. Layers: see
docs/ARCHITECTURE.md.

Poses are camera-to-world ``(R, t)``; tangent vectors and covariances use gtsam's
``[rotation, translation]`` body-frame chart everywhere (see :mod:`hybridloc.lie.geometry`).
"""
from __future__ import annotations

from hybridloc.errors import BackendError, ConfigError, HybridlocError, InputError
from hybridloc.io.trajectory import Trajectory, read_trajectory, write_tum

__version__ = "0.1.0"

__all__ = ["BackendError", "ConfigError", "Frame", "HybridlocError", "InputError", "Localizer",
           "Trajectory", "read_trajectory", "write_tum", "__version__"]


def __getattr__(name: str):
    """``hybridloc.Localizer`` and ``hybridloc.Frame``, loaded on first use (they bring gtsam,
    the filter and the smoothers; ``import hybridloc`` alone stays light)."""
    if name in ("Localizer", "Frame"):
        from hybridloc.app import localizer
        return getattr(localizer, name)
    raise AttributeError(f"module 'hybridloc' has no attribute {name!r}")
