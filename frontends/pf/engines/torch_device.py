"""Where the particle filter's arrays live: numpy float64 on the CPU (the default) or torch
tensors on a device (``cpu``, ``cuda``, ``cuda:1``, ...) in float32 or float64.

:class:`TorchRandom` draws with a seeded ``torch.Generator`` on the device and offers the few
``numpy.random.Generator`` calls the filter makes, so the filter's code is the same for both.
The same seed gives the same run on one backend and device; numpy and torch draw different
numbers, so their runs agree in distribution, not sample by sample.
"""
from __future__ import annotations

import numpy as np

from hybridloc.errors import ConfigError

DTYPES = ("float64", "float32")


def torch_device(device: str, dtype: str):
    """``(torch, torch.device, torch dtype)``, or :class:`ConfigError` saying what is missing."""
    try:
        import torch
    except ImportError as e:                      # pragma: no cover - torch is a dependency
        raise ConfigError("engine 'torch' needs torch installed") from e
    if dtype not in DTYPES:
        raise ConfigError(f"dtype must be one of {DTYPES}, got {dtype!r}")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ConfigError(f"unknown torch device {device!r}: {e}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {device!r} asked for, but torch sees no CUDA GPU here "
                          f"(torch {torch.__version__}); use device = \"cpu\"")
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"device {device!r}: only cpu and cuda devices are supported")
    return torch, dev, getattr(torch, dtype)


class TorchRandom:
    """numpy-Generator-like draws (``normal``, ``uniform``, ``random``, ``choice``) as tensors
    on ``device`` in ``dtype``, from a ``torch.Generator`` seeded with ``seed``."""

    def __init__(self, seed: int | None, device: str = "cpu", dtype: str = "float64") -> None:
        self.torch, self.device, self.dtype = torch_device(device, dtype)
        self.gen = self.torch.Generator(device=self.device)
        if seed is None:
            self.gen.seed()
        else:
            self.gen.manual_seed(int(seed))

    def _size(self, size) -> tuple:
        return (size,) if isinstance(size, (int, np.integer)) else tuple(size)

    def normal(self, loc: float = 0.0, scale: float = 1.0, size=()):
        x = self.torch.randn(self._size(size), generator=self.gen, device=self.device,
                             dtype=self.dtype)
        return x if (loc == 0.0 and scale == 1.0) else loc + scale * x

    def random(self, size=None):
        return self.torch.rand(() if size is None else self._size(size), generator=self.gen,
                               device=self.device, dtype=self.dtype)

    def uniform(self, low: float = 0.0, high: float = 1.0, size=()):
        return low + (high - low) * self.random(size)

    def choice(self, n: int, size: int, replace: bool = False):
        if replace:
            return self.torch.randint(n, (size,), generator=self.gen, device=self.device)
        return self.torch.randperm(n, generator=self.gen, device=self.device)[:size]
