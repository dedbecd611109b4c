"""``hybridloc evaluate``: the paper's statistics and evo-equal ATE/RPE of one estimate."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

from hybridloc.app.sources import align_to_reference
from hybridloc.errors import InputError
from hybridloc.evaluation.metrics import (
    RECALL_THRESHOLDS,
    Alignment,
    ate_rpe_summary,
    paper_statistics,
    parse_recall_thresholds,
    recall,
)
from hybridloc.io.files import write_json
from hybridloc.io.trajectory import read_trajectory


def evaluate_files(estimate: str, groundtruth: str, fmt: str | None = None,
                   alignment: Alignment = "none",
                   thresholds: Sequence[tuple[float, float]] = RECALL_THRESHOLDS) -> dict:
    est = read_trajectory(estimate, None if fmt in (None, "auto") else fmt)
    gt = read_trajectory(groundtruth)
    frames, valid, gt_al, dropped = align_to_reference(est, gt, 0.02)
    frames, gt_al = frames.subset(valid), gt_al.subset(valid)
    if len(frames) < 2:
        raise InputError(f"only {len(frames)} frame(s) match the ground truth", estimate)
    out = {"estimate": str(estimate), "groundtruth": str(groundtruth), "n_frames": len(frames),
           "unmatched_estimates": dropped}
    out.update(paper_statistics(frames, gt_al))
    out.update(ate_rpe_summary(frames, gt_al, alignment))
    out["recall"] = recall(frames, gt_al, thresholds)
    return out


def command(args) -> int:
    if args.json and Path(args.json).is_dir():
        raise InputError("--json names a folder; give a file name", args.json)
    thresholds = parse_recall_thresholds(args.recall) if args.recall else RECALL_THRESHOLDS
    res = evaluate_files(args.estimate, args.groundtruth, args.format, args.alignment,
                         thresholds)
    if args.json:
        write_json(args.json, res)
    if args.quiet:
        return 0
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
    print("recall: " + ", ".join(f"{k} {v:.3f}" for k, v in res["recall"].items()))
    if args.json is None:
        return 0
    print(f"wrote {args.json}")
    return 0

