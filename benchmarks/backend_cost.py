"""ms per frame of the sliding-window iSAM2 backend for windows of 10, 30, 100 frames over
sequences of 1,000 and 5,000 frames, and the ratio of the last 10% of frames to the first 10%
(flat cost: ratio near 1), with between factors and with the constant-velocity graph's
zero-acceleration factors. Each configuration runs ``--repeats`` times and each frame keeps its
fastest time (the machine is shared and noisy; the minimum filters interference). Priors come
from a real 7-Scenes stream (office, DSAC* RGB, 4,000 frames, repeated with an offset to reach
5,000), motion from consecutive reference poses.

    python benchmarks/backend_cost.py [--data ../shared/data/7scenes_relocalizer_estimates]
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from hybridloc.backends.factors import GraphInput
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
    a = ap.parse_args()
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
