"""How far can smoothing go on a relocalizer stream? A reference bound: the batch optimum over
the raw measurements (robust Cauchy priors) tied by near-exact oracle motion (ground-truth
differences) between factors. When even this stays above half the raw mean error, the errors
are temporally correlated (a bias shared by neighbouring frames) and no filter can halve them
with motion constraints alone.

    python examples/smoothing_bound.py --data ../shared/data/7scenes_relocalizer_estimates \
        --scenes chess fire heads office --methods dsac_rgb as hloc
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from hybridloc.backends.batch import BatchConfig, BatchSmoother
from hybridloc.backends.factors import GraphInput
from hybridloc.config import InputConfig, MotionConfig
from hybridloc.metrics import frame_errors
from hybridloc.sources import FileMeasurements, make_motion


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("../shared/data/7scenes_relocalizer_estimates"))
    ap.add_argument("--scenes", nargs="+", default=["chess", "fire", "heads", "office"])
    ap.add_argument("--methods", nargs="+", default=["dsac_rgb"])
    ap.add_argument("--sigma", type=float, default=0.03, help="prior std (m and rad)")
    a = ap.parse_args()
    print(f"{'stream':<20}{'raw mean':>10}{'bound mean':>12}{'ratio':>7}{'raw max':>9}"
          f"{'bound max':>11}{'ratio':>7}")
    for scene in a.scenes:
        for m in a.methods:
            s = FileMeasurements(InputConfig(
                measurements=str(a.data / "estimates" / f"{scene}_{m}.txt"),
                groundtruth=str(a.data / "groundtruth" / f"{scene}_test.txt"))).load()
            oracle = make_motion(MotionConfig("oracle"), s)
            motions = [oracle.motion(k) for k in range(len(s))]
            prior = np.diag([a.sigma ** 2] * 6)
            g = GraphInput(s.frames, np.tile(prior, (len(s), 1, 1)), motions, s.valid)
            cfg = BatchConfig(robust="cauchy", robust_threshold=2.0, covariances=False)
            b = BatchSmoother(cfg).run(g).streams["batch"].trajectory
            raw = frame_errors(s.frames.subset(s.valid), s.groundtruth.subset(s.valid))
            e = frame_errors(b, s.groundtruth)["translation"]
            r = raw["translation"]
            print(f"{scene + '_' + m:<20}{r.mean():>10.4f}{e.mean():>12.4f}{e.mean() / r.mean():>7.2f}"
                  f"{r.max():>9.3f}{e.max():>11.3f}{e.max() / r.max():>7.2f}")


if __name__ == "__main__":
    main()
