"""A rerun recording (``.rrd``) of a run: ground truth and every stream as 3D trajectories with
orientation, covariance ellipsoids over time, errors as time series and, for image runs, the
query image beside its retrieved keyframe.

Entity paths (timeline ``frame``, the stream's frame index; ``time``, its timestamp in s)::

    world/groundtruth                  LineStrips3D (static) and the camera pose per frame
    world/<stream>/path                LineStrips3D (static): the whole trajectory
    world/<stream>/pose                Transform3D per frame (camera-to-world)
    world/<stream>/cov                 Ellipsoids3D per frame: the 3-sigma ellipsoid of the
                                       position (the translation block of the gtsam-chart
                                       covariance, rotated into the world: R P_tt R^T)
    errors/<stream>/translation_m      Scalars per frame
    errors/<stream>/rotation_deg       Scalars per frame
    images/query, images/keyframe      Image per frame (--images runs)

Needs ``rerun-sdk`` (``pip install -e ".[viz]"``).
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from hybridloc.errors import ConfigError
from hybridloc.io.trajectory import Trajectory
from hybridloc.lie.geometry import matrix_to_quat_xyzw

#: Half sizes of the covariance ellipsoids, in standard deviations.
ELLIPSOID_SIGMA = 3.0


def require_rerun():
    try:
        import rerun as rr
    except ImportError:
        raise ConfigError("--rerun needs the rerun SDK: pip install -e '.[viz]'") from None
    return rr


def position_ellipsoids(R: np.ndarray, covs: np.ndarray, sigma: float = ELLIPSOID_SIGMA
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Half sizes (N, 3) and xyzw quaternions (N, 4) of the position ellipsoids of poses
    ``R`` with gtsam-chart covariances ``covs``: the eigen-decomposition of ``R P_tt R^T``."""
    P = R @ covs[:, 3:, 3:] @ np.transpose(R, (0, 2, 1))
    w, V = np.linalg.eigh(0.5 * (P + np.transpose(P, (0, 2, 1))))
    V = V * np.where(np.linalg.det(V) < 0, -1.0, 1.0)[:, None, None]    # a rotation
    return sigma * np.sqrt(np.clip(w, 0, None)), matrix_to_quat_xyzw(V)


def write_recording(path: str | Path, groundtruth: Trajectory | None,
                    streams: Mapping[str, tuple[Trajectory, np.ndarray | None, np.ndarray]],
                    errors: Mapping[str, Mapping[str, np.ndarray]] | None = None,
                    images: Sequence[tuple[np.ndarray, np.ndarray | None]] | None = None,
                    application: str = "hybridloc") -> Path:
    """Write a recording to ``path``. ``streams[name] = (trajectory, covs or None, frame
    indices)`` (the frames of the run each pose belongs to); ``errors[name]``: per-pose
    ``translation`` (m) and ``rotation_deg``; ``images``: per run frame ``(query, keyframe or
    None)`` RGB arrays. The file is written whole or not at all (a temporary file renamed)."""
    rr = require_rerun()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    rec = rr.RecordingStream(application)
    rec.save(str(tmp))
    try:
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        if groundtruth is not None:
            rec.log("world/groundtruth/path", rr.LineStrips3D([groundtruth.t]), static=True)
        for name, (tr, _, _) in streams.items():
            rec.log(f"world/{name}/path", rr.LineStrips3D([tr.t]), static=True)
        per_frame: dict[int, list] = {}
        for name, (tr, covs, frames) in streams.items():
            q = matrix_to_quat_xyzw(tr.R)
            half, quat = position_ellipsoids(tr.R, covs) if covs is not None else (None, None)
            err = (errors or {}).get(name)
            for i, k in enumerate(np.asarray(frames, dtype=int)):
                per_frame.setdefault(int(k), []).append((name, tr, i, q, half, quat, err))
        n = max(per_frame) + 1 if per_frame else 0
        ts = groundtruth.timestamps if groundtruth is not None else None
        for k in range(n):
            rec.set_time("frame", sequence=k)
            if groundtruth is not None and ts is not None and k < len(ts):
                rec.set_time("time", duration=float(ts[k] - ts[0]))
                rec.log("world/groundtruth/pose", rr.Transform3D(
                    translation=groundtruth.t[k],
                    quaternion=matrix_to_quat_xyzw(groundtruth.R[k])))
            for name, tr, i, q, half, quat, err in per_frame.get(k, []):
                rec.log(f"world/{name}/pose", rr.Transform3D(translation=tr.t[i],
                                                             quaternion=q[i]))
                if half is not None:
                    rec.log(f"world/{name}/cov", rr.Ellipsoids3D(
                        centers=[tr.t[i]], half_sizes=[half[i]], quaternions=[quat[i]]))
                if err is not None:
                    rec.log(f"errors/{name}/translation_m",
                            rr.Scalars(float(err["translation"][i])))
                    rec.log(f"errors/{name}/rotation_deg",
                            rr.Scalars(float(err["rotation_deg"][i])))
            if images is not None and k < len(images):
                query, key = images[k]
                rec.log("images/query", rr.Image(query))
                if key is not None:
                    rec.log("images/keyframe", rr.Image(key))
        rec.flush()
        rec.disconnect()
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path
