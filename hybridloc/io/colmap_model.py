"""COLMAP sparse models' image records: ``images.txt`` and ``images.bin`` (the ground truth of
hloc pipelines), parsed into names, world-to-camera quaternions and translations.

``images.txt``: comment lines (``#``), then two lines per image::

    IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME
    X Y POINT3D_ID X Y POINT3D_ID ...      (may be empty)

``images.bin`` (little-endian): ``uint64`` image count, then per image ``uint32`` id, 4
``double`` quaternion (w x y z), 3 ``double`` translation, ``uint32`` camera id, the name as a
NUL-terminated string, ``uint64`` point count and that many ``(double x, double y, int64 id)``.
The pose maps world to camera (``p_cam = R(q) p_world + t``).
"""
from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hybridloc.errors import InputError

#: File names of the image records inside a COLMAP model folder, in order of preference.
MODEL_FILES = ("images.bin", "images.txt")


@dataclass
class ImageRecords:
    """Images of a COLMAP model in file order: ``q`` (N, 4) ``w x y z`` and ``t`` (N, 3)
    world-to-camera; ``lines``: the line (txt) or record number (bin) of each, for errors."""

    names: list[str]
    q: np.ndarray
    t: np.ndarray
    lines: list[int]


def model_file(path: str | Path) -> Path:
    """``images.bin`` or ``images.txt`` of a model folder, or the file itself."""
    p = Path(path)
    if p.is_dir():
        for name in MODEL_FILES:
            if (p / name).is_file():
                return p / name
        raise InputError("no images.bin or images.txt in this COLMAP model folder", p)
    return p


def read_images_txt(path: str | Path) -> ImageRecords:
    path = Path(path)
    try:
        raw = path.read_text(encoding="utf-8-sig").splitlines()
    except UnicodeDecodeError as e:
        raise InputError(f"not a text file ({e.reason})", path) from None
    # data lines keep their empty points lines: images come in pairs of lines
    data = [(i, s.strip()) for i, s in enumerate(raw, start=1) if not s.lstrip().startswith("#")]
    while data and not data[0][1]:
        data.pop(0)
    names, vals, lines = [], [], []
    for k in range(0, len(data), 2):
        i, s = data[k]
        f = s.split()
        if not f:
            continue
        if len(f) < 10:
            raise InputError(f"expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME (10 "
                             f"fields), got {len(f)}", path, i)
        try:
            v = [float(x) for x in f[1:8]]
        except ValueError:
            raise InputError("QW QX QY QZ TX TY TZ (columns 2-8) must be numbers", path,
                             i) from None
        if not np.all(np.isfinite(v)):
            raise InputError("a pose value is not finite", path, i)
        names.append(" ".join(f[9:]))
        vals.append(v)
        lines.append(i)
    if not names:
        raise InputError("no images in the COLMAP images.txt", path)
    a = np.array(vals)
    return ImageRecords(names, a[:, :4], a[:, 4:7], lines)


def read_images_bin(path: str | Path) -> ImageRecords:
    path = Path(path)
    data = path.read_bytes()
    off = 0

    def take(fmt: str, what: str):
        nonlocal off
        size = struct.calcsize(fmt)
        if off + size > len(data):
            raise InputError(f"truncated COLMAP images.bin: {what} at byte {off} needs {size} "
                             f"bytes, {len(data) - off} left", path)
        out = struct.unpack_from(fmt, data, off)
        off += size
        return out

    (n,) = take("<Q", "the image count")
    names, vals, lines = [], [], []
    for k in range(n):
        rec = take("<I7dI", f"image record {k + 1} of {n}")
        end = data.find(b"\0", off)
        if end < 0:
            raise InputError(f"truncated COLMAP images.bin: the name of image {k + 1} has no "
                             "end", path)
        name = data[off:end].decode("utf-8", errors="replace")
        off = end + 1
        (npts,) = take("<Q", f"the point count of image {k + 1}")
        if off + 24 * npts > len(data):
            raise InputError(f"truncated COLMAP images.bin: image {k + 1} ({name}) lists "
                             f"{npts} points", path)
        off += 24 * npts
        names.append(name)
        vals.append(rec[1:8])
        lines.append(k + 1)
    if off != len(data):
        raise InputError(f"{len(data) - off} bytes after the last image record: not a COLMAP "
                         "images.bin", path)
    if not names:
        raise InputError("no images in the COLMAP images.bin", path)
    a = np.array(vals, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise InputError("a pose value is not finite", path)
    return ImageRecords(names, a[:, :4], a[:, 4:7], lines)


def read_images(path: str | Path) -> ImageRecords:
    """The image records of ``images.txt``, ``images.bin`` or a model folder holding one."""
    p = model_file(path)
    if not p.exists():
        raise InputError("file not found", p)
    return read_images_bin(p) if p.suffix == ".bin" else read_images_txt(p)


def write_images_txt(path: str | Path, rec: ImageRecords) -> None:
    """Write records as ``images.txt`` (camera 1, no points): for tests and exports."""
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)"]
    for k, (n, q, t) in enumerate(zip(rec.names, rec.q, rec.t), start=1):
        lines.append(f"{k} " + " ".join(f"{x:.17g}" for x in (*q, *t)) + f" 1 {n}")
        lines.append("")
    Path(path).write_text("\n".join(lines) + "\n")
