"""RGB-D odometry against ground truth, frame to frame: translation and rotation error of the
relative pose of consecutive frames (median, 90th percentile), failures, ms per frame (the
odometry's mean and median, ``VOResult.ms``, and the mean with the images read from disk), and
the consistency of its covariance (mean NEES of ``Log(U^-1 U_gt)``; 6 is perfect, 3-12 is the
calibration target), for the estimators of ``hybridloc.frontends.vo.rgbd``: features (SIFT +
depth, PnP), dense (``cv2.Odometry`` RGB_DEPTH alone, as it comes) and the two together (KLT
tracks confirmed by the dense search, the default; SIFT with the dense pose where it agrees).

    python benchmarks/vo_accuracy.py FOLDER [FOLDER ...] [--frames 100] [--trackers klt,sift]
        [--dense-iters 7,7,7,10 ...] [--dense-points 0.07 ...] [--dense-first none 2,3,5,10 ...]
        [--klt-corners 500 ...]

FOLDER: a ``hybridloc synth`` output (the covariance floor is learned on its ``train`` folder,
measured on ``query``) or a TUM RGB-D folder with depth such as
``../shared/data/tum_fr1_rpy_10hz`` (learned on its first ``--split`` of the frames, measured on
the rest), so that the NEES is always of frames the calibration did not see.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from hybridloc.cli.run import parse_counts
from hybridloc.frontends.cnn.training import frame_range
from hybridloc.frontends.vo.rgbd import RGBDOdometry, VOConfig, calibrate_floor
from hybridloc.io.datasets import read_tum_rgbd
from hybridloc.lie.geometry import between, local_coordinates, rotation_angle


def split(folder: Path, fraction: float):
    """(calibration frames, measured frames) of a synth output or a TUM folder."""
    if (folder / "train").is_dir() and (folder / "query").is_dir():
        return read_tum_rgbd(folder / "train"), read_tum_rgbd(folder / "query")
    ds = read_tum_rgbd(folder)
    return ds.subset(frame_range(len(ds), (0.0, fraction))), \
        ds.subset(frame_range(len(ds), (fraction, 1.0)))


def run(ds, frames: int, cfg: VOConfig, dense_only: bool = False) -> dict:
    keep = np.flatnonzero(ds.has_pose() & np.array([f.depth is not None for f in ds.frames]))
    ds = ds.subset(keep[:frames])
    gt = ds.poses()
    vo = RGBDOdometry(ds.camera, cfg)
    et, er, nees, fails, methods, step_ms = [], [], [], 0, {}, []
    prev = None
    t0 = time.perf_counter()
    for k in range(len(ds)):
        gray, depth = ds.gray(k), ds.depth(k)
        if dense_only:                       # cv2.Odometry as it comes, no feature check
            pair, prev = prev, (gray, depth)
            if pair is None:
                continue
            t1 = time.perf_counter()
            dense = vo._dense(*pair, gray, depth)
            step_ms.append((time.perf_counter() - t1) * 1e3)
            if dense is None:
                fails += 1
                continue
            (R, t), cov = dense, None
        else:
            res = vo.step(gray, depth)
            if res is None:
                continue
            step_ms.append(res.ms)
            m = f"{res.method}/{res.tracker}" if res.tracker else res.method
            methods[m] = methods.get(m, 0) + 1
            if not res.ok:
                fails += 1
                continue
            R, t, cov = res.R, res.t, res.cov
        Rg, tg = between(gt.R[k - 1], gt.t[k - 1], gt.R[k], gt.t[k])
        et.append(np.linalg.norm(t - tg) * 1e3)
        er.append(np.degrees(rotation_angle(R.T @ Rg)))
        if cov is not None:
            e = local_coordinates(R, t, Rg, tg)
            nees.append(float(e @ np.linalg.solve(cov, e)))
    ms = (time.perf_counter() - t0) / max(1, len(ds) - 1) * 1e3
    et, er = np.array(et), np.array(er)
    return {"pairs": len(ds) - 1, "fails": fails, "t_med": np.median(et), "t_p90":
            np.percentile(et, 90), "r_med": np.median(er), "r_p90": np.percentile(er, 90),
            "nees": float(np.mean(nees)) if nees else float("nan"),
            "nees_med": float(np.median(nees)) if nees else float("nan"), "ms": ms,
            "step_ms": float(np.mean(step_ms)), "step_p50": float(np.median(step_ms)),
            "methods": methods, "size": f"{ds.camera.width}x{ds.camera.height}"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--split", type=float, default=0.6)
    ap.add_argument("--feature-width", type=int, default=VOConfig().feature_width,
                    help="SIFT on the image halved until at most this wide (default: "
                         "VOConfig's)")
    ap.add_argument("--dense-width", type=int, default=VOConfig().dense_width,
                    help="the dense search on the images halved until at most this wide")
    ap.add_argument("--dense-points", type=float, nargs="+", default=[VOConfig().dense_points],
                    help="the fraction of pixels the dense search's depth term samples "
                         "(VOConfig.dense_points); several values are measured one after "
                         "another on the same frames")
    ap.add_argument("--dense-iters", nargs="+",
                    default=[",".join(map(str, VOConfig().dense_iters))],
                    help="the dense search's iterations per pyramid level, finest first "
                         "(VOConfig.dense_iters), comma-separated; several variants are "
                         "measured one after another on the same frames")
    default_first = VOConfig().dense_first
    ap.add_argument("--dense-first", nargs="+",
                    default=[",".join(map(str, default_first)) if default_first else "none"],
                    help="the cascade's cheaper counts searched first (VOConfig.dense_first, "
                         "the library's default unless given), comma-separated, or none; "
                         "several variants are measured one after another on the same frames")
    ap.add_argument("--klt-corners", type=int, nargs="+", default=[VOConfig().klt_corners],
                    help="the KLT corners at most (VOConfig.klt_corners); several values are "
                         "measured one after another on the same frames")
    ap.add_argument("--trackers", default="klt,sift",
                    help="the feature trackers to compare (VOConfig.tracker), comma-separated")
    a = ap.parse_args()
    trackers = a.trackers.split(",")
    print(f"{'folder':<22}{'estimator':<20}{'pairs':>6}{'fails':>6}{'t med mm':>9}{'t p90':>8}"
          f"{'R med deg':>10}{'R p90':>7}{'NEES':>7}{'NEES med':>9}{'ms/frame':>9}"
          f"{'p50 ms':>7}{'w/ read':>8}")
    def counts(v: str) -> tuple[int, ...] | None:
        return tuple(parse_counts(v)) or None

    variants = [(counts(v), pts, counts(first), nc) for v in a.dense_iters
                for pts in a.dense_points for first in a.dense_first for nc in a.klt_corners]
    for folder, tracker, (iters, pts, first, nc) in ((f, tr, v) for f in a.folders
                                                     for tr in trackers for v in variants):
        fw = {"feature_width": a.feature_width, "tracker": tracker,
              "dense_width": a.dense_width, "dense_points": pts,
              "dense_iters": iters, "dense_first": first, "klt_corners": nc}
        train, query = split(folder, a.split)
        cal = calibrate_floor(train, VOConfig(**fw))
        print(f"{folder.name}, tracker {tracker}, dense iterations {iters}, points {pts}, "
              f"first {first}, corners {nc}: "
              f"floor learned on "
              f"{cal.pairs} training pairs: "
              f"{cal.floor_rad:.4f} rad, {cal.floor_m * 1e3:.2f} mm, scale {cal.cov_scale:.2f} "
              f"(dense poses {cal.dense_cov_scale:.3f}, {cal.dense_pairs} pairs) "
              f"(training NEES "
              f"{cal.nees_fit:.1f} -> {cal.nees_calibrated:.1f})")
        floor = {"floor_rad": cal.floor_rad, "floor_m": cal.floor_m,
                 "cov_scale": cal.cov_scale, "dense_cov_scale": cal.dense_cov_scale, **fw}
        for name, cfg, dense_only in ((f"{tracker}", None, False),
                                      ("dense (cv2.Odometry)", VOConfig(**fw), True),
                                      (f"{tracker} + dense", VOConfig(**floor), False)):
            if dense_only and tracker != trackers[0] and len(variants) == 1:
                continue                     # the same with every tracker
            if cfg is None:
                if tracker == "klt":
                    continue                 # KLT poses are kept only where dense confirms
                cfg = VOConfig(dense=False, **floor)
            r = run(query, a.frames, cfg, dense_only)
            label = f"{folder.name[:12]} {r['size']}"
            print(f"{label:<22}{name:<20}{r['pairs']:>6}{r['fails']:>6}{r['t_med']:>9.2f}"
                  f"{r['t_p90']:>8.2f}{r['r_med']:>10.3f}{r['r_p90']:>7.3f}{r['nees']:>7.1f}"
                  f"{r['nees_med']:>9.1f}{r['step_ms']:>9.1f}{r['step_p50']:>7.1f}{r['ms']:>8.1f}  "
                  f"{r['methods'] or ''}")


if __name__ == "__main__":
    main()
