"""numpy or torch: one spelling for the array code that runs on both.

The particle filter's arrays live either in numpy (float64, the default) or in torch tensors on a
device (float32 or float64). Functions written against :func:`namespace` take both: numpy and
torch share the names used here (``sin``, ``where``, ``clip``, ``arctan2``, ``stack``,
``concatenate``, ``swapaxes``, ``einsum``, ...); what differs (creating arrays, conversion) is
below. torch is never imported here: a tensor can only exist once the caller imported it.
"""
from __future__ import annotations

import sys

import numpy as np

_TENSOR: type | None = None        # torch.Tensor once torch is loaded (the checks are hot)


def torch_module():
    """The torch module when it is loaded, else None."""
    return sys.modules.get("torch")


def _tensor_type() -> type | None:
    global _TENSOR
    if _TENSOR is None:
        torch = sys.modules.get("torch")
        if torch is not None:
            _TENSOR = torch.Tensor
    return _TENSOR


def is_tensor(x) -> bool:
    T = _tensor_type()
    return T is not None and isinstance(x, T)


def namespace(x):
    """``torch`` for a tensor, ``numpy`` for anything else."""
    if type(x) is np.ndarray:
        return np
    return sys.modules["torch"] if is_tensor(x) else np


def as_array(x):
    """A tensor as it is; anything else as a numpy float64 array."""
    if type(x) is np.ndarray and x.dtype == np.float64:
        return x
    return x if is_tensor(x) else np.asarray(x, dtype=np.float64)


def as_arrays(*xs):
    """All numpy float64, or, when any is a tensor, all tensors with the first tensor's dtype and
    device (numpy arguments are copied there)."""
    T = _tensor_type()
    if T is not None:
        like = next((x for x in xs if isinstance(x, T)), None)
        if like is not None:
            return tuple(like_of(x, like) for x in xs)
    return tuple(np.asarray(x, dtype=np.float64) for x in xs)


def like_of(x, like):
    """``x`` as an array of ``like``'s kind (tensor: same dtype and device; else numpy float64)."""
    if not is_tensor(like):
        return np.asarray(to_numpy(x), dtype=np.float64)
    torch = torch_module()
    if not isinstance(x, torch.Tensor):
        x = np.asarray(x, dtype=np.float64)
    return torch.as_tensor(x, dtype=like.dtype, device=like.device)


def to_numpy(x) -> np.ndarray:
    """numpy float64 copy of a tensor (from any device), or ``np.asarray`` of anything else."""
    if is_tensor(x):
        return x.detach().to("cpu").double().numpy()
    return np.asarray(x, dtype=np.float64)


def empty(shape: tuple, like):
    xp = namespace(like)
    return np.empty(shape) if xp is np else xp.empty(shape, dtype=like.dtype, device=like.device)


def zeros(shape: tuple, like):
    xp = namespace(like)
    return np.zeros(shape) if xp is np else xp.zeros(shape, dtype=like.dtype, device=like.device)


def full(shape, value: float, like):
    xp = namespace(like)
    return np.full(shape, value) if xp is np else \
        xp.full(shape if isinstance(shape, tuple) else (shape,), value, dtype=like.dtype,
                device=like.device)


def arange(n: int, like):
    """``0..n-1`` in ``like``'s float dtype (for the resamplers' stratified grids)."""
    xp = namespace(like)
    return np.arange(n, dtype=np.float64) if xp is np else \
        xp.arange(n, dtype=like.dtype, device=like.device)


def eye3(like):
    xp = namespace(like)
    return np.eye(3) if xp is np else xp.eye(3, dtype=like.dtype, device=like.device)


def copy(x):
    return x.clone() if is_tensor(x) else x.copy()


def amax(x, axis: int):
    return namespace(x).amax(x, axis)


def amin(x, axis: int):
    return namespace(x).amin(x, axis)
