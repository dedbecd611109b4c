"""The paper's error metrics, their statistics, Table 1, and evo-equivalent ATE / RPE.

Per frame, for an estimate ``(R, t)`` and its ground truth ``(R*, t*)`` (both camera-to-world):

* eq. (10), translation: ``Delta t = |t - t*|`` (metres);
* eq. (9), chordal rotation distance: ``Delta R = |R - R*|_F = 2 sqrt(2) |sin(theta / 2)|``
  with ``theta`` the angle of ``R*^T R``; ``rotation_deg`` is that angle in degrees.

Statistics over frames are min, max, mean, variance (population, as the paper), median, RMSE.

ATE and RPE follow evo's definitions exactly (``evo.core.metrics.APE`` / ``RPE``): the error
pose is ``E_i = ref_i^-1 est_i`` (APE) or ``E_ij = (ref_i^-1 ref_j)^-1 (est_i^-1 est_j)`` (RPE,
``j = i + delta`` frames), reduced by a pose relation (translation part, rotation angle, chordal
rotation part, full transformation), optionally after Umeyama alignment of the estimate (SE(3)
or Sim(3)). Nothing here reads files or plots.
"""
from __future__ import annotations

from typing import Iterable, Literal, Mapping, Sequence

import numpy as np

from hybridloc.errors import InputError
from hybridloc.io.trajectory import Trajectory
from hybridloc.lie.geometry import Array, between, rotation_angle

Relation = Literal["translation_part", "rotation_angle_deg", "rotation_angle_rad",
                   "rotation_part", "full_transformation"]
Alignment = Literal["none", "se3", "sim3"]


# ----------------------------------------------------------------------- the paper's errors

def translation_error(t_est: Array, t_gt: Array) -> Array:
    """Eq. (10): Euclidean distance of positions, (N, 3) x (N, 3) -> (N,) metres."""
    return np.linalg.norm(np.asarray(t_est) - np.asarray(t_gt), axis=-1)


def chordal_distance(R_est: Array, R_gt: Array) -> Array:
    """Eq. (9): Frobenius norm of ``R_est - R_gt``, (N, 3, 3) x (N, 3, 3) -> (N,)."""
    return np.linalg.norm(np.asarray(R_est) - np.asarray(R_gt), axis=(-2, -1))


def rotation_error_deg(R_est: Array, R_gt: Array) -> Array:
    """Angle of ``R_gt^T R_est`` in degrees, (N,)."""
    return np.degrees(rotation_angle(np.swapaxes(R_gt, -1, -2) @ R_est))


#: The relocalization community's recall thresholds (m, degrees): 1 cm/1 deg, 2 cm/2 deg,
#: 5 cm/5 deg, 10 cm/5 deg and 25 cm/2 deg.
RECALL_THRESHOLDS: tuple[tuple[float, float], ...] = ((0.01, 1.0), (0.02, 2.0), (0.05, 5.0),
                                                       (0.10, 5.0), (0.25, 2.0))


def recall_key(m: float, deg: float) -> str:
    """``"5cm_5deg"``-style name of a threshold pair (m, degrees)."""
    return f"{m * 100:g}cm_{deg:g}deg"


def recall(est: Trajectory, gt: Trajectory,
           thresholds: Sequence[tuple[float, float]] = RECALL_THRESHOLDS) -> dict[str, float]:
    """Relocalization recall: for each ``(metres, degrees)`` pair the fraction of frames whose
    translation error is at most the metres and whose rotation error is at most the degrees."""
    et = translation_error(est.t, gt.t)
    er = rotation_error_deg(est.R, gt.R)
    return {recall_key(m, d): float(np.mean((et <= m) & (er <= d))) for m, d in thresholds}


def parse_recall_thresholds(text: str) -> tuple[tuple[float, float], ...]:
    """``"0.05,5;0.1,5"`` -> ``((0.05, 5.0), (0.1, 5.0))`` (metres, degrees; both > 0)."""
    out = []
    for part in text.split(";"):
        try:
            m, d = (float(x) for x in part.split(","))
        except ValueError:
            raise InputError(f"recall thresholds {text!r}: expected 'M,DEG;M,DEG;...'") from None
        if not (m > 0 and d > 0 and np.isfinite(m) and np.isfinite(d)):
            raise InputError(f"recall threshold {part!r}: both values must be > 0")
        out.append((m, d))
    return tuple(out)


def stats(x: Array) -> dict[str, float]:
    """``min, max, mean, var`` (population), ``median``, ``rmse`` of a 1-D array."""
    x = np.asarray(x, dtype=np.float64)
    if len(x) == 0:
        return {k: float("nan") for k in ("min", "max", "mean", "var", "median", "rmse")}
    return {"min": float(x.min()), "max": float(x.max()), "mean": float(x.mean()),
            "var": float(x.var()), "median": float(np.median(x)),
            "rmse": float(np.sqrt(np.mean(x * x)))}


def frame_errors(est: Trajectory, gt: Trajectory) -> dict[str, Array]:
    """Per-frame ``translation`` (m), ``rotation`` (chordal) and ``rotation_deg`` of an estimate
    against ground truth of the same length (already associated)."""
    if len(est) != len(gt):
        raise ValueError(f"estimate has {len(est)} poses, ground truth {len(gt)}: associate first")
    return {"translation": translation_error(est.t, gt.t),
            "rotation": chordal_distance(est.R, gt.R),
            "rotation_deg": rotation_error_deg(est.R, gt.R)}


def paper_statistics(est: Trajectory, gt: Trajectory) -> dict[str, dict[str, float]]:
    """:func:`stats` of each of :func:`frame_errors`."""
    return {k: stats(v) for k, v in frame_errors(est, gt).items()}


# ------------------------------------------------------------------------------- Table 1

TABLE1_STATS = ("min", "max", "mean", "var")


def table1(single: Mapping[str, Trajectory], runs: Sequence[Trajectory], gt: Trajectory,
           pf_name: str = "pf") -> dict[str, dict[str, float]]:
    """The paper's Table 1: rows for each single estimate (``unfused``, ``fused``) and the
    particle filter's upper and lower bound over repeated runs, each for translation (m) and
    chordal rotation.

    Row keys are ``"<name>.translation"`` / ``"<name>.rotation"`` with name one of ``single``'s
    keys, ``"<pf_name>_upper"`` or ``"<pf_name>_lower"``; each row holds min, max, mean, var.
    The upper (lower) bound of a statistic is its largest (smallest) value over the runs.
    """
    rows: dict[str, dict[str, float]] = {}
    for name, est in single.items():
        s = paper_statistics(est, gt)
        for q in ("translation", "rotation"):
            rows[f"{name}.{q}"] = {k: s[q][k] for k in TABLE1_STATS}
    if runs:
        per_run = [paper_statistics(r, gt) for r in runs]
        for q in ("translation", "rotation"):
            vals = {k: np.array([s[q][k] for s in per_run]) for k in TABLE1_STATS}
            rows[f"{pf_name}_upper.{q}"] = {k: float(v.max()) for k, v in vals.items()}
            rows[f"{pf_name}_lower.{q}"] = {k: float(v.min()) for k, v in vals.items()}
    return rows


# --------------------------------------------------------------------------- evo's metrics

def check_alignable(positions: Array, alignment: str) -> None:
    """Raise :class:`InputError` when an ``se3``/``sim3`` alignment of these positions (N, 3)
    is not unique: fewer than 3 frames, or all on one line (the rotation about it is free, and
    an ATE after it says nothing)."""
    p = np.asarray(positions, dtype=np.float64)
    if len(p) < 3:
        raise InputError(f"--alignment {alignment} needs at least 3 frames, got {len(p)}")
    sv = np.linalg.svd(p - p.mean(0), compute_uv=False)
    if not sv[1] > 1e-9 * max(sv[0], 1e-300):
        raise InputError(f"--alignment {alignment}: the {len(p)} positions lie on a line, so the "
                         "alignment is not unique")


def umeyama(x: Array, y: Array, with_scale: bool = False) -> tuple[Array, Array, float]:
    """Least-squares ``y ~ c R x + t`` for point sets x, y of shape (N, 3) (Umeyama 1991).

    Returns ``(R (3,3), t (3,), c)``; ``c = 1`` without scale.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if len(x) < 2:
        raise ValueError("Umeyama alignment needs at least 2 points")
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    sigma_x = (xc * xc).sum(1).mean()
    cov = yc.T @ xc / len(x)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    c = float(np.trace(np.diag(D) @ S) / sigma_x) if with_scale else 1.0
    return R, my - c * R @ mx, c


def align(est: Trajectory, ref: Trajectory, alignment: Alignment = "none") -> Trajectory:
    """The estimate mapped onto the reference frame by Umeyama (``se3`` or ``sim3``), as evo's
    ``PoseTrajectory3D.align``: positions scaled by c, then every pose left-multiplied."""
    if alignment == "none":
        return est
    check_alignable(est.t, alignment)
    R, t, c = umeyama(est.t, ref.t, with_scale=(alignment == "sim3"))
    return Trajectory(est.timestamps, R @ est.R, c * est.t @ R.T + t, est.names, est.segments)


def _relation(R: Array, t: Array, relation: Relation) -> Array:
    if relation == "translation_part":
        return np.linalg.norm(t, axis=-1)
    if relation == "rotation_angle_rad":
        return rotation_angle(R)
    if relation == "rotation_angle_deg":
        return np.degrees(rotation_angle(R))
    if relation == "rotation_part":
        return np.linalg.norm(R - np.eye(3), axis=(-2, -1))
    if relation == "full_transformation":
        E = np.zeros(R.shape[:-2] + (4, 4))
        E[..., :3, :3] = R - np.eye(3)
        E[..., :3, 3] = t
        return np.linalg.norm(E, axis=(-2, -1))
    raise ValueError(f"unknown pose relation {relation!r}")


def evo_stats(e: Array) -> dict[str, float]:
    """evo's statistics: rmse, mean, median, std, min, max, sse."""
    e = np.asarray(e, dtype=np.float64)
    return {"rmse": float(np.sqrt(np.mean(e * e))), "mean": float(e.mean()),
            "median": float(np.median(e)), "std": float(e.std()), "min": float(e.min()),
            "max": float(e.max()), "sse": float((e * e).sum())}


def ape(est: Trajectory, ref: Trajectory, relation: Relation = "translation_part",
        alignment: Alignment = "none") -> Array:
    """Absolute pose error per frame, as ``evo.core.metrics.APE`` (associated trajectories)."""
    est = align(est, ref, alignment)
    R, t = between(ref.R, ref.t, est.R, est.t)
    return _relation(R, t, relation)


def rpe(est: Trajectory, ref: Trajectory, relation: Relation = "translation_part",
        delta: int = 1, alignment: Alignment = "none") -> Array:
    """Relative pose error over ``delta`` frames, as ``evo.core.metrics.RPE`` with
    ``delta_unit=frames, all_pairs=False`` (pairs (i, i + delta), i = 0, delta, 2 delta, ...)."""
    est = align(est, ref, alignment)
    i = np.arange(0, len(ref) - delta, delta)
    j = i + delta
    Rr, tr = between(ref.R[i], ref.t[i], ref.R[j], ref.t[j])
    Re, te = between(est.R[i], est.t[i], est.R[j], est.t[j])
    R, t = between(Rr, tr, Re, te)
    return _relation(R, t, relation)


def ate_rpe_summary(est: Trajectory, ref: Trajectory, alignment: Alignment = "none",
                    delta: int = 1) -> dict[str, dict[str, dict[str, float]]]:
    """ATE and RPE statistics for translation (m) and rotation angle (deg), evo's definitions.

    ``{"ate": {"translation": evo_stats, "rotation_deg": evo_stats, "alignment": ...},
    "rpe": {...}}``. RPE pairs that cross a segment boundary are dropped.
    """
    out: dict = {"ate": {"alignment": alignment}, "rpe": {"alignment": alignment, "delta": delta}}
    aligned = align(est, ref, alignment)
    for key, rel in (("translation", "translation_part"), ("rotation_deg", "rotation_angle_deg")):
        out["ate"][key] = evo_stats(ape(aligned, ref, rel))  # type: ignore[arg-type]
        parts = [rpe(aligned.subset(m), ref.subset(m), rel, delta)  # type: ignore[arg-type]
                 for m in _segment_masks(ref) if m.sum() > delta]
        e = np.concatenate(parts) if parts else np.zeros(0)
        out["rpe"][key] = evo_stats(e) if len(e) else {}
    return out


def _segment_masks(traj: Trajectory) -> Iterable[np.ndarray]:
    for s in np.unique(traj.segments):
        yield traj.segments == s


def running_mean_error(frames: Trajectory, valid: np.ndarray, gt: Trajectory) -> np.ndarray:
    """The simplest causal reference of a smoother with exact motion: per frame, the norm of the
    mean world-frame translation error of the valid frames from its sequence's start to it
    (what a rigid ground-truth chain estimated causally from the raw translations makes of
    them). ``frames`` and ``gt`` are associated; ``valid`` marks the frames with a
    measurement."""
    valid = np.asarray(valid, dtype=bool)
    e = np.where(valid[:, None], frames.t - gt.t, 0.0)
    out = np.zeros(len(e))
    for seg in np.unique(gt.segments):
        i = np.flatnonzero(gt.segments == seg)
        n = np.maximum(np.cumsum(valid[i]), 1)[:, None]
        out[i] = np.linalg.norm(np.cumsum(e[i], 0) / n, axis=1)
    return out
