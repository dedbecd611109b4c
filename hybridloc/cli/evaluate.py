"""``hybridloc evaluate``: the paper's statistics, evo-equal ATE/RPE, drift per metre, recall and
(with covariances) NEES of one or several estimates against one ground truth."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from hybridloc.app.sources import align_with_index, sidecar_path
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
from hybridloc.evaluation.tables import Table
from hybridloc.io.files import write_json, write_text
from hybridloc.io.trajectory import load_npy_array, read_trajectory


def _covs(path: str | Path | None, n: int) -> np.ndarray | None:
    if path is None:
        return None
    a = load_npy_array(Path(path))
    if a.shape != (n, 6, 6):
        raise InputError(f"covariances of shape {a.shape} for an estimate of {n} poses; "
                         f"expected ({n}, 6, 6)", path)
    return a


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
    if covs is None and sidecar_path(estimate).is_file():
        covs = str(sidecar_path(estimate))
    P = _covs(covs, len(est))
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
        out["nees"] = anees_summary(nees(frames, gt_al, P[np.asarray(idx)[valid]]))
        out["covariances"] = str(covs)
    return out


def results_table(results: Sequence[dict[str, Any]], names: Sequence[str]) -> Table:
    """One row per estimate (like ``evo_res``)."""
    cols = ["estimate", "frames", "mean Δt (m)", "median Δt (m)", "max Δt (m)",
            "mean ΔR (deg)", "ATE RMSE (m)", "RPE RMSE (m)", "RPE RMSE (deg)", "RPE/m (%)",
            "deg/m", "ANEES"]
    rows = []
    for n, r in zip(names, results):
        rpe, pm = r["rpe"], r["rpe_per_m"]
        rows.append([n, r["n_frames"], r["translation"]["mean"], r["translation"]["median"],
                     r["translation"]["max"], r["rotation_deg"]["mean"],
                     r["ate"]["translation"]["rmse"],
                     rpe["translation"].get("rmse", float("nan")),
                     rpe["rotation_deg"].get("rmse", float("nan")),
                     100 * pm["translation_per_m"].get("mean", float("nan")),
                     pm["rotation_deg_per_m"].get("mean", float("nan")),
                     r.get("nees", {}).get("anees", float("nan"))])
    return Table(cols, rows)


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
              f"bounds {n['anees_bounds'][0]:.2f}..{n['anees_bounds'][1]:.2f}), "
              f"{100 * n['fraction_within']:.1f}% of frames within chi2(6) 95%")
