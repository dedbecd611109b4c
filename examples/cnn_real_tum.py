"""The CNN frontend on real images: TUM RGB-D fr1/rpy (every third frame, 10 Hz). Trains on the
first 60% of the frames, localizes the rest, then filters (PF; constant-velocity, RGB-D
odometry, monocular odometry and oracle motion, side by side) and smooths (iSAM2); prints
retrieval recall@1, the locator's failure rate and the median/mean errors of every stream, and
writes one report folder per motion.

    python examples/cnn_real_tum.py ../shared/data/tum_fr1_rpy_10hz --out out/tum_rpy

``--model DIR`` takes a model this script trained before (``OUT/model``) instead of training;
``--cnn-cov-calibration none|scale`` keeps the CNN's fit covariance or scales it instead of the
default floor learned on held-out training frames, ``--priors posterior|update`` overrides the
graph's priors (default: each motion's own), ``--prior-shared training`` measures the share of
the error a stretch of frames has in common on the training part (``[backend] prior_shared``;
default 0.07 with measurement priors). The last lines give, per motion, the range over the runs
of the causal and lagged median translation over the unfused median, and what limits them: the
unfused stream's mean world-frame error over the query frames (its bias, which no relative
motion can see) and the running mean of its raw errors along the ground-truth chain
(``running_mean_error``, the simplest causal estimator with exact motion). ``--train-seed``
trains another model (the spread over training seeds is the one that matters here: one sequence,
one bias per model). ``--motions vo-rgbd,oracle`` runs only those motions (comma-separated, of
the four; an odometry no chosen motion needs is not computed).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from hybridloc.app.config import (
    IMAGE_FEED,
    BackendConfig,
    FilterConfig,
    InputConfig,
    MotionConfig,
    RunConfig,
)
from hybridloc.app.experiment import run_experiment
from hybridloc.cli.run import parse_cv_acc
from hybridloc.errors import ConfigError
from hybridloc.evaluation.metrics import running_mean_error
from hybridloc.frontends.cnn.descriptor import NetConfig
from hybridloc.frontends.cnn.source import CNNConfig, CNNMeasurements
from hybridloc.frontends.cnn.training import TrainConfig, train
from hybridloc.io.files import write_json

MOTIONS = ("constant-velocity", "vo-rgbd", "vo-mono", "oracle")


def bounds(stream) -> dict:
    """The unfused stream's bias (norm of its mean world-frame translation error over the valid
    query frames, m) and the median of its causal running-mean error along the ground-truth
    chain, each also over the unfused median error."""
    un, ok, gt = stream.extra["cnn_unfused"], stream.extra_valid["cnn_unfused"], \
        stream.groundtruth
    e = un.t[ok] - gt.t[ok]
    med = float(np.median(np.linalg.norm(e, axis=1)))
    bias = float(np.linalg.norm(e.mean(0)))
    run = float(np.median(running_mean_error(un, ok, gt)[ok]))
    return {"unfused_median_m": med, "bias_m": bias, "bias_ratio": bias / med,
            "running_mean_median_m": run, "running_mean_ratio": run / med}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("--out", type=Path, default=Path("out/tum_rpy"))
    ap.add_argument("--train-fraction", type=float, default=0.6)
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--model", type=Path, help="a model trained before on the same first part")
    ap.add_argument("--cnn-cov-calibration", default=InputConfig().cnn_cov_calibration,
                    choices=["none", "floor", "scale"])
    ap.add_argument("--priors", default="auto", choices=["auto", "posterior", "update"])
    ap.add_argument("--prior-shared", default="auto",
                    help='[backend] prior_shared: "auto", "training" (measured on held-out '
                         "stretches of the training part) or a number")
    ap.add_argument("--train-seed", type=int, default=TrainConfig().seed)
    ap.add_argument("--vo-tracker", default=MotionConfig().vo_tracker, choices=["klt", "sift"],
                    help="the RGB-D odometry's points ([motion] vo_tracker)")
    ap.add_argument("--feed", default=IMAGE_FEED, choices=["fused", "unfused"],
                    help="the stream the filter gets (default: an image run's, IMAGE_FEED)")
    ap.add_argument("--motions", default=",".join(MOTIONS),
                    help=f"comma-separated, of {', '.join(MOTIONS)} (default: all four)")
    ap.add_argument("--cv-acc", default=f"{BackendConfig.cv_acc_rot},{BackendConfig.cv_acc_trans}",
                    help="the constant-velocity graph's velocity change, rad/s and m/s per "
                         "sqrt(s) ([backend] cv_acc_rot, cv_acc_trans), or 'measured' or "
                         "'motion' ([backend] cv_acc_source)")
    a = ap.parse_args()
    try:
        cv = parse_cv_acc(a.cv_acc)                  # hybridloc run's own --cv-acc
    except ConfigError as e:
        ap.error(str(e))
    motions = [m.strip() for m in a.motions.split(",") if m.strip()]
    if not motions or any(m not in MOTIONS for m in motions):
        ap.error(f"--motions {a.motions!r}: a comma-separated list of {', '.join(MOTIONS)}")
    odometry = tuple(m[3:] for m in MOTIONS if m in motions and m.startswith("vo-"))
    model = a.model or a.out / "model"
    hist = None if a.model else \
        train(a.data, model, NetConfig(), TrainConfig(epochs=a.epochs, seed=a.train_seed),
              resume=False, fraction=(0.0, a.train_fraction))["history"]
    shared = a.prior_shared if a.prior_shared in ("auto", "training") else float(a.prior_shared)
    stream = CNNMeasurements(a.data, model, CNNConfig(cov_calibration=a.cnn_cov_calibration,
                                                      shared_calibration=shared == "training",
                                                      feed=a.feed),
                             progress=True,
                             fraction=(a.train_fraction, 1.0), odometry=odometry or None,
                             vo_tracker=a.vo_tracker).load()
    info = stream.info
    summary = {"train_history": hist, "frames": info["frames"],
               "retrieval_recall_at_1": info["retrieval_recall_at_1"],
               "locator_failure_rate": info["locator_failure_rate"],
               "failure_reasons": info["failure_reasons"],
               "cnn_ms_per_frame": info["cnn_ms_per_frame"], "motions": {}}
    extra = {f"cnn_{k}": v for k, v in info["cnn_ms_per_frame"].items()}
    summary["vo"] = info.get("vo_rgbd")
    summary["vo_mono"] = info.get("vo_mono")
    if "vo" in info:
        extra["vo"] = info["vo"]["ms_per_frame"]
    for motion in motions:
        cfg = RunConfig(InputConfig(images=str(a.data), model=str(model), feed=a.feed),
                        MotionConfig(motion, rot_std=0.3, trans_std=0.2,
                                     vo_tracker=a.vo_tracker), FilterConfig("cnn", {}),
                        BackendConfig(["isam2"], lag_frames=10, priors=a.priors,
                                      prior_shared=shared, **cv), a.runs, 0)
        doc = run_experiment(cfg, stream, a.out / motion, title=f"TUM fr1/rpy, CNN, {motion}",
                             extra_timings=extra)
        summary["motions"][motion] = {
            n: {q: s[q] for q in ("translation", "rotation_deg")}
            for n, s in doc["runs"][0]["streams"].items()}
        ratios = [{n: r["streams"][n]["translation"]["median"]
                   / r["streams"]["cnn_unfused"]["translation"]["median"]
                   for n in ("isam2_causal", "isam2_lagged")} for r in doc["runs"]]
        summary["motions"][motion]["ratio_ranges"] = {
            n: [min(x[n] for x in ratios), max(x[n] for x in ratios)] for n in ratios[0]}
    summary["bounds"] = bounds(stream)
    write_json(a.out / "summary.json", summary)
    print(f"\nTUM fr1/rpy: {info['frames']} query frames; recall@1 "
          f"{info['retrieval_recall_at_1']:.3f}; locator failure rate "
          f"{info['locator_failure_rate']:.3f}; reasons {info['failure_reasons'][:3]}")
    for motion, streams in summary["motions"].items():
        print(f"  {motion}:")
        for n, s in streams.items():
            if n == "ratio_ranges":
                continue
            print(f"    {n:<15} median {s['translation']['median']:.4f} m "
                  f"{s['rotation_deg']['median']:.2f} deg   mean {s['translation']['mean']:.4f} m")

    print(f"over {a.runs} runs, median over the unfused median (cnn covariance "
          f"{a.cnn_cov_calibration}, priors {a.priors}):")
    for motion, streams in summary["motions"].items():
        rr = streams["ratio_ranges"]
        print(f"  {motion:<18} causal {rr['isam2_causal'][0]:.3f}-{rr['isam2_causal'][1]:.3f}"
              f"  lagged {rr['isam2_lagged'][0]:.3f}-{rr['isam2_lagged'][1]:.3f}")
    b = summary["bounds"]
    print(f"  cnn_unfused bias (|mean error|) {b['bias_m']:.4f} m = {b['bias_ratio']:.3f} of its "
          f"median; running mean along the true chain: median {b['running_mean_median_m']:.4f}"
          f" m = {b['running_mean_ratio']:.3f}")


if __name__ == "__main__":
    main()
