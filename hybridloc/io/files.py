"""Atomic file output: a reader never sees a half-written file.

Each writer writes to a temporary file in the destination folder and renames it over the target
(``os.replace`` is atomic on POSIX within one file system).
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import IO, Any, Callable, Sequence

from hybridloc.errors import InputError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: str | Path, write: Callable[[IO[Any]], object], binary: bool = False
                 ) -> Path:
    """Call ``write(f)`` on a temporary file beside ``path``, then rename it to ``path``. The
    file gets the usual permissions (``0666`` less the umask), not the temporary file's 0600."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        f: IO[Any]
        with (os.fdopen(fd, "wb") if binary else os.fdopen(fd, "w", encoding="utf-8")) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def check_regular_file(path: Path) -> None:
    """Raise :class:`InputError` for a path that exists but is no regular file (a named pipe, a
    socket, a device: reading one could block for ever)."""
    if path.exists() and not path.is_file() and not path.is_dir():
        raise InputError("not a regular file (a pipe, socket or device); give a file", path)


#: A folder holding this file was written by hybridloc (``--overwrite`` may replace it).
OUTPUT_MARKER = "config.toml"


class OutputFolder:
    """A run's output folder, written so that no result is lost or mixed.

    The rule: ``target`` must not be a file, lie under a file, or hold any of ``inputs``
    (whatever ``overwrite`` says); an existing non-empty folder is refused unless
    ``overwrite``, and then only when it is an earlier hybridloc output (it holds
    ``config.toml``). The new output is built in a staging folder beside the target
    (``.<name>.partial-<pid>``, :attr:`path`); :meth:`commit` (after the first run is written)
    replaces the target with it in one rename, so an earlier output stays whole until then,
    and :meth:`abort` (a run that failed before) removes the staging folder: nothing is left.
    After the commit, writes go to the target itself (later runs are added as they finish).
    """

    def __init__(self, target: str | Path, inputs: Sequence[str | Path] = (),
                 overwrite: bool = False) -> None:
        self.check(target, inputs, overwrite)
        self.target = Path(target)
        t = self.target.resolve()
        self.path = t.parent / f".{t.name}.partial-{os.getpid()}"
        if self.path.exists():
            shutil.rmtree(self.path)
        self.path.mkdir(parents=True, mode=0o777)
        self.committed = False

    @staticmethod
    def check(target: str | Path, inputs: Sequence[str | Path] = (),
              overwrite: bool = False) -> None:
        """Raise :class:`InputError` where the rule refuses ``target`` (nothing is written)."""
        t = Path(target).resolve()
        for parent in [t, *t.parents]:
            if parent.exists() and not parent.is_dir():
                raise InputError("--out is a file or lies under a file; give a folder",
                                 parent)
        for inp in inputs:
            ip = Path(inp).resolve()
            if ip == t or t in ip.parents:
                raise InputError(f"--out holds an input of this run ({inp}); write the output "
                                 "elsewhere", target)
        if t.is_dir() and any(t.iterdir()):
            if not overwrite:
                raise InputError("--out is not empty (an earlier output?); give --overwrite "
                                 "to replace it, or another folder", target)
            if not (t / OUTPUT_MARKER).is_file():
                raise InputError(f"--out is not empty and holds no {OUTPUT_MARKER}, so it is "
                                 "no hybridloc output; --overwrite replaces only those", target)

    def commit(self) -> Path:
        """Put the staged output in place of the target (the earlier one removed)."""
        if self.committed:
            return self.path
        t = self.target.resolve()
        old = None
        if t.exists():
            old = t.parent / f".{t.name}.old-{os.getpid()}"
            os.replace(t, old)
        os.replace(self.path, t)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        self.path = t
        self.committed = True
        return t

    def abort(self) -> None:
        """Remove the staging folder of a run that did not commit."""
        if not self.committed:
            shutil.rmtree(self.path, ignore_errors=True)


def write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically."""
    return atomic_write(path, lambda f: f.write(text))


def write_json(path: str | Path, obj: Any) -> Path:
    """Write ``obj`` as indented JSON atomically (NaN is written as null)."""
    return write_text(path, json.dumps(_json_safe(obj), indent=2, allow_nan=False) + "\n")


def _json_safe(obj: Any) -> Any:
    import math

    import numpy as np
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return None if not math.isfinite(v) else v
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj
