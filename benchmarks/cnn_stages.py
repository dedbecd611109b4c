"""ms per query frame of each CNN-frontend stage (descriptor, retrieval, matching (SIFT of the
query and of each new keyframe, ratio test, fundamental matrix), triangulation, refinement,
fusion) at 320x240 on a rendered sequence, for both refinements (gtsam and OpenCV) and the
candidate rules (``select``: fuse, inliers, first), with their accuracy; and training
throughput (pairs per second) on the CPU.

    python benchmarks/cnn_stages.py [--frames 100] [--out /tmp/cnn_bench]
    python benchmarks/cnn_stages.py --data out/s0/data --model out/s0/model   # existing ones
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from hybridloc.frontends.cnn.descriptor import NetConfig
from hybridloc.frontends.cnn.locator import LocatorConfig
from hybridloc.frontends.cnn.source import CNNConfig, CNNLocalizer
from hybridloc.frontends.cnn.training import TrainConfig, train
from hybridloc.io.datasets import read_tum_rgbd
from hybridloc.lie.geometry import rotation_angle
from hybridloc.simulation.synth import SynthConfig, synthesize


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--out", type=Path, default=Path("/tmp/hybridloc_cnn_bench"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", type=Path, help="an existing synth folder (train/, query/) "
                    "instead of rendering one")
    ap.add_argument("--model", type=Path, help="an existing model folder instead of training")
    a = ap.parse_args()
    data = a.data or a.out / "data"
    model = a.model or a.out / "model"
    if a.data is None:
        synthesize(data, SynthConfig(seed=a.seed, frames=a.frames), progress=False)
    if a.model is None:
        net = NetConfig()
        t0 = time.perf_counter()
        hist = train(data / "train", model, net,
                     TrainConfig(epochs=3, pairs_per_epoch=512, seed=a.seed), resume=False,
                     progress=False)["history"]
        print(f"training, input {net.input_size[0]}x{net.input_size[1]}, width {net.width}: "
              f"{np.mean([h['pairs_per_second'] for h in hist]):.0f} pairs/s "
              f"(3 epochs in {time.perf_counter() - t0:.1f} s incl. loading and validation)")
    q = read_tum_rgbd(data / "query")
    gt = q.poses()
    print(f"\n{'refine':<8}{'select':<9}" + "".join(f"{s:>14}" for s in
                                         ("descriptor", "retrieval", "matching", "triangul.",
                                          "refinement", "fusion", "total ms")) +
          f"{'median dt':>11}{'median dR':>11}{'mean dt':>9}{'fail':>6}")
    for refine, select in (("gtsam", "fuse"), ("gtsam", "inliers"), ("gtsam", "first"),
                           ("opencv", "fuse")):
        loc = CNNLocalizer(model, CNNConfig(select=select,
                                                      locator=LocatorConfig(refine=refine)))
        res = loc.localize(q)
        ok = np.array([r.ok for r in res.unfused])
        et = np.array([np.linalg.norm(r.t - gt.t[k]) for k, r in enumerate(res.unfused) if r.ok])
        er = np.array([np.degrees(rotation_angle(r.R.T @ gt.R[k]))
                       for k, r in enumerate(res.unfused) if r.ok])
        s = res.seconds
        print(f"{refine:<8}{select:<9}" + "".join(f"{s[k]:>14.2f}" for k in
                                       ("descriptor", "retrieval", "matching", "triangulation",
                                        "refinement", "fusion")) +
              f"{sum(s.values()):>14.1f}{np.median(et):>11.4f}{np.median(er):>11.3f}"
              f"{et.mean():>9.4f}{(~ok).mean():>6.2f}   (+ {res.setup_seconds:.1f} s once: SIFT "
              f"of {len(loc.train)} database frames)")


if __name__ == "__main__":
    main()
