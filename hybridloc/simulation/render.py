"""A photo-textured room rendered by vectorized ray casting (numpy + one ``cv2.remap``).

Scene: the inside of an axis-aligned room (floor z = 0, ceiling, four walls) with axis-aligned
boxes standing on the floor at several depths (furniture, for parallax). Every face carries a
texture: procedural patterns plus photographs that ship with matplotlib (``grace_hopper.jpg``,
the Minduka photo, the logo, terrain and bathymetry grids and an MRI slice through colour maps),
all deterministic per seed. No OpenGL, no downloads.

Camera convention as TUM: x right, y down, z forward; poses camera-to-world (metres); the
intrinsics are a pinhole ``K`` without distortion. :func:`render` returns an RGB ``uint8`` image
and the z-depth in metres (the camera-frame z of the surface point seen by each pixel).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from hybridloc.io.camera import Camera

#: Texels per metre of the face textures (about one texel per pixel at 1-2 m for 320x240).
TEXELS_PER_M = 220


@dataclass
class Face:
    """An axis-aligned rectangle: ``axis`` of its normal, plane coordinate ``c``, the in-plane
    axes ``(a, b)`` with ranges ``lo``/``hi``, and where its texture sits in the atlas."""

    axis: int
    c: float
    a: int
    b: int
    lo: tuple[float, float]
    hi: tuple[float, float]
    row0: int = 0
    tex_h: int = 0
    tex_w: int = 0


@dataclass
class Room:
    """The scene: room bounds ``(lo, hi)`` (3,), boxes ``(n, 2, 3)`` (min and max corners), the
    faces and their texture atlas (RGB uint8)."""

    lo: np.ndarray
    hi: np.ndarray
    boxes: np.ndarray
    faces: list[Face] = field(default_factory=list)
    atlas: np.ndarray | None = None

    def free(self, p: np.ndarray, margin: float = 0.3) -> np.ndarray:
        """True for points (N, 3) inside the room and outside every box by ``margin`` m."""
        ok = np.all((p > self.lo + margin) & (p < self.hi - margin), axis=1)
        for b in self.boxes:
            ok &= ~np.all((p > b[0] - margin) & (p < b[1] + margin), axis=1)
        return ok


# ------------------------------------------------------------------------------- textures

def _sample_images() -> list[np.ndarray]:
    """Photographs and data images that ship with matplotlib, as RGB uint8."""
    import matplotlib
    root = Path(matplotlib.get_data_path()) / "sample_data"
    out = []
    for name in ("grace_hopper.jpg", "Minduka_Present_Blue_Pack.png", "logo2.png"):
        p = root / name
        if p.exists():
            img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if img is not None:
                out.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    for name, key, cmap in (("jacksboro_fault_dem.npz", "elevation", "gist_earth"),
                            ("topobathy.npz", "topo", "terrain")):
        p = root / name
        if p.exists():
            z = np.load(p)[key].astype(np.float64)
            z = (z - z.min()) / max(np.ptp(z), 1e-9)
            out.append((matplotlib.colormaps[cmap](z)[..., :3] * 255).astype(np.uint8))
    return out


def _value_noise(h: int, w: int, rng: np.random.Generator, octaves: int = 5) -> np.ndarray:
    """Multi-octave smooth noise in [0, 1], (h, w)."""
    acc = np.zeros((h, w))
    amp, total = 1.0, 0.0
    for o in range(octaves):
        gh, gw = max(2, h >> (octaves - o)), max(2, w >> (octaves - o))
        acc += amp * cv2.resize(rng.random((gh, gw)), (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.55
    acc /= total
    return (acc - acc.min()) / max(np.ptp(acc), 1e-9)


def _procedural(h: int, w: int, rng: np.random.Generator, photos: list[np.ndarray]
                ) -> np.ndarray:
    """A textured face: coloured noise, a pattern, random shapes and a few photo posters."""
    base = np.array(rng.uniform(60, 200, 3))
    tint = rng.uniform(0.5, 1.5, 3)
    n = _value_noise(h, w, rng)[..., None]
    img = np.clip(base * (0.6 + 0.8 * n) * tint[None, None, :] ** n, 0, 255)
    kind = rng.integers(3)
    yy, xx = np.mgrid[0:h, 0:w]
    if kind == 0:   # tiles / bricks
        s = int(rng.integers(24, 60))
        off = (yy // s) % 2 * (s // 2)
        mortar = ((yy % s) < 3) | (((xx + off) % (2 * s)) < 3)
        img[mortar] *= 0.55
    elif kind == 1:  # stripes
        period = rng.uniform(15, 40)
        img *= (0.8 + 0.2 * np.sin(2 * np.pi * (xx + 0.3 * yy) / period))[..., None]
    img = img.astype(np.uint8)
    for _ in range(int(h * w / 6000) + 3):   # shapes: corners and blobs for features
        c = tuple(int(v) for v in rng.integers(0, 255, 3))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        r = int(rng.integers(4, 28))
        if rng.random() < 0.5:
            cv2.circle(img, (x, y), r, c, -1, lineType=cv2.LINE_AA)
        else:
            cv2.rectangle(img, (x, y), (x + r * 2, y + int(r * rng.uniform(0.5, 2))), c, -1)
    letters = np.array(list("ABCDEFGHJKLMNPQRSTUVWXYZ0123456789"))
    for _ in range(int(h * w / 9000) + 2):   # text: corner-rich detail
        word = "".join(rng.choice(letters, int(rng.integers(2, 7))))
        c = tuple(int(v) for v in rng.integers(0, 255, 3))
        cv2.putText(img, word, (int(rng.integers(0, w)), int(rng.integers(10, h))),
                    int(rng.choice([0, 2, 3, 4])), float(rng.uniform(0.5, 1.6)), c,
                    int(rng.integers(1, 3)), cv2.LINE_AA)
    for _ in range(int(rng.integers(1, 4))):  # posters: random crops, so each one is unique
        if not photos:
            break
        ph = photos[int(rng.integers(len(photos)))]
        ch, cw = ph.shape[:2]
        fh, fw = rng.uniform(0.35, 0.8, 2)
        y0, x0 = int(rng.uniform(0, 1 - fh) * ch), int(rng.uniform(0, 1 - fw) * cw)
        ph = ph[y0:y0 + int(fh * ch), x0:x0 + int(fw * cw)]
        if rng.random() < 0.5:
            ph = ph[:, ::-1]
        ph_h = int(min(h * rng.uniform(0.2, 0.45), w * 0.4))
        ph_w = max(8, int(ph_h * ph.shape[1] / ph.shape[0]))
        if ph_h < 8 or ph_w >= w or ph_h >= h:
            continue
        up = ph_w > ph.shape[1]
        p = cv2.resize(ph, (ph_w, ph_h), interpolation=cv2.INTER_LINEAR if up else cv2.INTER_AREA)
        y0, x0 = int(rng.integers(0, h - ph_h)), int(rng.integers(0, w - ph_w))
        img[y0:y0 + ph_h, x0:x0 + ph_w] = p
        cv2.rectangle(img, (x0, y0), (x0 + ph_w - 1, y0 + ph_h - 1), (20, 20, 20), 3)
    return cv2.GaussianBlur(img, (0, 0), 0.7)


def make_room(seed: int = 0, size: tuple[float, float, float] = (6.0, 5.0, 2.8),
              n_boxes: int = 5) -> Room:
    """A room of ``size`` (x, y, z metres, centred on x = y = 0, floor at z = 0) with
    ``n_boxes`` boxes, textured deterministically from ``seed``."""
    rng = np.random.default_rng(seed)
    lo = np.array([-size[0] / 2, -size[1] / 2, 0.0])
    hi = np.array([size[0] / 2, size[1] / 2, size[2]])
    boxes = []
    # furniture: in the four corners (clear of the camera rings) at several heights, one box
    # near the middle of the room (parallax), sizes and heights drawn from the seed
    corners = [(-1, -1), (1, -1), (-1, 1), (1, 1)]
    for k in range(n_boxes):
        sx, sy = rng.uniform(0.4, 0.9, 2)
        if k < 4:
            ex, ey = corners[k]
            cx = ex * (hi[0] - sx / 2 - rng.uniform(0.05, 0.25))
            cy = ey * (hi[1] - sy / 2 - rng.uniform(0.05, 0.25))
            sz = rng.uniform(0.4, 1.6)
        else:
            sx, sy = sx * 0.6, sy * 0.6
            cx, cy = rng.uniform(-0.3, 0.3, 2)
            sz = rng.uniform(0.2, 0.8)
        boxes.append([[cx - sx / 2, cy - sy / 2, 0.0], [cx + sx / 2, cy + sy / 2, sz]])
    room = Room(lo, hi, np.array(boxes))
    faces: list[Face] = []
    for axis in range(3):               # room: two faces per axis
        a, b = [i for i in range(3) if i != axis]
        for c in (lo[axis], hi[axis]):
            faces.append(Face(axis, float(c), a, b, (lo[a], lo[b]), (hi[a], hi[b])))
    for bx in room.boxes:               # boxes: six faces each
        for axis in range(3):
            a, b = [i for i in range(3) if i != axis]
            for c in (bx[0][axis], bx[1][axis]):
                faces.append(Face(axis, float(c), a, b, (bx[0][a], bx[0][b]),
                                  (bx[1][a], bx[1][b])))
    photos = _sample_images()
    tiles, row = [], 0
    for f in faces:
        w = max(8, int(round((f.hi[0] - f.lo[0]) * TEXELS_PER_M)))
        h = max(8, int(round((f.hi[1] - f.lo[1]) * TEXELS_PER_M)))
        tiles.append(_procedural(h, w, rng, photos))
        f.row0, f.tex_h, f.tex_w = row, h, w
        row += h + 2
    W = max(t.shape[1] for t in tiles)
    atlas = np.zeros((row, W, 3), np.uint8)
    for f, t in zip(faces, tiles):
        atlas[f.row0:f.row0 + f.tex_h, :f.tex_w] = t
    room.faces, room.atlas = faces, atlas
    return room


# --------------------------------------------------------------------------------- render

class Renderer:
    """Renders a :class:`Room` for a :class:`Camera`; the pixel rays are computed once."""

    def __init__(self, room: Room, camera: Camera) -> None:
        self.room, self.camera = room, camera
        u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64),
                           np.arange(camera.height, dtype=np.float64))
        self.rays_cam = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy,
                                  np.ones_like(u)], -1).reshape(-1, 3)   # z = 1: t is depth
        self._room_faces = {(f.axis, f.c): i for i, f in enumerate(room.faces[:6])}
        self._face_arrays()

    def _face_arrays(self) -> None:
        F = self.room.faces
        self.f_a = np.array([f.a for f in F])
        self.f_b = np.array([f.b for f in F])
        self.f_lo = np.array([f.lo for f in F], dtype=np.float32)
        self.f_row0 = np.array([f.row0 for f in F], dtype=np.float32)
        self.f_w = np.array([f.tex_w for f in F], dtype=np.float32)
        self.f_h = np.array([f.tex_h for f in F], dtype=np.float32)

    def raycast(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per pixel: the hit distance along the z = 1 ray (= depth) and the face index.

        Structure of arrays (one (P,) array per axis): slab tests without reductions over a
        tiny axis, in float32."""
        room = self.room
        d = (self.rays_cam @ np.asarray(R, dtype=np.float64).T).astype(np.float32)
        D = [np.ascontiguousarray(d[:, i]) for i in range(3)]
        o = np.asarray(t, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = [np.float32(1.0) / x for x in D]
            # room interior: exit through the nearest far plane
            tex = [np.where(D[i] > 0, np.float32(room.hi[i] - o[i]),
                            np.float32(room.lo[i] - o[i])) * inv[i] for i in range(3)]
            for x in tex:
                x[~np.isfinite(x)] = np.inf
            best = np.minimum(np.minimum(tex[0], tex[1]), tex[2])
            axis = np.where(tex[0] == best, 0, np.where(tex[1] == best, 1, 2))
            side = np.choose(axis, D) > 0
            face = axis * 2 + side
            for k, bx in enumerate(room.boxes):             # boxes: slab entry
                tn = np.full_like(best, -np.inf)
                tf = np.full_like(best, np.inf)
                ax = np.zeros(len(best), np.int64)
                for i in range(3):
                    a = np.float32(bx[0][i] - o[i]) * inv[i]
                    b = np.float32(bx[1][i] - o[i]) * inv[i]
                    lo, hi = np.minimum(a, b), np.maximum(a, b)
                    lo[np.isnan(lo)] = -np.inf
                    hi[np.isnan(hi)] = np.inf
                    bigger = lo > tn
                    tn = np.where(bigger, lo, tn)
                    ax = np.where(bigger, i, ax)
                    tf = np.minimum(tf, hi)
                hit = (tn <= tf) & (tn > 1e-6) & (tn < best)
                if hit.any():
                    best = np.where(hit, tn, best)
                    s = np.choose(ax, D) > 0                  # entering through a min face
                    face = np.where(hit, 6 + 6 * k + ax * 2 + (~s), face)
        return best, face

    def render(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """RGB uint8 (H, W, 3) and depth float32 (H, W) metres of the camera at ``(R, t)``
        (camera-to-world)."""
        cam = self.camera
        depth, face = self.raycast(R, t)
        R = np.asarray(R, dtype=np.float64)
        o = np.asarray(t, dtype=np.float64)
        # world coordinates of the hits along each face's in-plane axes
        rc = self.rays_cam.astype(np.float32)
        coord = [np.float32(o[i]) + depth * (rc @ R[i].astype(np.float32)) for i in range(3)]
        fa, fb = self.f_a[face], self.f_b[face]
        pa = np.choose(fa, coord) - self.f_lo[face, 0]
        pb = np.choose(fb, coord) - self.f_lo[face, 1]
        mx = np.clip(pa * TEXELS_PER_M, 0, self.f_w[face] - 1)
        my = np.clip(pb * TEXELS_PER_M, 0, self.f_h[face] - 1)
        my = np.where(fb == 2, self.f_h[face] - 1 - my, my) + self.f_row0[face]  # walls: up
        assert self.room.atlas is not None
        img = cv2.remap(self.room.atlas, mx.reshape(cam.height, cam.width).astype(np.float32),
                        my.reshape(cam.height, cam.width).astype(np.float32), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
        return img, depth.reshape(cam.height, cam.width).astype(np.float32)


# ------------------------------------------------------------------------- image effects

def apply_effects(img: np.ndarray, rng: np.random.Generator, noise: float = 0.0,
                  exposure: float = 1.0, blur_px: float = 0.0, blur_angle: float = 0.0
                  ) -> np.ndarray:
    """Exposure gain, linear motion blur of ``blur_px`` pixels at ``blur_angle`` (rad), then
    Gaussian pixel noise of standard deviation ``noise`` (grey levels)."""
    out = img.astype(np.float32) * exposure
    if blur_px >= 1.0:
        n = int(np.ceil(blur_px)) | 1
        k = np.zeros((n, n), np.float32)
        c = n // 2
        dx, dy = np.cos(blur_angle), np.sin(blur_angle)
        for s in np.linspace(-blur_px / 2, blur_px / 2, 2 * n):
            k[int(round(c + s * dy)), int(round(c + s * dx))] = 1.0
        out = np.asarray(cv2.filter2D(out, -1, k / k.sum()), dtype=np.float32)
    if noise > 0:
        out = out + rng.normal(scale=noise, size=out.shape).astype(np.float32)
    return np.clip(out, 0, 255).astype(np.uint8)
