"""ms per frame of the sliding-window iSAM2 backend for windows of 10, 30, 100 frames over
sequences of 1,000 and 5,000 frames, and the ratio of the last 10% of frames to the first 10%
(flat cost: ratio near 1), with between factors and with the constant-velocity graph's
zero-acceleration factors. Each configuration runs ``--repeats`` times and each frame keeps its
fastest time (the machine is shared and noisy; the minimum filters interference). Priors come
from a real 7-Scenes stream (office, DSAC* RGB, 4,000 frames, repeated with an offset to reach
5,000), motion from consecutive reference poses.

``--probe`` separates what the constant-velocity graph's cost is made of. On the same priors it
runs gtsam's ``IncrementalFixedLagSmoother`` directly (each frame: the update, the estimate,
the marginal covariances of the newest frame and of the one leaving the window, as
:class:`SlidingWindowISAM2` does) with three factor sets: between factors into frame k from
k-1; the same plus a C++ ``BetweenFactorPose3`` from k-2 (the three-frame factor's connectivity
with no Python in the loop: the least a C++ form of that factor could cost); and the
three-frame Python factor itself. Alternated ``--repeats`` times, each frame's minimum.

    python benchmarks/backend_cost.py [--data ../shared/data/7scenes_relocalizer_estimates]
    python benchmarks/backend_cost.py --probe --lengths 1000 --windows 30
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import gtsam
import numpy as np

from hybridloc.backends.factors import GraphInput, X, constant_velocity_factor
from hybridloc.backends.isam2 import ISAM2Config, SlidingWindowISAM2
from hybridloc.frontends.pf.motion import motion_from_poses
from hybridloc.io.trajectory import Trajectory, align_pair, read_colmap_list

PRIOR = np.diag([0.02 ** 2] * 3 + [0.05 ** 2] * 3)

def stream(data: Path, n: int, between_std: float = 0.01) -> GraphInput:
    ref = read_colmap_list(data / "groundtruth" / "office_test.txt")
    est = read_colmap_list(data / "estimates" / "office_dsac_rgb.txt")
    est, ref = align_pair(est, ref)
    reps = int(np.ceil(n / len(est)))
    idx = np.tile(np.arange(len(est)), reps)[:n]
    ts = np.arange(n) / 30.0
    pri = Trajectory(ts, est.R[idx], est.t[idx])          # one segment: a single long chain
    gt = Trajectory(ts, ref.R[idx], ref.t[idx])
    cov = np.eye(6) * between_std ** 2
    motions = [None] + [motion_from_poses(gt.R[k - 1], gt.t[k - 1], gt.R[k], gt.t[k], cov)
                        for k in range(1, n)]
    return GraphInput(pri, np.tile(PRIOR, (n, 1, 1)), motions)


PROBE_SETS = ("between", "between k-1 and k-2 (C++)", "three-frame factor (Python)")


def probe_run(g: GraphInput, window: int, kind: str, cv_sigmas: np.ndarray) -> np.ndarray:
    """Seconds per frame of the raw fixed-lag smoother over ``g`` with one factor set of
    :data:`PROBE_SETS` (see the module docstring)."""
    p = gtsam.ISAM2Params()
    p.setRelinearizeThreshold(ISAM2Config().relinearize_threshold)
    p.relinearizeSkip = 1
    p.findUnusedFactorSlots = True
    s = gtsam.IncrementalFixedLagSmoother(float(window), p)
    pose = [gtsam.Pose3(gtsam.Rot3(g.priors.R[k]), g.priors.t[k]) for k in range(len(g))]
    # frame 0 has no motion input: an identity in its place, never used
    motion = [gtsam.Pose3()] + [gtsam.Pose3(gtsam.Rot3(m.R), m.t) for m in g.motions[1:]]
    bnoise = gtsam.noiseModel.Gaussian.Covariance(g.motions[1].between_cov)
    dt = float(g.priors.timestamps[1] - g.priors.timestamps[0])
    out, guess = np.zeros(len(g)), pose[0]
    for k in range(len(g)):
        f = gtsam.NonlinearFactorGraph()
        f.add(gtsam.PriorFactorPose3(X(k), pose[k],
                                     gtsam.noiseModel.Gaussian.Covariance(g.prior_covs[k])))
        if k >= 1 and (kind != PROBE_SETS[2] or k == 1):
            f.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), motion[k], bnoise))
        if k >= 2 and kind == PROBE_SETS[1]:
            f.add(gtsam.BetweenFactorPose3(X(k - 2), X(k), motion[k - 1].compose(motion[k]),
                                           bnoise))
        if k >= 2 and kind == PROBE_SETS[2]:
            f.add(constant_velocity_factor(k, dt, dt, cv_sigmas))
        v = gtsam.Values()
        v.insert(X(k), guess)
        st = gtsam.FixedLagSmootherKeyTimestampMap()
        st.insert((X(k), float(k)))
        t0 = time.perf_counter()
        if k - window - 1 >= 0:                   # the frame about to leave the window
            s.marginalCovariance(X(k - window - 1))
        s.update(f, v, st)
        guess = s.calculateEstimate().atPose3(X(k))
        s.marginalCovariance(X(k))
        out[k] = time.perf_counter() - t0
    return out


def probe(a: argparse.Namespace) -> None:
    cfg = ISAM2Config()
    sd = np.sqrt(1 / 30.0)
    sig = np.r_[[cfg.cv_acc_rot * sd] * 3, [cfg.cv_acc_trans * sd] * 3]
    print(f"{'factor set':>30} {'frames':>7} {'window':>7} {'ms/frame':>9} {'x between':>10}")
    for n in a.lengths:
        g = stream(a.data, n, a.between_std)
        for w in a.windows:
            best = {kind: np.full(n, np.inf) for kind in PROBE_SETS}
            for _ in range(a.repeats):                   # alternated: the same machine phase
                for kind in PROBE_SETS:
                    best[kind] = np.minimum(best[kind], probe_run(g, w, kind, sig))
            base = best[PROBE_SETS[0]].mean()
            for kind in PROBE_SETS:
                ms = best[kind].mean() * 1e3
                print(f"{kind:>30} {n:>7} {w:>7} {ms:>9.3f} {ms / base / 1e3:>10.2f}",
                      flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path,
                    default=Path(__file__).resolve().parents[2] / "shared" / "data"
                    / "7scenes_relocalizer_estimates")
    ap.add_argument("--lengths", type=int, nargs="+", default=[1000, 5000])
    ap.add_argument("--windows", type=int, nargs="+", default=[10, 30, 100])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--motion-factors", nargs="+", default=["between", "constant-velocity"],
                    help="between factors from the motion inputs and/or zero-acceleration "
                         "factors over three frames (the constant-velocity graph)")
    ap.add_argument("--between-std", type=float, default=0.01,
                    help="between factor std, rad and m per frame (1e-5: an exact oracle's "
                         "stiff chain; the backend keeps it >= the priors' std / MAX_STIFFNESS)")
    ap.add_argument("--probe", action="store_true",
                    help="the raw smoother with between factors, the three-frame factor's "
                         "connectivity in C++ factors, and the three-frame Python factor")
    a = ap.parse_args()
    if a.probe:
        probe(a)
        return
    print(f"{'motion factors':>18} {'frames':>7} {'window':>7} {'ms/frame':>9} "
          f"{'first10% ms':>12} {'last10% ms':>11} {'ratio':>6}")
    for mf in a.motion_factors:
        for n in a.lengths:
            g = stream(a.data, n, a.between_std)
            for w in a.windows:
                cfg = ISAM2Config(lag_frames=w, motion_factors=mf)
                s = np.min([SlidingWindowISAM2(cfg).run(g).step_seconds
                            for _ in range(a.repeats)], axis=0) * 1e3
                k = max(1, n // 10)
                first, last = s[:k].mean(), s[-k:].mean()
                print(f"{mf:>18} {n:>7} {w:>7} {s.mean():>9.3f} {first:>12.3f} {last:>11.3f} "
                      f"{last / first:>6.2f}", flush=True)


if __name__ == "__main__":
    main()
