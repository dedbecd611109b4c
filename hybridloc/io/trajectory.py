"""Trajectories and their file formats.

A :class:`Trajectory` holds N camera-to-world poses (``R (N,3,3)``, ``t (N,3)``, metres), their
timestamps (seconds, strictly increasing within a segment), optional frame names, and a segment
id per frame (a new segment starts a new trajectory, as a new ``seq-XX`` of 7-Scenes does).

Formats read and written here:

* TUM: ``timestamp tx ty tz qx qy qz qw`` per line, ``#`` comments, camera-to-world, xyzw.
* ``.npy``: a stack ``(N, 4, 4)`` of camera-to-world matrices (no timestamps: frame k at k s).
* 7-Scenes pose files: ``frame-NNNNNN.pose.txt``, one 4x4 camera-to-world matrix each.
* COLMAP-style lists: ``name qw qx qy qz tx ty tz [extra ...]``, **world-to-camera**
  (``p_cam = R(q) p_world + t``), inverted here to camera-to-world. Names like
  ``seq-03/frame-000226.color.png`` (7-Scenes) or ``seq2/frame00001.png`` (Cambridge
  Landmarks) give the segment (the sequence) and the time (frame / 30 Hz, each sequence
  :data:`SEQUENCE_SPAN` s after the one before); frames are sorted by (sequence, frame).
* COLMAP models: ``images.txt``, ``images.bin`` or a model folder holding one
  (:mod:`hybridloc.io.colmap_model`), world-to-camera, names as for the lists.
* EuRoC / ASL ``data.csv``: ``timestamp [ns], p_x, p_y, p_z, q_w, q_x, q_y, q_z, ...``.
* KITTI poses: 12 numbers per line, the row-major 3x4 camera-to-world matrix ``[R | t]``; no
  timestamps: from a ``times.txt`` (one time in seconds per line; given, or beside the pose
  file), else frame / ``rate`` Hz (:data:`KITTI_HZ` by default).

Every loader raises :class:`~hybridloc.errors.InputError` naming the file and line.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from hybridloc.errors import InputError
from hybridloc.io import colmap_model
from hybridloc.io.files import atomic_write, check_regular_file
from hybridloc.lie.geometry import (
    Array,
    as_matrix,
    inverse,
    matrix_to_quat_xyzw,
    project_to_so3,
    quat_wxyz_to_matrix,
    quat_xyzw_to_matrix,
)

#: Largest allowed ``max |R^T R - I|`` for a matrix read from a file to count as a rotation.
ORTHONORMAL_TOL = 1e-6
#: Largest allowed ``| |q| - 1 |`` for a quaternion read from a file (it is then normalized).
QUATERNION_NORM_TOL = 1e-2
#: Frame rate of 7-Scenes sequences, used to turn frame numbers into timestamps.
SEVEN_SCENES_HZ = 30.0
#: Seconds between the time origins of consecutive sequences of a named-frame list (7-Scenes,
#: Cambridge): sequence s, frame f is at ``s * SEQUENCE_SPAN + f / 30 Hz``, so that times
#: increase over the whole stream (a TUM file written from it reads back, and evo associates
#: it) while any two lists of the same frames get the same times.
SEQUENCE_SPAN = 1e4
#: Frame rate of KITTI odometry sequences: the times of a pose file without ``times.txt``.
KITTI_HZ = 10.0


@dataclass
class Trajectory:
    """N poses, camera-to-world: ``R (N,3,3)``, ``t (N,3)``, ``timestamps (N,)`` in seconds.

    ``names`` (optional) are per-frame labels (image names); ``segments (N,)`` integer ids, a
    change of id marks the start of a new trajectory.
    """

    timestamps: Array
    R: Array
    t: Array
    names: list[str] | None = None
    segments: np.ndarray = field(default=None)  # type: ignore[arg-type]

    def __post_init__(self) -> None:
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        self.R = np.asarray(self.R, dtype=np.float64).reshape(-1, 3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(-1, 3)
        n = len(self.timestamps)
        if self.segments is None:
            self.segments = np.zeros(n, dtype=np.int64)
        self.segments = np.asarray(self.segments, dtype=np.int64).reshape(-1)
        if not (len(self.R) == len(self.t) == n == len(self.segments)):
            raise ValueError(f"inconsistent lengths: {n} timestamps, {len(self.R)} rotations, "
                             f"{len(self.t)} translations, {len(self.segments)} segment ids")
        if self.names is not None and len(self.names) != n:
            raise ValueError(f"{len(self.names)} names for {n} poses")

    def __len__(self) -> int:
        return len(self.timestamps)

    @classmethod
    def from_matrices(cls, T: Array, timestamps: Array | None = None, **kw) -> "Trajectory":
        """From ``(N, 4, 4)`` camera-to-world matrices; timestamps default to 0, 1, 2, ... s."""
        T = np.asarray(T, dtype=np.float64)
        ts = np.arange(len(T), dtype=np.float64) if timestamps is None else timestamps
        return cls(ts, T[:, :3, :3], T[:, :3, 3], **kw)

    def matrices(self) -> Array:
        """``(N, 4, 4)`` camera-to-world matrices."""
        return as_matrix(self.R, self.t)

    def subset(self, idx: Sequence[int] | np.ndarray) -> "Trajectory":
        """The poses at ``idx`` (an index array or boolean mask), in that order."""
        idx = np.asarray(idx)
        if idx.dtype == bool:
            idx = np.flatnonzero(idx)
        names = None if self.names is None else [self.names[i] for i in idx]
        return Trajectory(self.timestamps[idx], self.R[idx], self.t[idx], names, self.segments[idx])

    def segment_starts(self) -> np.ndarray:
        """Boolean (N,): True where a new trajectory starts (frame 0 and each change of segment)."""
        s = np.ones(len(self), dtype=bool)
        s[1:] = self.segments[1:] != self.segments[:-1]
        return s


# ------------------------------------------------------------------------------ validation

def check_rotations(R: Array, path: str | Path, lines: Sequence[int | None] | None = None,
                    project: bool = False, what: str = "rotation") -> Array:
    """Raise :class:`InputError` at the first matrix that is not a rotation within
    :data:`ORTHONORMAL_TOL`; with ``project=True``, project every matrix onto SO(3) instead."""
    R = np.asarray(R, dtype=np.float64)
    if project:
        return project_to_so3(R)
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(-2, -1))
    det = np.linalg.det(R)
    bad = np.flatnonzero((err > ORTHONORMAL_TOL) | (det < 0))
    if len(bad):
        k = int(bad[0])
        line = None if lines is None else lines[k]
        raise InputError(f"{what} {k} is not orthonormal (max |R^T R - I| = {err[k]:.2e}, "
                         f"det = {det[k]:.6f}, tolerance {ORTHONORMAL_TOL:g}); "
                         f"pass project=True to project it onto SO(3)", path, line)
    return R


def _check_times(ts: Array, segments: np.ndarray, path: str | Path, lines: Sequence[int]) -> None:
    same = segments[1:] == segments[:-1]
    bad = np.flatnonzero(same & (np.diff(ts) <= 0))
    if len(bad):
        k = int(bad[0]) + 1
        kind = "duplicate" if ts[k] == ts[k - 1] else "decreasing"
        raise InputError(f"{kind} timestamp {ts[k]!r} (previous {ts[k - 1]!r})", path, lines[k])


#: A comment line that starts a segment (a sequence) in hybridloc's TUM files; other readers
#: (evo) skip it as a comment.
_SEGMENT_MARK = re.compile(r"#\s*segment\s+(-?\d+)\s*$")


def _data_lines(path: Path, marks: list[int] | None = None) -> list[tuple[int, list[str]]]:
    """(line number, fields) of every data line; ``marks``, when given, receives each data
    line's segment id from the ``# segment N`` comments above it (0 before any)."""
    check_regular_file(path)
    try:
        text = path.read_text(encoding="utf-8-sig")      # a byte order mark is dropped
    except FileNotFoundError:
        raise InputError("file not found", path) from None
    except IsADirectoryError:
        raise InputError("is a directory, expected a file", path) from None
    except UnicodeDecodeError as e:
        raise InputError(f"not a text file ({e.reason})", path) from None
    rows = []
    segment = 0
    for i, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if s.startswith("#"):
            m = _SEGMENT_MARK.match(s)
            if m:
                segment = int(m.group(1))
        elif s:
            rows.append((i, s.replace(",", " ").split()))
            if marks is not None:
                marks.append(segment)
    if not rows:
        raise InputError("empty file (no data lines)", path)
    return rows


def _floats(fields: list[str], path: Path, line: int, first_col: int = 1) -> list[float]:
    out = []
    for j, f in enumerate(fields):
        try:
            v = float(f)
        except ValueError:
            raise InputError(f"column {j + first_col}: {f!r} is not a number", path, line) from None
        if not math.isfinite(v):
            raise InputError(f"column {j + first_col}: {f!r} is not finite", path, line)
        out.append(v)
    return out


def _quats(q: Array, path: Path, lines: Sequence[int]) -> None:
    norm = np.linalg.norm(q, axis=-1)
    bad = np.flatnonzero(np.abs(norm - 1) > QUATERNION_NORM_TOL)
    if len(bad):
        k = int(bad[0])
        what = "zero norm" if norm[k] < 1e-12 else f"norm {norm[k]:.6g}"
        raise InputError(f"quaternion of {what} (allowed |norm - 1| <= {QUATERNION_NORM_TOL:g})",
                         path, lines[k])


# ------------------------------------------------------------------------------------- TUM

def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM trajectory file (``timestamp tx ty tz qx qy qz qw``, camera-to-world); a
    ``# segment N`` comment (as :func:`format_tum` writes) starts segment N."""
    path = Path(path)
    marks: list[int] = []
    rows = _data_lines(path, marks)
    lines = [i for i, _ in rows]
    vals = []
    for i, f in rows:
        if len(f) != 8:
            raise InputError(f"{'too few' if len(f) < 8 else 'too many'} columns: {len(f)}, "
                             "expected 8 (timestamp tx ty tz qx qy qz qw)", path, i)
        vals.append(_floats(f, path, i))
    a = np.array(vals)
    _quats(a[:, 4:8], path, lines)
    seg = np.array(marks, dtype=np.int64)
    _check_times(a[:, 0], seg, path, lines)
    return Trajectory(a[:, 0], quat_xyzw_to_matrix(a[:, 4:8]), a[:, 1:4], segments=seg)


def read_euroc(path: str | Path) -> Trajectory:
    """Read an EuRoC / ASL ``data.csv`` (``timestamp [ns], p_x, p_y, p_z, q_w, q_x, q_y, q_z
    [, more columns]``, body-to-world): timestamps in seconds, quaternions ``w`` first."""
    path = Path(path)
    rows = _data_lines(path)
    lines = [i for i, _ in rows]
    vals = []
    for i, f in rows:
        if len(f) < 8:
            raise InputError(f"too few columns: {len(f)}, expected at least 8 (timestamp [ns] "
                             "p_x p_y p_z q_w q_x q_y q_z)", path, i)
        vals.append(_floats(f[:8], path, i))
    a = np.array(vals)
    _quats(a[:, 4:8], path, lines)
    ts = a[:, 0] * 1e-9
    _check_times(ts, np.zeros(len(a), dtype=np.int64), path, lines)
    return Trajectory(ts, quat_wxyz_to_matrix(a[:, 4:8]), a[:, 1:4])


def format_tum(traj: Trajectory, precision: int = 9, time_precision: int = 6) -> str:
    """TUM text of ``traj``; quaternions with ``w >= 0``. A trajectory of several segments
    (sequences) has a ``# segment N`` comment before each one's first line (read back by
    :func:`read_tum`; other readers skip it)."""
    q = matrix_to_quat_xyzw(traj.R)
    a = np.concatenate([traj.t, q], axis=1)
    f = " ".join([f"%.{precision}f"] * 7)
    seg = traj.segments
    marked = bool((seg != 0).any())
    starts = set(np.flatnonzero(np.r_[True, seg[1:] != seg[:-1]]).tolist()) if marked else set()
    body = []
    for k, (ts, row) in enumerate(zip(traj.timestamps, a)):
        if k in starts:
            body.append(f"# segment {int(seg[k])}")
        body.append(f"{ts:.{time_precision}f} " + (f % tuple(row)))
    return "# timestamp tx ty tz qx qy qz qw\n" + "\n".join(body) + "\n"


def write_tum(path: str | Path, traj: Trajectory, precision: int = 9, time_precision: int = 6
              ) -> Path:
    """Write ``traj`` as a TUM file atomically (camera-to-world, xyzw, ``precision`` decimals)."""
    text = format_tum(traj, precision, time_precision)
    return atomic_write(path, lambda f: f.write(text))


# ------------------------------------------------------------------------------------- .npy

NPY_MAGIC = b"\x93NUMPY"


def load_npy_array(path: Path) -> np.ndarray:
    """An array from a ``.npy`` file, never through pickle; :class:`InputError` naming the file
    for a missing one, a text file (no NumPy header) or a corrupt one."""
    check_regular_file(path)
    try:
        with open(path, "rb") as f:
            magic = f.read(len(NPY_MAGIC))
    except FileNotFoundError:
        raise InputError("file not found", path) from None
    except IsADirectoryError:
        raise InputError("is a directory, expected a .npy file", path) from None
    if magic != NPY_MAGIC:
        raise InputError("not a .npy file (no NumPy header; a text trajectory? give --format "
                         "tum or colmap)", path)
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise InputError(f"not a readable .npy array ({e})", path) from None


def read_npy(path: str | Path, project: bool = False) -> Trajectory:
    """Read an ``(N, 4, 4)`` stack of camera-to-world matrices; frame k gets timestamp k s."""
    path = Path(path)
    T = load_npy_array(path)
    if T.dtype.kind not in "fiu":
        raise InputError(f"an array of {T.dtype}, expected numbers (float)", path)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise InputError(f"shape {T.shape} is not (N, 4, 4)", path)
    if len(T) == 0:
        raise InputError("empty array (N = 0)", path)
    T = T.astype(np.float64)
    bad = np.flatnonzero(~np.isfinite(T).all(axis=(1, 2)))
    if len(bad):
        raise InputError(f"matrix {bad[0]} has NaN or inf", path)
    bad = np.flatnonzero(np.abs(T[:, 3] - [0, 0, 0, 1]).max(axis=1) > 1e-9)
    if len(bad):
        raise InputError(f"matrix {bad[0]} has last row {T[bad[0], 3].tolist()}, expected "
                         "[0, 0, 0, 1]", path)
    R = check_rotations(T[:, :3, :3], path, project=project, what="matrix")
    return Trajectory(np.arange(len(T), dtype=np.float64), R, T[:, :3, 3])


def write_npy(path: str | Path, traj: Trajectory) -> Path:
    """Write the ``(N, 4, 4)`` camera-to-world stack atomically."""
    T = traj.matrices()
    return atomic_write(path, lambda f: np.save(f, T), binary=True)


# ---------------------------------------------------------------------------------- 7-Scenes

#: ``seq-XX/frame-NNNNNN`` (7-Scenes) or ``seqN/frameNNNNN`` (Cambridge Landmarks).
_FRAME = re.compile(r"(?:seq-?(\d+)/)?frame-?(\d+)")


def read_7scenes_pose(path: str | Path, project: bool = False) -> tuple[Array, Array]:
    """One 7-Scenes ``frame-NNNNNN.pose.txt`` (4x4 camera-to-world) -> ``(R, t)``."""
    path = Path(path)
    rows = _data_lines(path)
    if len(rows) != 4 or any(len(f) != 4 for _, f in rows):
        raise InputError(f"expected a 4x4 matrix (4 lines of 4 numbers), got "
                         f"{[len(f) for _, f in rows]} numbers per line", path)
    T = np.array([_floats(f, path, i) for i, f in rows])
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-6:
        raise InputError(f"last row {T[3].tolist()} is not [0, 0, 0, 1]", path, rows[3][0])
    R = check_rotations(T[None, :3, :3], path, project=project)[0]
    return R, T[:3, 3]


def read_7scenes_folder(path: str | Path, project: bool = False) -> Trajectory:
    """All ``seq-XX/frame-NNNNNN.pose.txt`` (or ``frame-*.pose.txt``) below ``path``, in order.

    Timestamps are frame numbers / 30 Hz (:func:`named_frame_time`); the segment is the
    sequence number.
    """
    path = Path(path)
    files = sorted(path.glob("seq-*/frame-*.pose.txt")) or sorted(path.glob("frame-*.pose.txt"))
    if not files:
        raise InputError("no frame-NNNNNN.pose.txt files found", path)
    Rs, ts, names, seg = [], [], [], []
    stamps: list[float] = []
    for f in files:
        R, t = read_7scenes_pose(f, project)
        rel = f.relative_to(path).as_posix()
        m = _FRAME.search(rel)
        Rs.append(R)
        ts.append(t)
        names.append(rel)
        seg.append(int(m.group(1)) if m and m.group(1) else 0)
        stamps.append(named_frame_time(seg[-1], int(m.group(2)), f) if m
                      else len(stamps) / SEVEN_SCENES_HZ)
    return Trajectory(np.array(stamps), np.array(Rs), np.array(ts), names, np.array(seg))


# ------------------------------------------------------------------------------ COLMAP lists

def named_frame_time(sequence: int, frame: int, path: str | Path | None = None,
                     line: int | None = None) -> float:
    """The time (s) of frame ``frame`` of sequence ``sequence`` (30 Hz, one
    :data:`SEQUENCE_SPAN` per sequence)."""
    t = frame / SEVEN_SCENES_HZ
    if not t < SEQUENCE_SPAN:
        raise InputError(f"frame number {frame} too large for a sequence (at most "
                         f"{int(SEQUENCE_SPAN * SEVEN_SCENES_HZ) - 1})", path, line)
    return sequence * SEQUENCE_SPAN + t


def _names_order(names: Sequence[str], path: Path, lines: Sequence[int]
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(order, timestamps, segments) of named frames: sorted by (sequence, frame) parsed from
    the names; an unparsed name keeps its place (time = its index)."""
    seen: dict[str, int] = {}
    for n, i in zip(names, lines):
        if n in seen:
            raise InputError(f"duplicate image name {n!r} (first on line {seen[n]})", path, i)
        seen[n] = i
    seg, stamps = [], []
    for k, (n, i) in enumerate(zip(names, lines)):
        m = _FRAME.search(n)
        seg.append(int(m.group(1)) if m and m.group(1) else 0)
        stamps.append(named_frame_time(seg[-1], int(m.group(2)), path, i) if m else float(k))
    order = np.lexsort((np.array(stamps), np.array(seg)))
    return order, np.array(stamps)[order], np.array(seg, dtype=np.int64)[order]


def _world_to_camera(names: list[str], q_wxyz: np.ndarray, t: np.ndarray, lines: list[int],
                     path: Path) -> Trajectory:
    _quats(q_wxyz, path, lines)
    order, stamps, seg = _names_order(names, path, lines)
    R, tc = inverse(quat_wxyz_to_matrix(q_wxyz[order]), t[order])
    return Trajectory(stamps, R, tc, [names[k] for k in order], seg)


def read_colmap_list(path: str | Path) -> Trajectory:
    """``name qw qx qy qz tx ty tz [extra...]`` world-to-camera lines -> camera-to-world poses.

    Sorted by (sequence, frame) parsed from the name (``seq-XX/frame-NNNNNN`` or
    ``seqN/frameNNNNN``); timestamps :func:`named_frame_time`, segments the sequence number. Extra
    columns (focal length, scores) are ignored.
    """
    path = Path(path)
    rows = _data_lines(path)
    names, vals, lines = [], [], []
    for i, f in rows:
        if len(f) < 8:
            raise InputError(f"too few columns: {len(f)}, expected at least 8 "
                             "(name qw qx qy qz tx ty tz)", path, i)
        names.append(f[0])
        vals.append(_floats(f[1:8], path, i, first_col=2))
        lines.append(i)
    a = np.array(vals)
    return _world_to_camera(names, a[:, :4], a[:, 4:7], lines, path)


def read_colmap_model(path: str | Path) -> Trajectory:
    """A COLMAP model's ``images.txt`` / ``images.bin`` (or the folder holding one) ->
    camera-to-world poses, named, sorted and segmented as :func:`read_colmap_list` does."""
    rec = colmap_model.read_images(path)
    return _world_to_camera(rec.names, rec.q, rec.t, rec.lines, colmap_model.model_file(path))


# ------------------------------------------------------------------------------------ KITTI

def kitti_times_path(path: str | Path) -> Path | None:
    """The ``times.txt`` of a KITTI pose file: ``<stem>_times.txt`` or ``times.txt`` beside it
    (None when neither exists)."""
    p = Path(path)
    for c in (p.with_name(f"{p.stem}_times.txt"), p.with_name("times.txt")):
        if c.is_file():
            return c
    return None


def read_kitti(path: str | Path, times: str | Path | None = None, rate: float | None = None
               ) -> Trajectory:
    """A KITTI pose file (12 numbers per line: ``r11 r12 r13 tx r21 r22 r23 ty r31 r32 r33 tz``,
    camera-to-world). Timestamps: ``times`` (one per line, seconds), else a ``times.txt``
    beside the file (:func:`kitti_times_path`), else frame / ``rate`` Hz (default
    :data:`KITTI_HZ`)."""
    path = Path(path)
    rows = _data_lines(path)
    vals = []
    for i, f in rows:
        if len(f) != 12:
            raise InputError(f"{len(f)} numbers, expected 12 (a row-major 3x4 [R | t])", path, i)
        vals.append(_floats(f, path, i))
    T = np.array(vals).reshape(-1, 3, 4)
    lines = [i for i, _ in rows]
    R = check_rotations(T[:, :, :3], path, lines)
    if times is None and rate is None:
        times = kitti_times_path(path)
    if times is not None:
        trows = _data_lines(Path(times))
        if len(trows) != len(T):
            raise InputError(f"{len(trows)} times for {len(T)} poses in {path}", times)
        ts = np.array([_floats(f[:1], Path(times), i)[0] for i, f in trows])
        _check_times(ts, np.zeros(len(ts), dtype=np.int64), Path(times), [i for i, _ in trows])
    else:
        hz = KITTI_HZ if rate is None else float(rate)
        if not hz > 0:
            raise InputError(f"frame rate must be > 0, got {rate}", path)
        ts = np.arange(len(T)) / hz
    return Trajectory(ts, R, T[:, :, 3])


def write_kitti(path: str | Path, traj: Trajectory) -> Path:
    """Write a KITTI pose file (12 numbers per line, camera-to-world; times not written)."""
    M = np.concatenate([traj.R, traj.t[:, :, None]], axis=2).reshape(-1, 12)
    text = "\n".join(" ".join(f"{x:.9e}" for x in row) for row in M) + "\n"
    return atomic_write(path, lambda f: f.write(text))


def write_colmap_list(path: str | Path, traj: Trajectory) -> Path:
    """Write ``name qw qx qy qz tx ty tz`` world-to-camera lines (needs ``traj.names``)."""
    if traj.names is None:
        raise ValueError("a COLMAP-style list needs frame names")
    Rcw, tcw = inverse(traj.R, traj.t)
    q = matrix_to_quat_xyzw(Rcw)
    lines = [f"{n} {qq[3]:.9f} {qq[0]:.9f} {qq[1]:.9f} {qq[2]:.9f} {tt[0]:.9f} {tt[1]:.9f} "
             f"{tt[2]:.9f}" for n, qq, tt in zip(traj.names, q, tcw)]
    return atomic_write(path, lambda f: f.write("\n".join(lines) + "\n"))


# ----------------------------------------------------------------------- format detection

FORMATS = ("tum", "npy", "7scenes", "colmap", "colmap-model", "euroc", "kitti")


def _is_euroc(path: Path, rows: list[tuple[int, list[str]]]) -> bool:
    """EuRoC / ASL ``data.csv``: a ``#timestamp [ns]`` header, or integer nanosecond stamps
    (since 1970, above 1e15) in a comma-separated file."""
    with open(path, encoding="utf-8-sig", errors="replace") as f:
        head = f.readline()
    if head.startswith("#") and "[ns]" in head:
        return True
    first = rows[0][1]
    return "," in head and first[0].isdigit() and len(first[0]) >= 16


def detect_format(path: str | Path) -> str:
    """Guess the format of ``path``: ``npy`` by suffix (or by its NumPy header),
    ``colmap-model`` for ``images.bin``, ``images.txt`` or a folder holding one, ``7scenes`` for
    another folder or a 4x4 pose file, ``euroc`` for an EuRoC/ASL ``data.csv`` (nanosecond
    stamps, ``w x y z`` quaternions), ``colmap`` when the first column is a name, ``kitti`` for
    12 numbers per line, else ``tum`` (8 per line)."""
    path = Path(path)
    if path.is_dir():
        if any((path / n).is_file() for n in colmap_model.MODEL_FILES):
            return "colmap-model"
        return "7scenes"
    if path.name in colmap_model.MODEL_FILES:
        return "colmap-model"
    if not path.exists():
        raise InputError("file not found", path)
    check_regular_file(path)
    with open(path, "rb") as f:
        if f.read(len(NPY_MAGIC)) == NPY_MAGIC:
            return "npy"
    if path.suffix == ".npy":
        return "npy"                        # read_npy says what is wrong with it
    rows = _data_lines(path)
    if _is_euroc(path, rows):
        return "euroc"
    first = rows[0][1]
    try:
        float(first[0])
    except ValueError:
        return "colmap"
    if len(rows) == 4 and all(len(f) == 4 for _, f in rows):
        return "7scenes"
    if all(len(f) == 12 for _, f in rows[:10]):
        return "kitti"
    return "tum"


def read_trajectory(path: str | Path, fmt: str | None = None, project: bool = False,
                    times: str | Path | None = None, rate: float | None = None) -> Trajectory:
    """Read any supported format (``fmt`` in :data:`FORMATS`, detected when None); ``times``
    and ``rate``: the timestamps of a KITTI file (see :func:`read_kitti`)."""
    fmt = fmt or detect_format(path)
    if fmt == "kitti":
        return read_kitti(path, times, rate)
    if fmt == "colmap-model":
        return read_colmap_model(path)
    if fmt == "tum":
        return read_tum(path)
    if fmt == "npy":
        return read_npy(path, project)
    if fmt == "colmap":
        return read_colmap_list(path)
    if fmt == "euroc":
        return read_euroc(path)
    if fmt == "7scenes":
        p = Path(path)
        if p.is_dir():
            return read_7scenes_folder(p, project)
        R, t = read_7scenes_pose(p, project)
        return Trajectory(np.zeros(1), R[None], t[None], [p.name])
    raise InputError(f"unknown trajectory format {fmt!r}; expected one of {', '.join(FORMATS)}",
                     path)


# ----------------------------------------------------------------------------- association

def associate(stamps_a: Array, stamps_b: Array, max_diff: float = 0.01, offset_b: float = 0.0
              ) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j) matching each ``stamps_a[i]`` to its nearest ``stamps_b[j] + offset_b``
    with ``|difference| <= max_diff`` (seconds), like evo's ``associate_trajectories``.

    Both arrays must be sorted. Returns two index arrays of equal length, increasing in i.
    """
    a = np.asarray(stamps_a, dtype=np.float64)
    b = np.asarray(stamps_b, dtype=np.float64) + offset_b
    if len(b) == 0 or len(a) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    j = np.clip(np.searchsorted(b, a), 1, len(b) - 1) if len(b) > 1 else np.zeros(len(a), int)
    if len(b) > 1:
        left_closer = np.abs(a - b[j - 1]) <= np.abs(b[j] - a)
        j = np.where(left_closer, j - 1, j)
    ok = np.abs(b[j] - a) <= max_diff
    return np.flatnonzero(ok), j[ok]


def associate_by_name(a: Trajectory, b: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs of frames with equal names (both trajectories need names), in a's order."""
    if a.names is None or b.names is None:
        raise ValueError("association by name needs names on both trajectories")
    where = {n: j for j, n in enumerate(b.names)}
    pairs = [(i, where[n]) for i, n in enumerate(a.names) if n in where]
    if not pairs:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    i, j = np.array(pairs).T
    return i, j


def align_pair(est: Trajectory, ref: Trajectory, max_diff: float = 0.01
               ) -> tuple[Trajectory, Trajectory]:
    """The matched sub-trajectories of an estimate and its reference: by name when both have
    names, else by timestamp (nearest within ``max_diff`` s)."""
    if est.names is not None and ref.names is not None:
        i, j = associate_by_name(est, ref)
    else:
        i, j = associate(est.timestamps, ref.timestamps, max_diff)
    return est.subset(i), ref.subset(j)


def fill_missing(R: Array, t: Array, valid: np.ndarray) -> tuple[Array, Array]:
    """Poses where ``valid`` is False replaced by the last valid one before them (the first
    valid one for leading frames): placeholders for frames without a measurement."""
    valid = np.asarray(valid, dtype=bool)
    if not valid.any():
        raise InputError("no valid pose to fill from")
    idx = np.arange(len(valid))
    last = np.maximum.accumulate(np.where(valid, idx, -1))
    last = np.where(last < 0, int(np.flatnonzero(valid)[0]), last)
    return np.asarray(R)[last], np.asarray(t)[last]


def concatenate(trajs: Iterable[Trajectory]) -> Trajectory:
    """One trajectory of several, in order; each input keeps its segment ids."""
    trajs = list(trajs)
    names = None
    if all(t.names is not None for t in trajs):
        names = [n for t in trajs for n in t.names]  # type: ignore[union-attr]
    return Trajectory(np.concatenate([t.timestamps for t in trajs]),
                      np.concatenate([t.R for t in trajs]), np.concatenate([t.t for t in trajs]),
                      names, np.concatenate([t.segments for t in trajs]))
