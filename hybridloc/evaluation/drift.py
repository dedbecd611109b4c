"""Drift per distance travelled: RPE over path-length pairs (evo's ``delta_unit=meters``) and
KITTI's segment errors.

* :func:`rpe_by_distance`: the pairs of :func:`path_pairs` (evo's
  ``filters.filter_pairs_by_path`` with ``all_pairs=False`` on the reference, as evo's RPE with
  ``pairs_from_reference=True``: from frame ``i``, the first ``j`` whose accumulated reference
  path from ``i`` reaches ``delta`` m), errors as evo's RPE
  (``E_ij = (ref_i^-1 ref_j)^-1 (est_i^-1 est_j)``); and per metre, each pair's error over its
  reference path length.
* :func:`kitti_segments`: the KITTI odometry devkit's errors: from every ``step``-th frame, for
  each length ``L``, the first frame whose path distance exceeds ``L``; translation error in %
  of ``L`` and rotation in degrees per metre.

A new segment (sequence) of the reference starts anew: no pair spans two.
"""
from __future__ import annotations

from typing import Any, Iterable, Sequence

import numpy as np

from hybridloc.evaluation.metrics import evo_stats
from hybridloc.io.trajectory import Trajectory
from hybridloc.lie.geometry import between, rotation_angle

#: Default KITTI-style segment lengths (m): indoor sequences (7-Scenes, TUM) travel metres.
SEGMENT_LENGTHS = (0.5, 1.0, 2.0, 4.0, 8.0)


def _segments(traj: Trajectory) -> Iterable[np.ndarray]:
    for s in np.unique(traj.segments):
        yield np.flatnonzero(traj.segments == s)


def path_pairs(positions: np.ndarray, delta: float) -> tuple[np.ndarray, np.ndarray]:
    """evo's consecutive path pairs: ``(i, j)`` with the path from ``i`` to ``j`` the first to
    reach ``delta`` metres, the next pair starting at ``j``."""
    step = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    ids, path = [0], 0.0
    for k, d in enumerate(step, start=1):
        path += float(d)
        if path >= delta:
            ids.append(k)
            path = 0.0
    return np.array(ids[:-1], dtype=int), np.array(ids[1:], dtype=int)


def _pair_errors(est: Trajectory, ref: Trajectory, i: np.ndarray, j: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    Rr, tr = between(ref.R[i], ref.t[i], ref.R[j], ref.t[j])
    Re, te = between(est.R[i], est.t[i], est.R[j], est.t[j])
    R, t = between(Rr, tr, Re, te)
    return np.linalg.norm(t, axis=-1), np.degrees(rotation_angle(R))


def rpe_by_distance(est: Trajectory, ref: Trajectory, delta: float) -> dict[str, np.ndarray]:
    """Per pair (within each reference segment): ``translation`` (m) and ``rotation_deg`` as
    evo's RPE with ``delta`` metres, ``path`` (m, the reference path of the pair),
    ``translation_per_m`` and ``rotation_deg_per_m`` (each over ``path``)."""
    out: dict[str, list] = {k: [] for k in ("translation", "rotation_deg", "path")}
    for idx in _segments(ref):
        if len(idx) < 2:
            continue
        pos = ref.t[idx]
        i, j = path_pairs(pos, delta)
        if not len(i):
            continue
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))])
        t_err, r_err = _pair_errors(est.subset(idx), ref.subset(idx), i, j)
        out["translation"].append(t_err)
        out["rotation_deg"].append(r_err)
        out["path"].append(cum[j] - cum[i])
    res = {k: np.concatenate(v) if v else np.zeros(0) for k, v in out.items()}
    with np.errstate(divide="ignore", invalid="ignore"):
        res["translation_per_m"] = res["translation"] / res["path"]
        res["rotation_deg_per_m"] = res["rotation_deg"] / res["path"]
    return res


def kitti_segments(est: Trajectory, ref: Trajectory,
                   lengths: Sequence[float] = SEGMENT_LENGTHS, step: int = 10
                   ) -> dict[str, Any]:
    """KITTI devkit segment errors: per length ``{"translation_pct", "rotation_deg_per_m",
    "pairs"}`` (means over the pairs), and ``all``: the mean over every pair of every length
    (KITTI's headline numbers); lengths with no pair are left out."""
    per: dict[float, tuple[list, list]] = {float(L): ([], []) for L in lengths}
    for idx in _segments(ref):
        pos = ref.t[idx]
        if len(idx) < 2:
            continue
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))])
        e_seg, r_seg = est.subset(idx), ref.subset(idx)
        for L in per:
            first = np.arange(0, len(idx), step)
            last = np.searchsorted(cum, cum[first] + L, side="right")
            ok = last < len(idx)
            i, j = first[ok], last[ok]
            if not len(i):
                continue
            t_err, r_err = _pair_errors(e_seg, r_seg, i, j)
            per[L][0].append(t_err / L)
            per[L][1].append(r_err / L)
    out: dict[str, Any] = {}
    t_all, r_all = [], []
    for L, (ts, rs) in per.items():
        if not ts:
            continue
        t, r = np.concatenate(ts), np.concatenate(rs)
        out[f"{L:g}"] = {"translation_pct": float(100 * t.mean()),
                         "rotation_deg_per_m": float(r.mean()), "pairs": int(len(t))}
        t_all.append(t)
        r_all.append(r)
    if t_all:
        t, r = np.concatenate(t_all), np.concatenate(r_all)
        out["all"] = {"translation_pct": float(100 * t.mean()),
                      "rotation_deg_per_m": float(r.mean()), "pairs": int(len(t))}
    return out


def drift_summary(est: Trajectory, ref: Trajectory, delta: float = 1.0,
                  lengths: Sequence[float] = SEGMENT_LENGTHS) -> dict[str, Any]:
    """The metrics.json blocks ``rpe_per_m`` (``delta_m``, ``pairs``, evo statistics of
    ``translation_per_m`` and ``rotation_deg_per_m`` over the pairs of :func:`rpe_by_distance`;
    empty statistics when the path is shorter than ``delta``) and ``kitti``
    (:func:`kitti_segments`)."""
    r = rpe_by_distance(est, ref, delta)
    ok = r["path"] > 0
    block: dict[str, Any] = {"delta_m": delta, "pairs": int(ok.sum())}
    for k in ("translation_per_m", "rotation_deg_per_m"):
        block[k] = evo_stats(r[k][ok]) if ok.any() else {}
    return {"rpe_per_m": block, "kitti": kitti_segments(est, ref, lengths)}
