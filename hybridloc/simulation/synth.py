"""Rendered indoor sequences with exact ground truth, written in the TUM RGB-D layout.

``synthesize(out, seed, frames, size)`` renders one room (:mod:`hybridloc.simulation.render`)
along two hand-held camera paths, a training path (two loops at different radii and heights) and a
different query path through the same room, and writes ``out/train/`` and ``out/query/``, each a
complete TUM RGB-D folder: ``rgb.txt``, ``rgb/``, ``depth.txt``, ``depth/`` (16-bit PNG, depth x
5000), ``groundtruth.txt`` (camera-to-world, ``timestamp tx ty tz qx qy qz qw``) and
``calibration.txt`` (``fx fy cx cy`` in pixels, intrinsics scaled from freiburg1's).
"""
from __future__ import annotations

import json
import math
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from hybridloc.errors import ConfigError, HybridlocError
from hybridloc.io.camera import FREIBURG1, Camera
from hybridloc.io.files import write_text
from hybridloc.io.trajectory import Trajectory, format_tum
from hybridloc.lie.geometry import so3_exp
from hybridloc.simulation.poses import look_at
from hybridloc.simulation.render import Renderer, Room, apply_effects, make_room

TUM_DEPTH_SCALE = 5000.0


def catmull_rom(points: np.ndarray, n: int, closed: bool = True) -> np.ndarray:
    """``n`` samples (n, D) of the uniform Catmull-Rom spline through ``points`` (M, D), a closed
    loop when ``closed`` (C1-continuous, passes through every point)."""
    P = np.asarray(points, dtype=np.float64)
    m = len(P)
    segs = m if closed else m - 1
    s = np.linspace(0, segs, n, endpoint=not closed)
    i = np.minimum(np.floor(s).astype(int), segs - 1)
    u = (s - i)[:, None]
    idx = lambda k: (k % m) if closed else np.clip(k, 0, m - 1)  # noqa: E731
    p0, p1, p2, p3 = P[idx(i - 1)], P[idx(i)], P[idx(i + 1)], P[idx(i + 2)]
    return 0.5 * ((2 * p1) + (-p0 + p2) * u + (2 * p0 - 5 * p1 + 4 * p2 - p3) * u ** 2 +
                  (-p0 + 3 * p1 - 3 * p2 + p3) * u ** 3)


def handheld_loop(room: Room, n: int, rng: np.random.Generator, radius: float, height: float,
                  loops: int = 1, phase: float = 0.0, hz: float = 10.0, t0: float = 1000.0
                  ) -> Trajectory:
    """A hand-held path of ``n`` frames: ``loops`` loops through jittered waypoints on a ring of
    ``radius`` (fraction of the room's half extents) at ``height`` m, looking outward at the walls
    with smooth yaw, pitch and roll wobble."""
    half = (room.hi[:2] - room.lo[:2]) / 2
    m = 10 * loops
    ang = phase + 2 * np.pi * loops * np.arange(m) / m + rng.normal(scale=0.08, size=m)
    rad = radius * (1 + rng.normal(scale=0.08, size=m))
    way = np.stack([rad * half[0] * np.cos(ang), rad * half[1] * np.sin(ang),
                    height + rng.normal(scale=0.08, size=m)], 1)
    p = catmull_rom(way, n)
    # outward viewing direction with a smooth wobble
    look = catmull_rom(rng.normal(scale=(0.7, 0.12, 0.05), size=(m, 3)), n)
    yaw = np.arctan2(p[:, 1], p[:, 0]) + look[:, 0]
    target = p + np.stack([np.cos(yaw), np.sin(yaw), look[:, 1]], 1)
    R = look_at(p, target)
    R = R @ so3_exp(np.stack([np.zeros(n), np.zeros(n), look[:, 2]], 1))
    free = room.free(p, margin=0.25)
    if not free.all():
        raise PathBlocked(f"camera path comes within 0.25 m of furniture at "
                          f"{int((~free).sum())} frames")
    return Trajectory(t0 + np.arange(n) / hz, R, p)


class PathBlocked(HybridlocError):
    """A drawn camera path passes through furniture (another draw is tried)."""


def free_loop(room: Room, rng: np.random.Generator, attempts: int = 50, **kw) -> Trajectory:
    """:func:`handheld_loop` redrawn until its path keeps clear of the furniture."""
    for _ in range(attempts):
        try:
            return handheld_loop(room, rng=rng, **kw)
        except PathBlocked:
            continue
    raise HybridlocError(f"no camera path clear of the furniture in {attempts} draws; "
                         "try another seed")


#: The largest image synthesize renders (pixels): 4096 x 4096.
MAX_PIXELS = 4096 * 4096


@dataclass(frozen=True)
class SynthConfig:
    """Settings of :func:`synthesize`; ``noise`` (grey levels), ``exposure`` (relative std of a
    smooth gain), ``motion_blur`` (on/off: blur length from the image motion)."""

    seed: int = 0
    frames: int = 200
    width: int = 320
    height: int = 240
    hz: float = 10.0
    noise: float = 2.0
    exposure: float = 0.05
    motion_blur: bool = True

    def validate(self) -> "SynthConfig":
        """Raise :class:`ConfigError` for a setting out of range, before anything is allocated
        (an image larger than :data:`MAX_PIXELS`, a negative noise)."""
        if not (16 <= self.width and 16 <= self.height and
                self.width * self.height <= MAX_PIXELS):
            raise ConfigError(f"image size {self.width}x{self.height}: each side >= 16 and at "
                              f"most {MAX_PIXELS} pixels (4096x4096)")
        if self.frames < 10:
            raise ConfigError(f"frames must be >= 10, got {self.frames}")
        for name in ("noise", "exposure", "hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0) or (name == "hz" and v <= 0):
                raise ConfigError(f"{name} = {v!r}: must be finite and >= 0 (hz > 0)")
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed}")
        return self


def paths(room: Room, cfg: SynthConfig) -> dict[str, Trajectory]:
    """The training path (two loops: inner and outer ring) and the query path (between them,
    another height and phase)."""
    rng = np.random.default_rng(cfg.seed + 17)
    n = cfg.frames
    a = free_loop(room, rng, n=n, radius=0.42, height=1.35, loops=1, hz=cfg.hz)
    b = free_loop(room, rng, n=n, radius=0.62, height=1.55, loops=1, phase=0.3, hz=cfg.hz,
                  t0=1000.0 + n / cfg.hz + 100.0)   # a gap: another segment
    q = free_loop(room, rng, n=n, radius=0.52, height=1.45, loops=1, phase=0.15, hz=cfg.hz,
                  t0=5000.0)
    train = Trajectory(np.r_[a.timestamps, b.timestamps], np.r_[a.R, b.R], np.r_[a.t, b.t],
                       segments=np.r_[np.zeros(n, int), np.ones(n, int)])
    return {"train": train, "query": q}


#: Fraction of the frame interval the shutter is open (motion blur length), capped at 6 px.
SHUTTER = 0.25


def _blur(cam: Camera, R, t, R_prev, t_prev) -> tuple[float, float]:
    """Length (px) and angle of the image motion while the shutter is open: where the point
    2 m ahead of the previous camera appears now, relative to the image centre."""
    x = R.T @ (t_prev + 2.0 * R_prev[:, 2] - t)
    u = np.array([cam.fx * x[0] / x[2], cam.fy * x[1] / x[2]])
    return min(6.0, float(np.linalg.norm(u)) * SHUTTER), float(np.arctan2(u[1], u[0]))


def write_tum_rgbd(folder: Path, traj: Trajectory, renderer: Renderer, cfg: SynthConfig,
                   rng: np.random.Generator, progress: bool = True) -> Path:
    """Render ``traj`` into a TUM RGB-D folder (written to a temporary folder, then renamed)."""
    folder = Path(folder)
    tmp = folder.with_name(folder.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    (tmp / "rgb").mkdir(parents=True)
    (tmp / "depth").mkdir()
    cam = renderer.camera
    gain = 1.0 + cfg.exposure * np.cumsum(rng.normal(scale=0.3, size=len(traj)))
    gain = 1.0 + (gain - gain.mean()) / max(1e-9, np.abs(gain - gain.mean()).max()) * cfg.exposure
    rgb_lines, depth_lines = [], []
    it = range(len(traj))
    if progress:
        from tqdm import tqdm
        it = tqdm(it, desc=f"render {folder.name}", unit="frame", leave=False, delay=1.0)
    for k in it:
        img, depth = renderer.render(traj.R[k], traj.t[k])
        blur, angle = (0.0, 0.0)
        if cfg.motion_blur and k > 0 and traj.segments[k] == traj.segments[k - 1]:
            blur, angle = _blur(cam, traj.R[k], traj.t[k], traj.R[k - 1], traj.t[k - 1])
        img = apply_effects(img, rng, cfg.noise, float(gain[k]), blur, angle)
        name = f"{traj.timestamps[k]:.6f}"
        cv2.imwrite(str(tmp / "rgb" / f"{name}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        d16 = np.clip(np.round(depth * TUM_DEPTH_SCALE), 0, 65535).astype(np.uint16)
        cv2.imwrite(str(tmp / "depth" / f"{name}.png"), d16)
        rgb_lines.append(f"{name} rgb/{name}.png")
        depth_lines.append(f"{name} depth/{name}.png")
    head = "# {} images\n# file: 'hybridloc synth'\n# timestamp filename\n"
    write_text(tmp / "rgb.txt", head.format("color") + "\n".join(rgb_lines) + "\n")
    write_text(tmp / "depth.txt", head.format("depth") + "\n".join(depth_lines) + "\n")
    write_text(tmp / "groundtruth.txt", "# ground truth trajectory\n# file: 'hybridloc synth'\n"
               + format_tum(traj))
    write_text(tmp / "calibration.txt", f"{cam.fx:.6f} {cam.fy:.6f} {cam.cx:.6f} {cam.cy:.6f}\n")
    if folder.exists():
        shutil.rmtree(folder)
    tmp.rename(folder)
    return folder


def synthesize(out: str | Path, cfg: SynthConfig = SynthConfig(), progress: bool = True
               ) -> dict[str, Path]:
    """Render the training and query sequences into ``out/train`` and ``out/query``."""
    cfg.validate()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    room = make_room(cfg.seed)
    cam = FREIBURG1.scaled(cfg.width, cfg.height)
    cam = Camera(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)   # rendered: no distortion
    renderer = Renderer(room, cam)
    rng = np.random.default_rng(cfg.seed + 99)
    written = {name: write_tum_rgbd(out / name, tr, renderer, cfg, rng, progress)
               for name, tr in paths(room, cfg).items()}
    write_text(out / "synth.json", json.dumps(asdict(cfg), indent=2) + "\n")
    return written
