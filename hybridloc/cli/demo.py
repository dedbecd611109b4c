"""``hybridloc demo``: the embedded default. It generates a hand-held camera sequence with
CNN-like measurement errors (no files needed), runs the particle filter with constant-velocity
motion (no ground truth in the loop), iSAM2 and the batch reference, and writes the report.
The generated inputs are kept in ``OUT/inputs/`` so ``hybridloc run`` can be pointed at them."""
from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from hybridloc import config as C
from hybridloc.pipeline import MeasurementStream
from hybridloc.synthetic import cnn_like_measurements, handheld_path
from hybridloc.trajectory import write_tum

log = logging.getLogger("hybridloc")


def demo_config(runs: int, seed: int) -> C.RunConfig:
    return C.RunConfig(
        input=C.InputConfig(measurements="inputs/measurements.txt",
                            groundtruth="inputs/groundtruth.txt"),
        motion=C.MotionConfig(source="constant-velocity"),
        filter=C.FilterConfig("default", {}),
        backend=C.BackendConfig(names=["isam2", "batch"], lag_frames=30, robust="cauchy",
                                robust_threshold=2.0),
        runs=runs, seed=seed)


def command(args) -> int:
    from hybridloc.experiment import run_experiment
    from hybridloc.cli.run import summary
    t0 = time.perf_counter()
    out = Path(args.out)
    gt = handheld_path(args.frames, seed=args.seed)
    z, outliers = cnn_like_measurements(gt, seed=args.seed)
    write_tum(out / "inputs" / "groundtruth.txt", gt)
    write_tum(out / "inputs" / "measurements.txt", z)
    stream = MeasurementStream(z, np.ones(len(z), bool), None, gt, {"measurements": z},
                               {"frames": len(z), "generated": True, "seed": args.seed,
                                "outlier_frames": int(outliers.sum())})
    cfg = demo_config(args.runs, args.seed)
    doc = run_experiment(cfg, stream, out, title="hybridloc demo (generated sequence)",
                         progress=not args.quiet)
    if not args.quiet:
        print(summary(doc, out))
        print(f"demo took {time.perf_counter() - t0:.1f} s")
    return 0
