"""``hybridloc evaluate``: the paper's statistics, evo-equal ATE/RPE, drift per metre, recall and
(with covariances) NEES of one or several estimates against one ground truth."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from hybridloc.app.config import InputConfig
from hybridloc.app.sources import align_with_index, measurement_covariances
from hybridloc.errors import InputError
from hybridloc.evaluation.consistency import anees_summary, nees
from hybridloc.evaluation.drift import SEGMENT_LENGTHS, drift_summary
from hybridloc.evaluation.metrics import (
    RECALL_THRESHOLDS,
    Alignment,
    align,
    ate_rpe_summary,
    paper_statistics,
    parse_recall_thresholds,
    recall,
)
from hybridloc.evaluation.tables import Column, Table, metric_table
from hybridloc.io.files import write_json, write_text
from hybridloc.io.trajectory import read_trajectory


def evaluate_files(estimate: str, groundtruth: str, fmt: str | None = None,
                   alignment: Alignment = "none",
                   thresholds: Sequence[tuple[float, float]] = RECALL_THRESHOLDS,
                   delta: int = 1, delta_m: float = 1.0,
                   lengths: Sequence[float] = SEGMENT_LENGTHS,
                   covs: str | None = None, gt_format: str | None = None,
                   times: str | None = None, rate: float | None = None) -> dict[str, Any]:
    """The metrics of one estimate file. ``covs``: its ``(N, 6, 6)`` covariances (gtsam chart,
    the file's frame order; default: the sidecar ``<stem>_cov.npy`` when present), which add
    ``nees`` (after any alignment they are not moved: NEES is computed without alignment)."""
    auto = lambda f: None if f in (None, "auto") else f  # noqa: E731
    est = read_trajectory(estimate, auto(fmt), times=times, rate=rate)
    gt = read_trajectory(groundtruth, auto(gt_format), times=times, rate=rate)
    info: dict[str, Any] = {}
    P = measurement_covariances(InputConfig(measurement_covs=covs), estimate, len(est), info)
    frames, valid, gt_al, dropped, idx = align_with_index(est, gt, 0.02)
    frames, gt_al = frames.subset(valid), gt_al.subset(valid)
    if len(frames) < 2:
        raise InputError(f"only {len(frames)} frame(s) match the ground truth", estimate)
    out: dict[str, Any] = {"estimate": str(estimate), "groundtruth": str(groundtruth),
                           "n_frames": len(frames), "unmatched_estimates": dropped}
    out.update(paper_statistics(frames, gt_al))
    out.update(ate_rpe_summary(frames, gt_al, alignment, delta))
    out["recall"] = recall(frames, gt_al, thresholds)
    out.update(drift_summary(align(frames, gt_al, alignment), gt_al, delta_m, lengths))
    if P is not None:
        out["nees"] = anees_summary(nees(frames, gt_al, P[np.asarray(idx)[valid]]),
                                   segments=frames.segments)
        out["covariances"] = info["measurement_covs"]
    return out


#: The columns of the table of several estimates (like ``evo_res``).
EVALUATE_COLUMNS: dict[str, Column] = {
    "frames": (("n_frames",), 1.0),
    "mean Δt (m)": (("translation", "mean"), 1.0),
    "median Δt (m)": (("translation", "median"), 1.0),
    "max Δt (m)": (("translation", "max"), 1.0),
    "mean ΔR (deg)": (("rotation_deg", "mean"), 1.0),
    "ATE RMSE (m)": (("ate", "translation", "rmse"), 1.0),
    "RPE RMSE (m)": (("rpe", "translation", "rmse"), 1.0),
    "RPE RMSE (deg)": (("rpe", "rotation_deg", "rmse"), 1.0),
    "RPE/m (%)": (("rpe_per_m", "translation_per_m", "mean"), 100.0),
    "deg/m": (("rpe_per_m", "rotation_deg_per_m", "mean"), 1.0),
    "ANEES": (("nees", "anees"), 1.0),
}


def results_table(results: Sequence[dict[str, Any]], names: Sequence[str]) -> Table:
    """One row per estimate (like ``evo_res``)."""
    return metric_table("estimate", {n: [r] for n, r in zip(names, results)}, EVALUATE_COLUMNS)


def _names(paths: Sequence[str]) -> list[str]:
    """Short unique names of the estimate files (their stems, with parents where needed)."""
    parts = [Path(p).with_suffix("").parts for p in paths]
    for k in range(1, max(len(p) for p in parts) + 1):
        names = ["/".join(p[-k:]) for p in parts]
        if len(set(names)) == len(names):
            return names
    return list(paths)


def parse_lengths(text: str) -> tuple[float, ...]:
    try:
        out = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise InputError(f"--segments {text!r}: expected metres, comma-separated") from None
    if not out or not all(x > 0 for x in out):
        raise InputError(f"--segments {text!r}: lengths must be > 0")
    return out


def command(args) -> int:
    for k in ("json", "csv", "latex"):
        v = getattr(args, k)
        if v and Path(v).is_dir():
            raise InputError(f"--{k} names a folder; give a file name", v)
    if args.delta < 1:
        raise InputError(f"--delta must be >= 1 frame, got {args.delta}")
    if not args.delta_m > 0:
        raise InputError(f"--delta-m must be > 0 m, got {args.delta_m}")
    if args.covs and len(args.estimate) != len(args.covs):
        raise InputError(f"{len(args.covs)} --covs for {len(args.estimate)} estimates")
    thresholds = parse_recall_thresholds(args.recall) if args.recall else RECALL_THRESHOLDS
    lengths = parse_lengths(args.segments) if args.segments else SEGMENT_LENGTHS
    covs = args.covs or [None] * len(args.estimate)
    results = [evaluate_files(e, args.groundtruth, args.format, args.alignment, thresholds,
                              args.delta, args.delta_m, lengths, c, args.groundtruth_format,
                              args.times, args.rate)
               for e, c in zip(args.estimate, covs)]
    names = _names(args.estimate)
    table = results_table(results, names)
    if args.json:
        write_json(args.json, results[0] if len(results) == 1 else
                   {"estimates": dict(zip(names, results))})
    if args.csv:
        write_text(args.csv, table.csv())
    if args.latex:
        write_text(args.latex, table.latex())
    if args.quiet:
        return 0
    if len(results) > 1:
        print(f"{len(results)} estimates against {args.groundtruth} (ATE alignment "
              f"{args.alignment}, RPE over {args.delta} frame(s), RPE/m over {args.delta_m:g} m)")
        print("\n".join(table.markdown()))
    else:
        print_one(results[0])
    for k in ("json", "csv", "latex"):
        if getattr(args, k):
            print(f"wrote {getattr(args, k)}")
    return 0


def print_one(res: dict[str, Any]) -> None:
    print(f"{res['n_frames']} frames matched ({res['unmatched_estimates']} estimates without "
          "ground truth)")
    print(f"{'':<14}{'min':>10}{'max':>10}{'mean':>10}{'var':>12}{'median':>10}{'rmse':>10}")
    for k, unit in (("translation", "m"), ("rotation", "chordal"), ("rotation_deg", "deg")):
        s = res[k]
        print(f"{k + ' (' + unit + ')':<14}" + "".join(
            f"{s[q]:>10.4f}" if q != "var" else f"{s[q]:>12.6f}"
            for q in ("min", "max", "mean", "var", "median", "rmse")))
    a, r = res["ate"], res["rpe"]
    print(f"ATE ({a['alignment']}): translation RMSE {a['translation']['rmse']:.4f} m, rotation "
          f"RMSE {a['rotation_deg']['rmse']:.3f} deg")
    if r["translation"]:
        print(f"RPE (delta {r['delta']} frame): translation RMSE {r['translation']['rmse']:.4f} "
              f"m, rotation RMSE {r['rotation_deg']['rmse']:.3f} deg")
    pm = res["rpe_per_m"]
    if pm["pairs"]:
        print(f"RPE per metre (over {pm['delta_m']:g} m, {pm['pairs']} pairs): translation "
              f"{100 * pm['translation_per_m']['mean']:.2f} %, rotation "
              f"{pm['rotation_deg_per_m']['mean']:.3f} deg/m")
    if "all" in res["kitti"]:
        k = res["kitti"]["all"]
        print(f"KITTI segments ({', '.join(x for x in res['kitti'] if x != 'all')} m): "
              f"translation {k['translation_pct']:.2f} %, rotation {k['rotation_deg_per_m']:.3f} "
              "deg/m")
    print("recall: " + ", ".join(f"{k} {v:.3f}" for k, v in res["recall"].items()))
    if "nees" in res and res["nees"]:
        n = res["nees"]
        print(f"NEES ({res['covariances']}): ANEES {n['anees']:.2f} (6 when consistent; 95% "
              f"bounds {n['anees_bounds'][0]:.2f}..{n['anees_bounds'][1]:.2f} for independent "
              f"frames, {n['anees_bounds_correlated'][0]:.2f}.."
              f"{n['anees_bounds_correlated'][1]:.2f} for the stream's correlation time "
              f"{n['tau']:.1f} frames), "
              f"{100 * n['fraction_within']:.1f}% of frames within chi2(6) 95%")
