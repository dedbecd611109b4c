"""The project's own exception types.

Every error raised for bad input names where the problem is (file and line, or frame index)
and what was wrong, so that a user can fix the input without reading a traceback.
"""
from __future__ import annotations

from pathlib import Path


class HybridlocError(Exception):
    """Base class of every error hybridloc raises on purpose."""


class InputError(HybridlocError, ValueError):
    """Bad input data: a file, a line of a file, or a frame of a stream.

    The message reads ``<path>:<line>: <what>`` or ``frame <k>: <what>`` when those are known.
    """

    def __init__(self, message: str, path: str | Path | None = None, line: int | None = None,
                 frame: int | None = None) -> None:
        self.path = None if path is None else str(path)
        self.line = line
        self.frame = frame
        self.reason = message
        where = []
        if self.path is not None:
            where.append(self.path if line is None else f"{self.path}:{line}")
        if frame is not None:
            where.append(f"frame {frame}")
        super().__init__(": ".join(where + [message]) if where else message)


class ConfigError(HybridlocError, ValueError):
    """A configuration value or preset that does not exist or is out of range."""


class BackendError(HybridlocError, RuntimeError):
    """The smoother could not solve (for instance an indeterminate system), with the frame index."""

    def __init__(self, message: str, frame: int | None = None) -> None:
        self.frame = frame
        super().__init__(message if frame is None else f"frame {frame}: {message}")
