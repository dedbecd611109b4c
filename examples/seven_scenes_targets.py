"""Issue 16's targets on a finished 7-Scenes sweep (``examples/grids/seven_scenes.toml``, or any
sweep over ``<scene>_<method>`` streams with oracle motion): per stream, over its seeds, the
worst ratio of ``isam2_causal`` to the raw relocalizer (mean and worst frame; targets at most
0.5 and a third), and the causal reference it must never lose to: the running mean of the raw
translation errors along the rigid ground-truth chain from each sequence's start
(``examples/smoothing_bound.py``), its mean and worst frame; and, where the sweep has it,
``isam2_causal``'s ANEES over the seeds against issue 18's 3-12.

    hybridloc sweep examples/grids/seven_scenes.toml --out out/7s
    python examples/seven_scenes_targets.py out/7s --data ../shared/data
"""
from __future__ import annotations

import argparse
import csv
import json
from collections import defaultdict
from pathlib import Path

from hybridloc.app.sources import seven_scenes_stream
from hybridloc.evaluation.metrics import frame_errors, running_mean_error


def _as_written(x: float) -> float:
    """``x`` at the precision summary.csv writes its numbers with (6 significant digits)."""
    return float(f"{x:.6g}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep", type=Path)
    ap.add_argument("--data", type=Path, default=Path("../shared/data"))
    ap.add_argument("--motion", default="oracle")
    a = ap.parse_args()
    with open(a.sweep / "summary.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["estimate"] == "isam2_causal" and
                r.get("motion.source", a.motion) == a.motion]
    by_stream: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        by_stream[r["stream"]].append(r)
    s7 = a.data / "7scenes_relocalizer_estimates"
    print(f"isam2_causal with {a.motion} motion, worst seed; reference: the running mean of the "
          "raw errors from each sequence's start")
    print(f"{'stream':<18}{'seeds':>6}{'mean ratio':>11}{'max ratio':>10}{'causal mean':>12}"
          f"{'ref mean':>9}{'causal max':>11}{'ref max':>8}  targets")
    report, held = {}, 0
    for name, rs in sorted(by_stream.items()):
        scene, method = name.split("_", 1)
        s = seven_scenes_stream(s7, scene, method)
        ref = running_mean_error(s.frames, s.valid, s.groundtruth)[s.valid]
        raw = frame_errors(s.frames.subset(s.valid), s.groundtruth.subset(s.valid))
        mean_r = max(float(r["translation_mean_ratio"]) for r in rs)
        max_r = max(float(r["translation_max_ratio"]) for r in rs)
        c_mean = max(float(r["translation_mean"]) for r in rs)
        c_max = max(float(r["translation_max"]) for r in rs)
        # summary.csv holds the causal errors to 6 significant digits: the reference is
        # compared at the same precision (a sequence's first frame, where both are the raw
        # measurement, read 0.149572 against 0.1495717 before)
        ok = {"mean <= raw/2": bool(mean_r <= 0.5), "worst <= raw/3": bool(max_r <= 1 / 3),
              "mean <= reference": bool(c_mean <= _as_written(ref.mean())),
              "worst <= reference": bool(c_max <= _as_written(ref.max()))}
        held += all(ok.values())
        anees = [float(r["anees"]) for r in rs if r.get("anees")]
        report[name] = {"seeds": len(rs), "mean_ratio": mean_r, "max_ratio": max_r,
                        "anees": [min(anees), max(anees)] if anees else None,
                        "anees_in_3_12": bool(anees) and 3 <= min(anees) and max(anees) <= 12,
                        "causal_mean": c_mean, "causal_max": c_max,
                        "raw_mean": float(raw["translation"].mean()),
                        "raw_max": float(raw["translation"].max()),
                        "reference_mean": float(ref.mean()), "reference_max": float(ref.max()),
                        "targets": ok}
        print(f"{name:<18}{len(rs):>6}{mean_r:>11.3f}{max_r:>10.3f}{c_mean:>12.4f}"
              f"{ref.mean():>9.4f}{c_max:>11.3f}{ref.max():>8.3f}  "
              + ", ".join(f"{k} {'ok' if v else 'MISSED'}" for k, v in ok.items()))
    print(f"\n{held} of {len(report)} streams meet all four targets on every seed")
    rated = {n: r for n, r in report.items() if r["anees"]}
    if rated:
        print("isam2_causal ANEES over the seeds (issue 18: between 3 and 12): " + ", ".join(
            f"{n} {r['anees'][0]:.1f}-{r['anees'][1]:.1f}" for n, r in rated.items()))
        print(f"{sum(r['anees_in_3_12'] for r in rated.values())} of {len(rated)} streams "
              "inside 3-12 on every seed")
    (a.sweep / "targets_7scenes.json").write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
