"""ms per query frame of each CNN-frontend stage (descriptor, retrieval, matching (SIFT of the
query and of each new keyframe, ratio test, fundamental matrix), triangulation, refinement,
fusion; work summed over the candidates' threads) and the frame's wall time, with the unfused
stream's accuracy, for the default settings and the variants that show where the time goes:
the former full-resolution, one-thread pipeline (``FM_RANSAC``, iterative PnP samples), each
change alone, and the other candidate rules. On a rendered sequence (320x240 unless
``--width/--height``) or on real TUM RGB-D images (``--tum``: trained on the first 60%, the
rest localized, as examples/cnn_real_tum.py does); and training throughput.

    python benchmarks/cnn_stages.py [--frames 100] [--out /tmp/cnn_bench]
    python benchmarks/cnn_stages.py --data out/s0/data --model out/s0/model   # existing ones
    python benchmarks/cnn_stages.py --tum ../shared/data/tum_fr1_rpy_10hz     # 640x480, real
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from hybridloc.frontends.cnn.descriptor import NetConfig
from hybridloc.frontends.cnn.locator import LocatorConfig
from hybridloc.frontends.cnn.source import CNNConfig, CNNLocalizer
from hybridloc.frontends.cnn.training import TrainConfig, frame_range, train
from hybridloc.io.datasets import read_tum_rgbd
from hybridloc.lie.geometry import rotation_angle
from hybridloc.simulation.synth import SynthConfig, synthesize

#: (label, CNNConfig fields, LocatorConfig fields)
VARIANTS = [
    ("default", {}, {}),
    ("former: full res, FM_RANSAC, iterative PnP, 1 thread", {"workers": 1},
     {"feature_width": 1 << 16, "fundamental": "ransac", "pnp_minimal": "iterative"}),
    ("full resolution", {}, {"feature_width": 1 << 16}),
    ("FM_RANSAC", {}, {"fundamental": "ransac"}),
    ("iterative PnP samples", {}, {"pnp_minimal": "iterative"}),
    ("one thread", {"workers": 1}, {}),
    ("select inliers", {"select": "inliers"}, {}),
    ("select first", {"select": "first"}, {}),
    ("refine opencv", {}, {"refine": "opencv"}),
    ("refine gtsam", {}, {"refine": "gtsam"}),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--out", type=Path, default=Path("/tmp/hybridloc_cnn_bench"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", type=Path, help="an existing synth folder (train/, query/) "
                    "instead of rendering one")
    ap.add_argument("--tum", type=Path, help="a TUM RGB-D folder: train on its first 60%%, "
                    "localize the rest")
    ap.add_argument("--model", type=Path, help="an existing model folder instead of training")
    ap.add_argument("--variants", default="all", help="comma-separated labels, or all")
    a = ap.parse_args()
    model = a.model or a.out / "model"
    if a.tum:
        train_dir, q = a.tum, read_tum_rgbd(a.tum)
        q = q.subset(frame_range(len(q), (0.6, 1.0)))
        fraction: tuple[float, float] | None = (0.0, 0.6)
        epochs, pairs = 6, TrainConfig().pairs_per_epoch
    else:
        data = a.data or a.out / "data"
        if a.data is None:
            synthesize(data, SynthConfig(seed=a.seed, frames=a.frames, width=a.width,
                                         height=a.height), progress=False)
        train_dir, q, fraction, epochs, pairs = data / "train", read_tum_rgbd(data / "query"), \
            None, 3, 512
    if a.model is None:
        net = NetConfig()
        t0 = time.perf_counter()
        hist = train(train_dir, model, net, TrainConfig(epochs=epochs, pairs_per_epoch=pairs,
                                                        seed=a.seed),
                     resume=False, progress=False, fraction=fraction)["history"]
        print(f"training, input {net.input_size[0]}x{net.input_size[1]}, width {net.width}: "
              f"{np.mean([h['pairs_per_second'] for h in hist]):.0f} pairs/s "
              f"({epochs} epochs in {time.perf_counter() - t0:.1f} s incl. loading and "
              "validation)")
    gt = q.poses()
    print(f"{len(q)} query frames of {q.camera.width}x{q.camera.height}")
    print("| variant | " + " | ".join(("descriptor", "retrieval", "matching", "triangulation",
                                         "refinement", "fusion", "stages sum", "wall / frame",
                                         "median dt (m)", "median dR (deg)", "mean dt (m)",
                                         "failures", "once: database SIFT")) + " |")
    print("|---" * 14 + "|")
    wanted = None if a.variants == "all" else set(a.variants.split(","))
    for label, cnn, locator in VARIANTS:
        if wanted is not None and label not in wanted:
            continue
        loc = CNNLocalizer(model, CNNConfig(**cnn, locator=LocatorConfig(**locator)))
        res = loc.localize(q)
        ok = np.array([r.ok for r in res.unfused])
        et = np.array([np.linalg.norm(r.t - gt.t[k]) for k, r in enumerate(res.unfused) if r.ok])
        er = np.array([np.degrees(rotation_angle(r.R.T @ gt.R[k]))
                       for k, r in enumerate(res.unfused) if r.ok])
        s = res.seconds
        print(f"| {label} | " + " | ".join(f"{s[k]:.1f}" for k in (
            "descriptor", "retrieval", "matching", "triangulation", "refinement", "fusion")) +
              f" | {sum(s.values()):.1f} | **{res.total_ms:.1f}** | {np.median(et):.4f} | "
              f"{np.median(er):.3f} | {et.mean():.4f} | {(~ok).mean():.3f} | "
              f"{res.setup_seconds:.1f} s ({len(loc.train)} frames) |", flush=True)


if __name__ == "__main__":
    main()
