"""``hybridloc demo``: the embedded default, no files needed.

It renders a photo-textured room along a training and a query path (``OUT/data/``), trains a
small descriptor network briefly (``OUT/model/``), localizes the query images with the CNN
frontend (``cnn_unfused``, ``cnn_fused``), measures the camera's motion by RGB-D odometry
(``vo``), filters with the particle filter under that motion (no ground truth in the loop),
smooths with iSAM2 and the batch reference, and writes the report, which ends with the first
seed under constant-velocity, odometry and oracle motion side by side. ``--poses-only`` skips
the images: a generated hand-held trajectory with CNN-like errors and outliers goes straight to
the filter (a few seconds)."""
from __future__ import annotations

import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from hybridloc.app import config as C
from hybridloc.errors import ConfigError
from hybridloc.extras import require_extra
from hybridloc.io.files import OutputFolder, write_json, write_text
from hybridloc.io.streams import MeasurementStream
from hybridloc.io.trajectory import write_tum
from hybridloc.simulation.poses import cnn_like_measurements, handheld_path

log = logging.getLogger("hybridloc")


def demo_config(runs: int, seed: int, images: bool, frames: int = 100) -> C.RunConfig:
    backend = C.BackendConfig(names=["isam2", "batch"], lag_frames=30)
    if images:
        from hybridloc.simulation.synth import SynthConfig
        inp = C.InputConfig(images="data/query", model="model", feed=C.IMAGE_FEED)
        # RGB-D odometry: measured better than constant velocity on the rendered rooms
        # (docs/RESULTS.md); constant velocity with these noises is its fallback
        motion = C.MotionConfig(source="vo", rot_std=0.3, trans_std=0.2)
        filt = C.FilterConfig("cnn", {})
        # the default accelerations suit synth's default query loop; the demo renders the same
        # loop in `frames` (100) frames: speed scales with 1/frames, acceleration with its square
        k = (SynthConfig().frames / frames) ** 2
        backend = replace(backend, cv_acc_rot=k * backend.cv_acc_rot,
                          cv_acc_trans=k * backend.cv_acc_trans)
    else:
        inp = C.InputConfig(measurements="inputs/measurements.txt",
                            groundtruth="inputs/groundtruth.txt")
        motion = C.MotionConfig(source="constant-velocity")
        filt = C.FilterConfig("default", {})
        # generated poses with a 50 m gross outlier and bursts: a redescending kernel
        backend = replace(backend, robust="cauchy", robust_threshold=2.0)
    return C.RunConfig(input=inp, motion=motion, filter=filt, backend=backend, runs=runs,
                       seed=seed)


def poses_only_stream(out: Path, frames: int, seed: int) -> MeasurementStream:
    gt = handheld_path(frames, seed=seed)
    z, outliers = cnn_like_measurements(gt, seed=seed)
    write_tum(out / "inputs" / "groundtruth.txt", gt)
    write_tum(out / "inputs" / "measurements.txt", z)
    return MeasurementStream(z, np.ones(len(z), bool), None, gt, {"measurements": z},
                             {"frames": len(z), "generated": True, "seed": seed,
                              "outlier_frames": int(outliers.sum())})


def image_stream(out: Path, frames: int, seed: int, progress: bool, cfg: C.RunConfig):
    from hybridloc.app.sources import cnn_settings
    from hybridloc.frontends.cnn.descriptor import NetConfig
    from hybridloc.frontends.cnn.source import CNNMeasurements
    from hybridloc.frontends.cnn.training import TrainConfig, train
    from hybridloc.simulation.synth import SynthConfig, synthesize
    t0 = time.perf_counter()
    synthesize(out / "data", SynthConfig(seed=seed, frames=frames), progress=progress)
    t1 = time.perf_counter()
    log.info("rendered %d frames in %.1f s", 3 * frames, t1 - t0)
    hist = train(out / "data" / "train", out / "model", NetConfig(),
                 TrainConfig(epochs=4, pairs_per_epoch=512, seed=seed), resume=False,
                 progress=progress)["history"]
    t2 = time.perf_counter()
    log.info("trained in %.1f s: validation recall@1 %.2f", t2 - t1, hist[-1]["val_recall_at_1"])
    cnn = cnn_settings(cfg.input)
    stream = CNNMeasurements(out / "data" / "query", out / "model", cnn,
                             progress=progress, odometry=True,
                             vo_tracker=cfg.motion.vo_tracker,
                             vo_dense_first=C.dense_first(cfg.motion)).load()
    log.info("localized %d query frames in %.1f s", len(stream), time.perf_counter() - t2)
    stream.info.update(train_history=hist, render_seconds=t1 - t0, train_seconds=t2 - t1)
    return stream


SIDE_BY_SIDE = ("constant-velocity", "vo", "oracle")


def motions_side_by_side(cfg: C.RunConfig, stream: MeasurementStream, out: Path,
                         doc: dict) -> None:
    """The first seed again with each motion of :data:`SIDE_BY_SIDE` (the same CNN stream and
    odometry), as a table at the end of the report and ``motion_comparison`` in metrics.json."""
    from hybridloc.app.experiment import decide_prior_noise
    from hybridloc.app.pipeline import evaluate, run_pipeline
    from hybridloc.app.registry import make_backends, make_frontend, prior_model
    from hybridloc.app.sources import make_motion
    rows = {}
    for m in SIDE_BY_SIDE:
        c = C.resolve(replace(cfg, motion=replace(cfg.motion, source=m)))
        c = decide_prior_noise(c, stream)
        r = run_pipeline(stream, make_motion(c.motion, stream), make_frontend(c),
                         make_backends(c), cfg.seed, priors=c.backend.priors,
                         prior_model=prior_model(c.backend))
        ev = evaluate(r)
        rows[m] = {s: {q: ev[s]["translation"][q] for q in ("mean", "median", "max")}
                   for s in ("cnn_unfused", "pf", "isam2_causal", "isam2_lagged") if s in ev}
    doc["motion_comparison"] = {"seed": cfg.seed, "streams": rows}
    write_json(out / "metrics.json", doc)
    lines = ["", f"## Motions side by side (seed {cfg.seed}, translation error in m)", "",
             "| motion | pf mean | isam2_causal mean | isam2_causal median | isam2_lagged mean | "
             "isam2_lagged max |", "|---|---|---|---|---|---|"]
    for m, s in rows.items():
        lines.append(f"| {m} | {s['pf']['mean']:.4f} | {s['isam2_causal']['mean']:.4f} | "
                     f"{s['isam2_causal']['median']:.4f} | {s['isam2_lagged']['mean']:.4f} | "
                     f"{s['isam2_lagged']['max']:.4f} |")
    u = rows[SIDE_BY_SIDE[0]]["cnn_unfused"]
    lines += ["", f"cnn_unfused: mean {u['mean']:.4f}, median {u['median']:.4f}, max "
              f"{u['max']:.4f}. The oracle reads ground truth (the paper's experiment); constant "
              "velocity and odometry do not.", ""]
    report = (out / "report.md").read_text()
    write_text(out / "report.md", report + "\n".join(lines))


def command(args) -> int:
    from hybridloc.app.experiment import run_experiment
    from hybridloc.cli.run import summary
    t0 = time.perf_counter()
    if args.runs < 1 or args.frames < 10:
        raise ConfigError(f"demo needs --runs >= 1 and --frames >= 10 (got {args.runs}, "
                          f"{args.frames})")
    if not args.poses_only:
        require_extra("cnn", "the image demo (rendering, the CNN, the odometry; "
                             "'hybridloc demo --poses-only' runs without it)")
    target = Path(args.out)
    # the demo's generated inputs are part of its output: one staged folder holds both, and
    # replaces an earlier demo output whole once the first run is written
    folder = OutputFolder(target, overwrite=True)
    out = folder.path
    images = not args.poses_only
    cfg = demo_config(args.runs, args.seed, images, args.frames)
    try:
        if images:
            stream = image_stream(out, args.frames, args.seed, not args.quiet, cfg)
            stream.info.update(images=str(target / "data" / "query"),
                               model=str(target / "model"))
            extra = {f"cnn_{k}": v for k, v in stream.info["cnn_ms_per_frame"].items()}
            extra["vo"] = stream.info["vo"]["ms_per_frame"]
            title = "hybridloc demo: rendered room, CNN + RGB-D odometry -> PF -> iSAM2"
        else:
            stream = poses_only_stream(out, args.frames, args.seed)
            extra, title = None, "hybridloc demo: generated poses -> PF -> iSAM2"
        doc = run_experiment(cfg, stream, target, title=title, progress=not args.quiet,
                             extra_timings=extra, folder=folder)
    finally:
        folder.abort()
    if images:
        motions_side_by_side(cfg, stream, target, doc)
    if not args.quiet:
        print(summary(doc, target))
        if images:
            i = stream.info
            print(f"CNN: retrieval recall@1 {i['retrieval_recall_at_1']:.2f}, locator failure "
                  f"rate {i['locator_failure_rate']:.2f}, "
                  f"{sum(i['cnn_ms_per_frame'].values()):.0f} ms per query frame")
        print(f"demo took {time.perf_counter() - t0:.1f} s")
    return 0
