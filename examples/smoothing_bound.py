"""How far can smoothing go on a relocalizer stream? A reference: the batch optimum over the
raw measurements (robust Cauchy priors) tied by oracle motion (ground-truth differences) between
factors, once with the paper's motion noise as their covariance (5% of the input, at least
1 mm / 1 mrad per frame: a chain that may bend by centimetres over a sequence) and once with
the oracle's own accuracy (``--factor-std``, default 1e-5 rad and m per frame, but at least
``--sigma`` / ``MAX_STIFFNESS``, the backend's numerical limit: a chain held rigid, so that every
measurement of a sequence averages into every frame). The first is what
the paper's noise model allows; the second is the limit of motion constraints alone. A third
row per stream, ``causal mean``, is a causal reference: the running mean of the raw translation
errors from each sequence's start. Last, how correlated the raw errors are: their white part
(frame-to-frame change) and their autocorrelation over 1, 10, 30 and 100 frames, and the
camera's accelerations as the constant-velocity graph counts them, from ground truth and from
the measurements (``--cv-acc measured``).

    python examples/smoothing_bound.py --scenes chess fire heads office --methods dsac_rgb
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from hybridloc.app.config import MotionConfig
from hybridloc.app.sources import make_motion, seven_scenes_stream
from hybridloc.backends.batch import BatchConfig, BatchSmoother
from hybridloc.backends.factors import (
    MAX_STIFFNESS,
    GraphInput,
    measured_cv_acc,
    motion_cv_acc,
)
from hybridloc.evaluation.metrics import frame_errors, running_mean_error


def error_autocorrelation(s, lags=(1, 10, 30, 100), gross: float = 0.5) -> tuple[float, list]:
    """How much of the raw translation error a causal filter could average away: the white
    part (median frame-to-frame change of the error over sqrt(2), m) and the error's
    autocorrelation at ``lags`` frames within a sequence (frames with errors over ``gross`` m
    left out, so that a few gross failures do not dominate)."""
    e = s.frames.t - s.groundtruth.t
    seg = s.groundtruth.segments
    ok = s.valid & (np.linalg.norm(e, axis=1) < gross)
    e = e - e[ok].mean(0)
    pair = (seg[1:] == seg[:-1]) & ok[1:] & ok[:-1]
    white = float(np.median(np.linalg.norm(e[1:][pair] - e[:-1][pair], axis=1)) / np.sqrt(2))
    var = np.mean(np.sum(e[ok] ** 2, 1))
    ac = []
    for lag in lags:
        p = (seg[lag:] == seg[:-lag]) & ok[lag:] & ok[:-lag]
        ac.append(float(np.mean(np.sum(e[lag:][p] * e[:-lag][p], 1)) / var))
    return white, ac


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path,
                    default=Path("../shared/data/7scenes_relocalizer_estimates"))
    ap.add_argument("--scenes", nargs="+", default=["chess", "fire", "heads", "office"])
    ap.add_argument("--methods", nargs="+", default=["dsac_rgb"])
    ap.add_argument("--sigma", type=float, default=0.03, help="prior std (m and rad)")
    ap.add_argument("--factor-std", type=float, default=1e-5,
                    help="between factor std of the exact oracle (rad and m per frame)")
    a = ap.parse_args()
    print(f"{'stream':<20}{'between factors':<17}{'raw mean':>10}{'bound mean':>12}{'ratio':>7}"
          f"{'raw max':>9}{'bound max':>11}{'ratio':>7}")
    for scene in a.scenes:
        for m in a.methods:
            s = seven_scenes_stream(a.data, scene, m)
            name = f"{scene}_{m}"
            r = frame_errors(s.frames.subset(s.valid), s.groundtruth.subset(s.valid))["translation"]

            def row(label: str, e: np.ndarray) -> None:
                print(f"{name:<20}{label:<17}{r.mean():>10.4f}{e.mean():>12.4f}"
                      f"{e.mean() / r.mean():>7.2f}{r.max():>9.3f}{e.max():>11.3f}"
                      f"{e.max() / r.max():>7.2f}")

            prior = np.tile(np.diag([a.sigma ** 2] * 6), (len(s), 1, 1))
            cfg = BatchConfig(robust="cauchy", robust_threshold=2.0, covariances=False)
            # the backend keeps between factors at most MAX_STIFFNESS times tighter than the priors
            eff = max(a.factor_std, a.sigma / MAX_STIFFNESS)
            for label, std in (("paper noise", 0.0), (f"exact, {eff:.0e}", a.factor_std)):
                oracle = make_motion(MotionConfig("oracle", oracle_factor_std=std), s)
                g = GraphInput(s.frames, prior, [oracle.motion(k) for k in range(len(s))], s.valid)
                b = BatchSmoother(cfg).run(g).streams["batch"].trajectory
                row(label, frame_errors(b, s.groundtruth)["translation"])
            row("causal mean", running_mean_error(s.frames, s.valid, s.groundtruth))
            white, ac = error_autocorrelation(s)
            print(f"{'':<20}error: white part {white:.4f} m, autocorrelation at 1/10/30/100 "
                  f"frames {' '.join(f'{x:.2f}' for x in ac)}")
            gr, gtr = measured_cv_acc(s.groundtruth)
            mr, mtr = measured_cv_acc(s.frames, s.valid)
            fr, ftr = motion_cv_acc(s.groundtruth)
            nr, ntr = motion_cv_acc(s.frames, s.valid)
            print(f"{'':<20}accelerations (rad/s, m/s per sqrt(s)): ground truth {gr:.2f} "
                  f"{gtr:.2f}, measurements {mr:.2f} {mtr:.2f}; fitted over lags "
                  f"(--cv-acc motion): ground truth {fr:.2f} {ftr:.2f}, measurements "
                  f"{nr:.2f} {ntr:.2f}")


if __name__ == "__main__":
    main()
