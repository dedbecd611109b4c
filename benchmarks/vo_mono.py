"""Monocular odometry against ground truth, frame to frame: the rotation error and the
translation *direction* error (degrees; the scale is not observed) of consecutive frames
(median, 90th percentile), how many pairs were rotation only or failed, ms per frame, and the
consistency of the covariance (mean NEES against the true motion: 5 is perfect for an
essential fit, 3 for rotation only; reported per degree of freedom times 6, so that 6 is
perfect and 3-12 is the issue's calibration target, as for the RGB-D odometry).

Beside it, as a reference, OpenCV 5's ``cv2.slam.VisualOdometry`` (SIFT, brute-force matcher,
default parameters): its per-frame relative rotation and direction, from ``getLastPose``.

    python benchmarks/vo_mono.py FOLDER [FOLDER ...] [--frames 100] [--opencv] [--threads 1]
        [--stages]

FOLDER: a ``hybridloc synth`` output (calibrated on ``train``, measured on ``query``) or a TUM
folder such as ``../shared/data/tum_fr1_rpy_10hz`` (calibrated on its first ``--split``).
Direction errors count the pairs whose true translation is at least ``--min-baseline`` m.
"""
from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from hybridloc.frontends.vo.mono import MonoConfig, MonoOdometry, calibrate_mono, relative_nees
from hybridloc.lie.geometry import between, rotation_angle

try:
    from vo_accuracy import split
except ImportError:                                  # run as a module
    from benchmarks.vo_accuracy import split


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def summary(er: list, ed: list, nees: list, dof: list, n: int, fails: int, rot: int,
            ms: float) -> dict:
    def q(v: list, p: float) -> float:
        return float(np.percentile(v, p)) if len(v) else float("nan")
    return {"pairs": n, "failed": fails, "rotation_only": rot,
            "rot_med_deg": q(er, 50), "rot_p90_deg": q(er, 90),
            "dir_med_deg": q(ed, 50), "dir_p90_deg": q(ed, 90), "dir_pairs": len(ed),
            "nees6": 6 * float(np.sum(nees) / np.sum(dof)) if dof else float("nan"),
            "ms": ms}


def run(ds, frames: int, cfg: MonoConfig, min_baseline: float) -> dict:
    ds = ds.subset(np.flatnonzero(ds.has_pose())[:frames])
    gt = ds.poses()
    vo = MonoOdometry(ds.camera, cfg)
    er, ed, nees, dof, fails, rot, ms = [], [], [], [], 0, 0, []
    for k in range(len(ds)):
        r = vo.step(ds.gray(k))
        if r is None:
            continue
        if not r.ok:
            fails += 1
            continue
        ms.append(r.ms)
        Rg, tg = between(gt.R[k - 1], gt.t[k - 1], gt.R[k], gt.t[k])
        er.append(float(np.degrees(rotation_angle(r.R.T @ Rg))))
        rot += r.method == "rotation"
        if r.method == "essential" and np.linalg.norm(tg) >= min_baseline:
            ed.append(angle_deg(r.t, tg))
        if r.method == "rotation" or np.linalg.norm(tg) >= 1e-3:
            x, m = relative_nees(r, Rg, tg)
            nees.append(x)
            dof.append(m)
    return summary(er, ed, nees, dof, len(ds) - 1, fails, rot, float(np.mean(ms)))


def run_opencv(ds, frames: int, min_baseline: float) -> dict:
    ds = ds.subset(np.flatnonzero(ds.has_pose())[:frames])
    gt = ds.poses()
    K = ds.camera.K.astype(np.float64)
    dist = np.array(ds.camera.dist, dtype=np.float64)
    vo = cv2.slam.VisualOdometry.create(cv2.SIFT_create(1000), cv2.BFMatcher(cv2.NORM_L2), K,
                                        dist)
    er, ed, fails, prev, ms = [], [], 0, None, []
    for k in range(len(ds)):
        img = cv2.cvtColor(ds.gray(k), cv2.COLOR_GRAY2BGR)
        t0 = time.perf_counter()
        try:
            ok = vo.processFrame(img)
        except cv2.error:                    # measured: solvePoly's assertion on a rendered room
            vo.reset()
            ok = False
        ms.append((time.perf_counter() - t0) * 1e3)
        T = vo.getLastPose() if ok else None
        if T is None or np.asarray(T).size != 16:
            if k > 0:
                fails += 1
            prev = None
            continue
        # world-to-camera in the map's frame and scale (measured: its inverse is the
        # camera-to-world pose; read as camera-to-world its rotations are 4-16 degrees off)
        T = np.linalg.inv(np.asarray(T, dtype=np.float64))
        if prev is not None:
            Rr, tr = between(prev[:3, :3], prev[:3, 3], T[:3, :3], T[:3, 3])
            Rg, tg = between(gt.R[k - 1], gt.t[k - 1], gt.R[k], gt.t[k])
            er.append(float(np.degrees(rotation_angle(Rr.T @ Rg))))
            if np.linalg.norm(tg) >= min_baseline and np.linalg.norm(tr) > 0:
                ed.append(angle_deg(tr, tg))
        elif k > 0:
            fails += 1
        prev = T
    return summary(er, ed, [], [], len(ds) - 1, fails, 0, float(np.mean(ms)))


#: The stages ``--stages`` times in place: (module attribute or MonoOdometry method, label).
STAGES = (("sift_keypoints", "SIFT"), ("MonoOdometry._estimate", "the pair's estimate"),
          ("MonoOdometry._refine", "refinements (all)"),
          ("MonoOdometry._choose", "the candidates' choice (its refinements included)"),
          ("ratio_matches", "ratio test"), ("cv2.recoverPose", "recoverPose"),
          ("MonoOdometry._homography_candidates", "homography"),
          ("cv2.findEssentialMat", "essential (USAC)"))


def stage_split(ds, frames: int, cfg: MonoConfig) -> tuple[float, dict[str, float]]:
    """ms per frame of the whole step and of each of :data:`STAGES` (wrapped in place for this
    run, restored after), the images in memory."""
    import hybridloc.frontends.vo.mono as M
    ds = ds.subset(np.flatnonzero(ds.has_pose())[:frames])
    grays = [ds.gray(k) for k in range(len(ds))]
    spent = dict.fromkeys([label for _, label in STAGES], 0.0)
    saved = []
    for name, label in STAGES:
        owner_name, _, attr = name.rpartition(".")
        owner = {"": M, "MonoOdometry": M.MonoOdometry, "cv2": M.cv2}[owner_name]
        f = getattr(owner, attr)
        saved.append((owner, attr, f))

        def timed(*a, _f=f, _label=label, **k):
            t0 = time.perf_counter()
            try:
                return _f(*a, **k)
            finally:
                spent[_label] += time.perf_counter() - t0
        setattr(owner, attr, timed)
    try:
        vo = MonoOdometry(ds.camera, cfg)
        t0 = time.perf_counter()
        for g in grays:
            vo.step(g)
        total = time.perf_counter() - t0
    finally:
        for owner, attr, f in saved:
            setattr(owner, attr, f)
    n = max(1, len(grays) - 1)
    return total / n * 1e3, {k: v / n * 1e3 for k, v in spent.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--split", type=float, default=0.6)
    ap.add_argument("--min-baseline", type=float, default=0.005)
    ap.add_argument("--feature-width", type=int, default=MonoConfig().feature_width)
    ap.add_argument("--opencv", action="store_true",
                    help="also cv2.slam.VisualOdometry as it comes")
    ap.add_argument("--threads", type=int, default=1,
                    help="OpenCV's worker threads (1: the odometry alone on one core, as beside "
                         "the CNN in the localizer; 2: both cores of this machine)")
    ap.add_argument("--stages", action="store_true",
                    help="also where a frame's time goes (each stage timed in place)")
    a = ap.parse_args()
    cv2.setNumThreads(a.threads)
    head = ("| folder | estimator | pairs | failed | rotation only | rot med / p90 (deg) | "
            "dir med / p90 (deg, pairs) | NEES (6 ideal) | ms/frame |")
    print(head)
    print("|" + "---|" * 9)
    for f in a.folders:
        cal_ds, ds = split(f, a.split)
        cfg = MonoConfig(feature_width=a.feature_width)
        cal = calibrate_mono(cal_ds, cfg)
        calibrated = replace(cfg, cov_scale=cal.cov_scale, floor_rad=cal.floor_rad,
                             floor_dir=cal.floor_dir)
        rows = {"mono (hybridloc)": run(ds, a.frames, calibrated, a.min_baseline)}
        if a.opencv:
            rows["cv2.slam.VisualOdometry"] = run_opencv(ds, a.frames, a.min_baseline)
        label = f"{f.parent.name}/{f.name}" if f.name == "data" else f.name
        for name, s in rows.items():
            print(f"| {label} | {name} | {s['pairs']} | {s['failed']} | {s['rotation_only']} "
                  f"| {s['rot_med_deg']:.3f} / {s['rot_p90_deg']:.3f} | {s['dir_med_deg']:.1f} / "
                  f"{s['dir_p90_deg']:.1f} ({s['dir_pairs']}) | {s['nees6']:.2f} | "
                  f"{s['ms']:.1f} |")
        print(f"<!-- {label}: calibration cov_scale {cal.cov_scale:.3g}, floor "
              f"{np.degrees(cal.floor_rad):.3f} deg rotation, {np.degrees(cal.floor_dir):.2f} deg "
              f"direction, from {cal.pairs} pairs ({cal.rotation_pairs} rotation only); NEES "
              f"{cal.nees_fit:.1f} -> {cal.nees_calibrated:.1f} -->")
        if a.stages:
            total, parts = stage_split(ds, a.frames, calibrated)
            print(f"\n{label}, ms per frame ({a.threads} OpenCV thread(s)): total {total:.2f}; "
                  + "; ".join(f"{k} {v:.2f}" for k, v in parts.items()) + "\n")


if __name__ == "__main__":
    main()
