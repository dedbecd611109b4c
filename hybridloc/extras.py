"""The optional parts of an install, and the one error that names the missing one.

``pip install hybridloc`` (the core) filters and smooths pose files: gtsam, numpy, scipy,
matplotlib. Images (the CNN frontend, visual odometry, rendering, training) need the ``cnn``
extra, OpenCV and torch: ``pip install "hybridloc[cnn]"``. Modules of the core import those
two only inside the functions that need them, through :func:`require`.
"""
from __future__ import annotations

import importlib
from types import ModuleType

from hybridloc.errors import ConfigError

#: extra -> the modules it brings (import names)
EXTRAS = {"cnn": ("cv2", "torch"), "ray": ("ray",), "viz": ("rerun",), "fast": ("numba",)}


def require(module: str, purpose: str) -> ModuleType:
    """Import ``module``; if it is missing, a :class:`ConfigError` that says which extra
    installs it and what needed it (``purpose``, e.g. "reading images")."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        extra = next((k for k, mods in EXTRAS.items() if module.split(".")[0] in mods), None)
        hint = f'pip install "hybridloc[{extra}]"' if extra else f"pip install {module}"
        raise ConfigError(f"{purpose} needs {module}, which is not installed ({hint})") from e


def require_extra(extra: str, purpose: str) -> None:
    """Every module of ``extra`` (see :data:`EXTRAS`), or the :class:`ConfigError` of
    :func:`require` for the first one missing."""
    for module in EXTRAS[extra]:
        require(module, purpose)
