"""Image datasets with known camera poses: TUM RGB-D folders and 7-Scenes scene folders.

A :class:`ImageDataset` holds the camera (intrinsics, distortion) and frames (timestamp, colour
image path, optional depth path, camera-to-world ground-truth pose when known), and splits into
training (database) and query frames.

* TUM RGB-D (``rgb.txt``, ``rgb/``, ``groundtruth.txt``, optional ``depth.txt``/``depth/``):
  images take the ground-truth pose of the nearest timestamp within ``max_time_diff`` s
  (frames without one are kept, pose None, and counted); freiburg1/2/3 intrinsics and
  distortion are built in by sequence name; a ``calibration.txt`` (``fx fy cx cy``) in the folder
  or an explicit camera overrides them. Depth PNGs are 16 bit, metres x 5000.
* 7-Scenes (``seq-XX/frame-NNNNNN.color.png`` / ``.depth.png`` / ``.pose.txt``,
  ``TrainSplit.txt``, ``TestSplit.txt``): the dataset's standard intrinsics (585, 585, 320, 240);
  depth PNGs in millimetres, 65535 where there is none.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from hybridloc.errors import InputError
from hybridloc.extras import require
from hybridloc.io.camera import Camera
from hybridloc.io.trajectory import (
    Trajectory,
    associate,
    named_frame_time,
    read_7scenes_pose,
    read_tum,
)

TUM_CAMERAS = {
    "freiburg1": Camera(640, 480, 517.3, 516.5, 318.6, 255.3,
                        (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "freiburg2": Camera(640, 480, 520.9, 521.0, 325.1, 249.7,
                        (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "freiburg3": Camera(640, 480, 535.4, 539.2, 320.1, 247.6),
}
SEVEN_SCENES_CAMERA = Camera(640, 480, 585.0, 585.0, 320.0, 240.0)
TUM_DEPTH_SCALE = 5000.0
#: 7-Scenes depth PNGs: millimetres, 65535 where the sensor gave none
SEVEN_SCENES_DEPTH_SCALE = 1000.0
SEVEN_SCENES_DEPTH_INVALID = 65535



def _cv2():
    """OpenCV, which reads the pixels (the ``cnn`` extra); listing a folder needs none."""
    return require("cv2", "reading images")

@dataclass
class Frame:
    """One image: ``timestamp`` (s), ``rgb`` path, ``depth`` path or None, camera-to-world
    ground truth ``(R, t)`` or None, and a ``name`` (relative path)."""

    timestamp: float
    rgb: Path
    depth: Path | None = None
    pose: tuple[np.ndarray, np.ndarray] | None = None
    name: str = ""
    segment: int = 0


@dataclass
class ImageDataset:
    """Frames of one camera, in time order. ``info`` records what loading found. Depth PNGs
    hold ``depth_scale`` units per metre (TUM: 5000, 7-Scenes: 1000, millimetres); the raw
    value ``depth_invalid`` (7-Scenes: 65535), like 0, marks a pixel without depth."""

    camera: Camera
    frames: list[Frame]
    root: Path
    info: dict = field(default_factory=dict)
    depth_scale: float = TUM_DEPTH_SCALE
    depth_invalid: int | None = None

    def __len__(self) -> int:
        return len(self.frames)

    def image(self, i: int, rgb: bool = True) -> np.ndarray:
        """The colour image of frame i, uint8 (H, W, 3), RGB (``rgb=False``: OpenCV's BGR)."""
        p = self.frames[i].rgb
        cv2 = _cv2()
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError("cannot read the image (missing, empty or not an image)", p)
        if img.shape[1] != self.camera.width or img.shape[0] != self.camera.height:
            raise InputError(f"image is {img.shape[1]}x{img.shape[0]}, the camera "
                             f"{self.camera.width}x{self.camera.height}", p)
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if rgb else img

    def gray(self, i: int) -> np.ndarray:
        cv2 = _cv2()
        return cv2.cvtColor(self.image(i, rgb=False), cv2.COLOR_BGR2GRAY)

    def depth(self, i: int) -> np.ndarray:
        """Depth of frame i in metres, float32 (H, W); 0 where unknown."""
        p = self.frames[i].depth
        if p is None:
            raise InputError(f"frame {i} has no depth image", self.root)
        cv2 = _cv2()
        d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if d is None or d.dtype != np.uint16:
            raise InputError("cannot read a 16-bit depth image", p)
        m = d.astype(np.float32) / np.float32(self.depth_scale)
        if self.depth_invalid is not None:
            m[d == self.depth_invalid] = 0.0
        return m

    def has_pose(self) -> np.ndarray:
        return np.array([f.pose is not None for f in self.frames])

    def poses(self) -> Trajectory:
        """Ground truth of the frames that have it (names kept)."""
        fr = [f for f in self.frames if f.pose is not None]
        if not fr:
            raise InputError("no frame has a ground-truth pose", self.root)
        poses = [f.pose for f in fr if f.pose is not None]
        return Trajectory(np.array([f.timestamp for f in fr]), np.array([p[0] for p in poses]),
                          np.array([p[1] for p in poses]), [f.name for f in fr],
                          np.array([f.segment for f in fr]))

    def subset(self, idx) -> "ImageDataset":
        return replace(self, frames=[self.frames[i] for i in idx])

    def split(self, train_fraction: float = 0.6) -> tuple["ImageDataset", "ImageDataset"]:
        """The first ``train_fraction`` of the frames (database) and the rest (queries)."""
        k = int(round(train_fraction * len(self)))
        return self.subset(range(k)), self.subset(range(k, len(self)))


# ------------------------------------------------------------------------------- TUM RGB-D

def read_rgb(path: str | Path) -> np.ndarray:
    """A colour image file as uint8 (H, W, 3) RGB."""
    cv2 = _cv2()
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError("cannot read the image (missing, empty or not an image)", path)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _list_file(path: Path) -> list[tuple[int, float, str]]:
    if not path.exists():
        raise InputError("file not found", path)
    rows, last = [], -np.inf
    for i, line in enumerate(path.read_text().splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        f = s.split()
        if len(f) < 2:
            raise InputError(f"expected 'timestamp filename', got {s!r}", path, i)
        try:
            ts = float(f[0])
        except ValueError:
            raise InputError(f"timestamp {f[0]!r} is not a number", path, i) from None
        if ts <= last:
            raise InputError(f"timestamps out of order ({ts!r} after {last!r})", path, i)
        last = ts
        rows.append((i, ts, f[1]))
    if not rows:
        raise InputError("no image listed", path)
    return rows


def tum_camera(root: Path, camera: Camera | None = None) -> tuple[Camera, str]:
    """The camera of a TUM folder: explicit, else ``calibration.txt``, else by sequence name."""
    if camera is not None:
        return camera, "given"
    cal = root / "calibration.txt"
    if cal.exists():
        vals = cal.read_text().split()
        try:
            fx, fy, cx, cy = (float(v) for v in vals[:4])
        except ValueError:
            raise InputError("expected 'fx fy cx cy'", cal) from None
        img = next(iter(sorted((root / "rgb").glob("*.png"))), None)
        w, h = (int(2 * cx + 1), int(2 * cy + 1))
        if img is not None:
            cv2 = _cv2()
            im = cv2.imread(str(img), cv2.IMREAD_UNCHANGED)
            if im is not None:
                h, w = im.shape[:2]
        return Camera(w, h, fx, fy, cx, cy), "calibration.txt"
    name = root.resolve().name.lower()
    for key, cam in TUM_CAMERAS.items():
        short = "fr" + key[-1]
        if key in name or re.search(rf"(^|[^a-z]){short}([^0-9]|$)", name):
            return cam, key
    raise InputError("cannot tell the camera: no calibration.txt and no freiburg1/2/3 (fr1/2/3) "
                     "in the folder name; give the intrinsics", root)


def read_tum_rgbd(root: str | Path, camera: Camera | None = None, max_time_diff: float = 0.02
                  ) -> ImageDataset:
    """A TUM RGB-D folder as an :class:`ImageDataset` (see the module docstring)."""
    root = Path(root)
    if not root.is_dir():
        raise InputError("folder not found", root)
    cam, source = tum_camera(root, camera)
    rgb = _list_file(root / "rgb.txt")
    for i, _, name in rgb:
        if not (root / name).exists():
            raise InputError(f"lists {name!r}, which does not exist", root / "rgb.txt", i)
    depth_map: dict[float, Path] = {}
    if (root / "depth.txt").exists():
        d = _list_file(root / "depth.txt")
        dts = np.array([ts for _, ts, _ in d])
        ii, jj = associate(np.array([ts for _, ts, _ in rgb]), dts, max_time_diff)
        depth_map = {rgb[i][1]: root / d[j][2] for i, j in zip(ii, jj)}
    gt = read_tum(root / "groundtruth.txt") if (root / "groundtruth.txt").exists() else None
    stamps = np.array([ts for _, ts, _ in rgb])
    pose_of: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    if gt is not None:
        ia, ja = associate(stamps, gt.timestamps, max_time_diff)
        pose_of = {int(a): (gt.R[b], gt.t[b]) for a, b in zip(ia, ja)}
    frames = [Frame(ts, root / name, depth_map.get(ts), pose_of.get(k), name)
              for k, (_, ts, name) in enumerate(rgb)]
    info = {"camera": source, "frames": len(frames),
            "frames_without_groundtruth": int(len(frames) - len(pose_of)) if gt else len(frames),
            "has_depth": bool(depth_map)}
    return ImageDataset(cam, frames, root, info)


# -------------------------------------------------------------------------------- 7-Scenes

def _split(root: Path, name: str) -> list[int] | None:
    p = root / name
    if not p.exists():
        return None
    out = []
    for i, line in enumerate(p.read_text().splitlines(), start=1):
        s = line.strip()
        if s:
            m = re.search(r"(\d+)$", s)
            if not m:
                raise InputError(f"expected 'sequenceN', got {s!r}", p, i)
            out.append(int(m.group(1)))
    return out


def read_7scenes(root: str | Path, split: str = "all", camera: Camera = SEVEN_SCENES_CAMERA
                 ) -> ImageDataset:
    """A 7-Scenes scene folder; ``split``: ``train`` (``TrainSplit.txt``), ``test`` or ``all``.
    Frames are in (sequence, frame) order; timestamps :func:`~hybridloc.io.trajectory.
    named_frame_time` (frame / 30 Hz, sequences apart); segments the sequence."""
    root = Path(root)
    if not root.is_dir():
        raise InputError("folder not found", root)
    seqs = sorted(p for p in root.glob("seq-*") if p.is_dir())
    if not seqs:
        raise InputError("no seq-XX folders", root)
    if split != "all":
        wanted = _split(root, "TrainSplit.txt" if split == "train" else "TestSplit.txt")
        if wanted is None:
            raise InputError(f"{'TrainSplit' if split == 'train' else 'TestSplit'}.txt not found",
                             root)
        seqs = [s for s in seqs if int(s.name.split("-")[1]) in wanted]
    frames = []
    for s in seqs:
        sid = int(s.name.split("-")[1])
        for img in sorted(s.glob("frame-*.color.png")):
            stem = img.name[: -len(".color.png")]
            pose_p = s / f"{stem}.pose.txt"
            pose = read_7scenes_pose(pose_p) if pose_p.exists() else None
            depth = s / f"{stem}.depth.png"
            k = int(stem.split("-")[1])
            frames.append(Frame(named_frame_time(sid, k), img,
                                depth if depth.exists() else None, pose,
                                f"{s.name}/{img.name}", sid))
    if not frames:
        raise InputError("no frame-NNNNNN.color.png images", root)
    return ImageDataset(camera, frames, root, {"camera": "7-Scenes", "frames": len(frames),
                                               "sequences": [s.name for s in seqs]},
                        depth_scale=SEVEN_SCENES_DEPTH_SCALE,
                        depth_invalid=SEVEN_SCENES_DEPTH_INVALID)
