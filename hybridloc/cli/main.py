"""The ``hybridloc`` command: ``run``, ``sweep``, ``evaluate``, ``synth``, ``train``, ``demo``
(commands import their work lazily so that ``hybridloc --help`` starts fast).

Exit codes: 0 success, 1 a sweep with failed cells (the others are kept), 2 bad input or
configuration (one line on stderr naming the file and problem), 130 interrupted (finished runs
are kept).
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
from typing import Sequence

import numpy as np

from hybridloc.defaults import CNN_REFINE

#: Trajectory formats (hybridloc.io.trajectory.FORMATS, listed here so that --help stays light).
FORMATS = ("tum", "npy", "7scenes", "colmap", "colmap-model", "euroc", "kitti")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quiet", action="store_true", help="no progress bars, warnings only")
    p.add_argument("--log-level", default="info",
                   choices=["debug", "info", "warning", "error"], help="logging level")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hybridloc", description="Monocular camera localization: "
                                 "CNN poses, SE(3) particle filter, iSAM2 smoothing.")
    from hybridloc import __version__
    ap.add_argument("--version", action="version", version=f"hybridloc {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="filter and smooth a pose stream, write a report")
    r.add_argument("--config", help="TOML run configuration (flags override it)")
    r.add_argument("--measurements", help="pose stream that feeds the filter (TUM, .npy, "
                   "7-Scenes pose files or COLMAP-style list)")
    r.add_argument("--fused", help="fused CNN stream (evaluated; feeds the filter by default)")
    r.add_argument("--unfused", help="unfused CNN stream (evaluated)")
    r.add_argument("--feed", choices=["fused", "unfused"], help="which of fused/unfused (or "
                   "cnn_fused/cnn_unfused) feeds the filter (default: fused for pose files, "
                   "unfused for --images)")
    r.add_argument("--groundtruth", help="ground-truth trajectory (optional: without it the run "
                   "writes trajectories, covariances and uncertainty figures, no metrics)")
    r.add_argument("--measurement-covs", help="(N, 6, 6) .npy of per-frame covariances (gtsam "
                   "chart, rotation first) of the fed pose file (default: its sidecar "
                   "<stem>_cov.npy when present)")
    r.add_argument("--max-unmatched", type=float, help="largest fraction of measurements (or "
                   "query images) without ground truth that are dropped with a warning; above "
                   "it the run is refused (default 0.1; 1 accepts any)")
    r.add_argument("--images", help="TUM RGB-D query folder: localize its images with the CNN "
                   "(ground truth from its groundtruth.txt)")
    r.add_argument("--model", help="model folder of 'hybridloc train' (with --images)")
    r.add_argument("--train-data", help="with --images: train the model on this TUM RGB-D "
                   "folder first when --model holds none")
    r.add_argument("--cnn-candidates", type=int, help="with --images: diverse retrieval "
                   "candidates per query image (default 5)")
    r.add_argument("--cnn-select", choices=["fuse", "inliers", "first"],
                   help="with --images: the unfused pose is the candidate pose with the most "
                        "PnP inliers with the agreeing candidates fused in (fuse, the default), "
                        "that pose alone (inliers), or the first candidate that localizes "
                        "(first, the fastest)")
    r.add_argument("--cnn-feature-width", type=int, help="with --images: SIFT runs on the "
                   "images halved until they are at most this wide (default 320: 640x480 "
                   "images are matched at 320x240; give their width for full resolution)")
    r.add_argument("--cnn-refine", choices=list(CNN_REFINE),
                   help="with --images: the locator's refinement of the pose and the "
                        "triangulated points, on the pose's Schur complement (schur, the "
                        "default), the same graph in gtsam's optimizer (gtsam), or OpenCV's LM "
                        "for the pose (opencv)")
    r.add_argument("--cnn-cov-calibration", choices=["none", "floor", "scale"],
                   help="with --images: the unfused covariance calibrated on 40 held-out "
                        "training frames, a floor per axis added (floor, the default) or the "
                        "fit scaled (scale), or as the locator's fit gives it (none)")
    r.add_argument("--device", default="cpu", help="torch device for the CNN (cpu, cuda)")
    r.add_argument("--format", choices=["auto", *FORMATS],
                   help="format of the measurement files (default: detected)")
    r.add_argument("--groundtruth-format",
                   choices=["auto", *FORMATS])
    r.add_argument("--times", help="KITTI pose files: a file of one timestamp (s) per frame "
                   "(default: times.txt beside the pose file)")
    r.add_argument("--rate", type=float, help="KITTI pose files without times: frames per "
                   "second (default 10)")
    r.add_argument("--motion", help="oracle | constant-velocity | vo | vo-rgbd (RGB-D odometry "
                   "of --images frames with depth) | vo-mono (monocular odometry: rotation and "
                   "direction, scale-free; vo takes it where no frame has depth) | TUM odometry "
                   "FILE (default: oracle; with --images, vo where every frame has depth, else "
                   "constant-velocity)")
    r.add_argument("--odometry-scale", choices=["metric", "align"],
                   help="an odometry file's translations are metres (metric, the default) or "
                        "scale-free (align: scaled by the Sim(3) fit to the first 30 absolute "
                        "measurements)")
    r.add_argument("--vo-tracker", choices=["klt", "sift"],
                   help="the RGB-D odometry's points: klt (Lucas-Kanade tracks kept where the "
                        "dense search confirms them, SIFT elsewhere; the default) or sift")
    r.add_argument("--vo-dense-first", metavar="N,N,...|none",
                   help="the RGB-D odometry's cheaper dense search, iterations per pyramid "
                        "level (finest first), run before OpenCV's 7,7,7,10, which then run "
                        "only where its pose does not confirm the KLT pose (default 2,3,5,10; "
                        "none: one search)")
    r.add_argument("--motion-rot-std", type=float, help="constant-velocity/odometry rotation "
                   "noise, rad per sqrt(s)")
    r.add_argument("--motion-trans-std", type=float, help="constant-velocity/odometry "
                   "translation noise, m per sqrt(s)")
    r.add_argument("--oracle-factor-std", type=float,
                   help="standard deviation (rad and m per frame) that the backend's between "
                        "factors state for oracle motion, which is exact (default 3e-5; 0: the "
                        "paper's 5%% noise, as the filter samples)")
    r.add_argument("--preset", help="particle filter preset: paper | default | cnn (default: "
                   "'default', 'cnn' with --images)")
    r.add_argument("--particles", type=int, help="number of particles")
    r.add_argument("--pf-backend", help=argparse.SUPPRESS)      # renamed: --pf-engine
    r.add_argument("--pf-engine", choices=["auto", "numpy", "numba", "torch"],
                   help="particle filter array engine: auto (default: numba where it is "
                        "installed, else numpy), numpy, numba (fused parallel kernels, the same "
                        "results as numpy; pip install 'hybridloc[fast]'), torch (see "
                        "--pf-device, --pf-dtype)")
    r.add_argument("--pf-device", help="run the particle filter in torch on this device (cpu, "
                   "cuda, cuda:N); default: the cpu (--pf-engine auto)")
    r.add_argument("--pf-dtype", choices=["float64", "float32"],
                   help="torch particle filter precision (default float64); implies torch")
    r.add_argument("--backend", help="none | isam2 | batch, or several comma-separated")
    r.add_argument("--lag", type=int, help="iSAM2 window in frames")
    r.add_argument("--motion-factors",
                   choices=["auto", "between", "constant-velocity", "both", "wnoa"],
                   help="backend motion factors: between factors from the motion input, "
                        "zero-acceleration factors over three frames, or wnoa (the same model "
                        "as gtsam's white-noise-on-acceleration prior over a velocity per "
                        "frame; auto, the default: zero-acceleration with --motion "
                        "constant-velocity, else between)")
    r.add_argument("--cv-acc", metavar="measured|motion|ROT,TRANS",
                   help="velocity change of the zero-acceleration factors, rad/s and m/s per "
                        "sqrt(s) (default 0.3,0.15), or 'measured': from the measurement "
                        "stream's own velocity changes, or 'motion': the same over lags up to "
                        "a second with the measurement noise fitted out (both recorded in "
                        "config.toml)")
    r.add_argument("--priors", choices=["auto", "posterior", "update", "measurement"],
                   help="backend priors: the filter's estimates (posterior), its measurement "
                        "updates (update: no double counting of the motion) or the raw "
                        "measurements (measurement: their error size and correlation measured "
                        "against the motion chain)")
    r.add_argument("--robust", help="robust kernel on the priors: none, huber, cauchy, ...")
    r.add_argument("--runs", type=int, help="repetitions, seeds S..S+K-1")
    r.add_argument("--seed", type=int, help="first seed S")
    r.add_argument("--out", required=True, help="output folder (new or empty; never one that "
                   "holds an input of the run)")
    r.add_argument("--rerun", metavar="FILE.rrd", help="also write a rerun recording of the "
                   "first run (trajectories, covariance ellipsoids, errors, images; pip install "
                   "-e '.[viz]')")
    r.add_argument("--overwrite", action="store_true", help="replace an earlier hybridloc "
                   "output in --out (whole, once the new run's first result is written)")
    _common(r)

    e = sub.add_parser("evaluate", help="the paper's statistics, ATE/RPE, drift per metre, "
                       "recall and NEES of one or several estimates")
    e.add_argument("--estimate", required=True, nargs="+", action="extend",
                   help="estimate file(s); several give one table (like evo_res)")
    e.add_argument("--groundtruth", required=True)
    e.add_argument("--format", choices=["auto", *FORMATS], help="format of the estimates")
    e.add_argument("--groundtruth-format", choices=["auto", *FORMATS])
    e.add_argument("--times", help="KITTI files: one timestamp (s) per frame")
    e.add_argument("--rate", type=float, help="KITTI files without times: frames per second")
    e.add_argument("--alignment", choices=["none", "se3", "sim3"], default="none")
    e.add_argument("--delta", type=int, default=1, help="RPE over this many frames (default 1)")
    e.add_argument("--delta-m", type=float, default=1.0,
                   help="RPE per metre over this path length in m (default 1)")
    e.add_argument("--segments", metavar="M,M,...", help="KITTI-style segment lengths in m "
                   "(default 0.5,1,2,4,8)")
    e.add_argument("--covs", nargs="+", action="extend", help="(N, 6, 6) .npy covariances of "
                   "each estimate (gtsam chart) for NEES (default: the sidecar <stem>_cov.npy)")
    e.add_argument("--json", help="also write the result to this JSON file")
    e.add_argument("--csv", help="also write the table to this CSV file")
    e.add_argument("--latex", help="also write the table as a LaTeX tabular to this file")
    e.add_argument("--recall", metavar="M,DEG;M,DEG",
                   help="relocalization recall thresholds, metres and degrees (default "
                        "0.01,1;0.02,2;0.05,5;0.1,5;0.25,2)")
    _common(e)

    w = sub.add_parser("sweep", help="run a grid of experiments (cells of hybridloc run) on "
                       "local processes or Ray, resumably, with a summary")
    w.add_argument("grid", help="grid file (TOML: [base] run configuration, [streams], [axes], "
                   "[[zip]]; see docs/SWEEPS.md)")
    w.add_argument("--out", required=True, help="sweep folder: cells/<cell>/ run folders, "
                   "summary.csv, summary.md, figures (a rerun skips the complete cells)")
    w.add_argument("--engine", choices=["local", "ray"], default="local",
                   help="local: a process pool on this machine (default); ray: Ray tasks "
                        "(pip install -e '.[ray]')")
    w.add_argument("--workers", type=int, help="parallel cells (default: the core count; "
                   "with ray and no --address, the local Ray's CPUs)")
    w.add_argument("--address", help="with --engine ray: join the Ray cluster at this address "
                   "(default: start a local one)")
    w.add_argument("--var", action="append", default=[], metavar="NAME=VALUE",
                   help="set a ${NAME} variable of the grid file (repeatable)")
    w.add_argument("--overwrite", action="store_true", help="replace cell folders that hold a "
                   "run of another configuration")
    w.add_argument("--list", action="store_true", help="print the cell names and exit")
    _common(w)

    t = sub.add_parser("train", help="train the CNN descriptor on a posed TUM RGB-D folder")
    t.add_argument("--data", required=True, help="TUM RGB-D folder with groundtruth.txt")
    t.add_argument("--out", required=True, help="model folder (checkpoint, database)")
    t.add_argument("--epochs", type=int, default=6)
    t.add_argument("--pairs", type=int, default=1024, help="pairs per epoch")
    t.add_argument("--batch", type=int, default=32)
    t.add_argument("--lr", type=float, default=1e-3)
    t.add_argument("--input-size", default="60x80", help="HxW network input, default 60x80")
    t.add_argument("--width", type=float, default=0.25, help="channel multiplier (1.0: GoogLeNet)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--device", default="cpu")
    t.add_argument("--no-resume", action="store_true", help="start over even if a checkpoint "
                   "exists")
    _common(t)

    y = sub.add_parser("synth", help="render a photo-textured room along a training and a "
                       "query path (TUM RGB-D folders)")
    y.add_argument("--out", required=True, help="output folder (gets train/ and query/)")
    y.add_argument("--seed", type=int, default=0)
    y.add_argument("--frames", type=int, default=200, help="frames per path (train: 2 loops)")
    y.add_argument("--size", default="320x240", help="WxH, default 320x240")
    y.add_argument("--noise", type=float, default=2.0, help="pixel noise (grey levels)")
    y.add_argument("--no-blur", action="store_true", help="no motion blur")
    _common(y)

    d = sub.add_parser("demo", help="the embedded default: a generated sequence, PF + iSAM2, "
                       "report")
    d.add_argument("--out", default="demo_out", help="output folder (default demo_out)")
    d.add_argument("--frames", type=int, default=None,
                   help="query frames (default 100; 300 with --poses-only)")
    d.add_argument("--poses-only", action="store_true", help="no images: generated poses with "
                   "CNN-like errors straight into the filter")
    d.add_argument("--runs", type=int, default=3)
    d.add_argument("--seed", type=int, default=0)
    _common(d)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    level = logging.WARNING if args.quiet else getattr(logging, args.log_level.upper())
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    from hybridloc.errors import HybridlocError
    try:
        if args.command == "run":
            from hybridloc.cli.run import command
        elif args.command == "sweep":
            from hybridloc.cli.sweep import command
        elif args.command == "evaluate":
            from hybridloc.cli.evaluate import command
        elif args.command == "synth":
            from hybridloc.cli.synth import command
        elif args.command == "train":
            from hybridloc.cli.train import command
        else:
            from hybridloc.cli.demo import command
            if args.frames is None:
                args.frames = 300 if args.poses_only else 100
        return command(args)
    except HybridlocError as e:
        print(f"hybridloc {args.command}: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # the reader of our output went away (``| head``): not an error of the run
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except np.linalg.LinAlgError as e:
        print(f"hybridloc {args.command}: error: numerical failure ({e}): a covariance or "
              "system matrix is singular or not finite; check the inputs for huge or "
              "degenerate values", file=sys.stderr)
        return 2
    except MemoryError:
        print(f"hybridloc {args.command}: error: out of memory (fewer particles, frames or a "
              "smaller image size)", file=sys.stderr)
        return 2
    except OSError as e:
        where = f"{e.filename}: " if e.filename else ""
        print(f"hybridloc {args.command}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"hybridloc {args.command}: interrupted; finished runs are kept", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
