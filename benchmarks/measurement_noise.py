"""What measuring the measurement priors' error model costs before a run: per 7-Scenes stream,
the seconds of ``estimate_measurement_noise`` (a batch fit of the chain, the robust covariance,
the autocorrelation sum) next to the seconds of the iSAM2 pass it precedes (window 10, oracle
motion, covariances on), in one process, and their ratio.

    python benchmarks/measurement_noise.py --scenes chess fire heads office
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from hybridloc.app.config import MotionConfig
from hybridloc.app.sources import make_motion, seven_scenes_stream
from hybridloc.backends.factors import GraphInput
from hybridloc.backends.isam2 import ISAM2Config, SlidingWindowISAM2
from hybridloc.backends.measurement_noise import estimate_measurement_noise


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path,
                    default=Path("../shared/data/7scenes_relocalizer_estimates"))
    ap.add_argument("--scenes", nargs="+", default=["chess", "fire", "heads", "office"])
    ap.add_argument("--methods", nargs="+", default=["dsac_rgb"])
    a = ap.parse_args()
    print(f"{'stream':<18}{'frames':>7}{'model s':>9}{'ms/frame':>9}{'iSAM2 s':>9}{'ratio':>7}")
    for scene in a.scenes:
        for m in a.methods:
            s = seven_scenes_stream(a.data, scene, m)
            oracle = make_motion(MotionConfig("oracle"), s)
            motions = [oracle.motion(k) for k in range(len(s))]
            base = np.tile(np.eye(6) * 0.03 ** 2, (len(s), 1, 1))
            t0 = time.perf_counter()
            est = estimate_measurement_noise(s.frames, s.valid, base, motions)
            t1 = time.perf_counter()
            g = GraphInput(s.frames, np.array([est.priors.cov(b) for b in base]), motions,
                           s.valid)
            SlidingWindowISAM2(ISAM2Config(lag_frames=10, robust="huber")).run(g)
            t2 = time.perf_counter()
            n = len(s)
            print(f"{scene}_{m:<{17 - len(scene)}}{n:>7}{t1 - t0:>9.2f}"
                  f"{(t1 - t0) / n * 1e3:>9.2f}{t2 - t1:>9.2f}{(t1 - t0) / (t2 - t1):>7.2f}")


if __name__ == "__main__":
    main()
