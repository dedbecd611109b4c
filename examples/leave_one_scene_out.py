"""Choose a setting by leave-one-scene-out on a finished sweep: for each scene, the value of the
varied setting with the smallest mean causal error ratio (``isam2_causal`` mean translation over
the raw stream's, averaged over the other scenes' streams and seeds) is chosen on the other
scenes and reported on the held-out one, next to the best value in hindsight there.

    hybridloc sweep examples/grids/seven_scenes_robust.toml --out out/robust
    python examples/leave_one_scene_out.py out/robust --axis backend.robust

Streams are named ``<scene>_<method>`` (the 7-Scenes grids); ``--estimate`` and ``--metric``
pick what is compared (default: isam2_causal, translation_mean_ratio). ``--log-distance-to X``
compares ``|log(metric / X)|`` instead (a setting of the covariances, by ANEES, 6 when right):

    python examples/leave_one_scene_out.py out/shared --axis backend.prior_shared \
        --metric anees --log-distance-to 6
"""
from __future__ import annotations

import argparse
import csv
import json
from collections import defaultdict
from pathlib import Path

import numpy as np


def load(folder: Path, estimate: str, metric: str, axis: str, target: float | None = None
         ) -> dict:
    """{scene: {value: [metric of every cell of that scene]}} from summary.csv; with
    ``target``, ``|log(metric / target)|``."""
    with open(folder / "summary.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["estimate"] == estimate]
    if not rows:
        raise SystemExit(f"{folder}/summary.csv has no rows of {estimate!r}")
    if axis not in rows[0]:
        raise SystemExit(f"{folder}/summary.csv has no axis {axis!r}; axes: "
                         f"{', '.join(k for k in rows[0] if k not in ('cell', 'estimate'))}")
    out: dict = defaultdict(lambda: defaultdict(list))
    if metric not in rows[0]:
        raise SystemExit(f"{folder}/summary.csv has no metric {metric!r}")
    for r in rows:
        x = float(r[metric]) if r[metric] != "" else float("nan")
        out[r["stream"].split("_")[0]][r[axis]].append(
            x if target is None else abs(float(np.log(x / target))))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep", type=Path, help="a finished sweep folder (summary.csv)")
    ap.add_argument("--axis", required=True, help="the varied setting, e.g. backend.robust")
    ap.add_argument("--estimate", default="isam2_causal")
    ap.add_argument("--metric", default="translation_mean_ratio")
    ap.add_argument("--log-distance-to", type=float, default=None, metavar="X",
                    help="compare |log(metric / X)| (e.g. --metric anees --log-distance-to 6)")
    a = ap.parse_args()
    data = load(a.sweep, a.estimate, a.metric, a.axis, a.log_distance_to)
    scenes = sorted(data)
    values = sorted({v for s in data.values() for v in s})
    what = a.metric if a.log_distance_to is None else f"|log({a.metric} / {a.log_distance_to:g})|"
    print(f"{what} of {a.estimate} (lower is better), mean over streams and seeds")
    print(f"  {'scene':<10}" + "".join(f"{v:>14}" for v in values))
    for s in scenes:
        print(f"  {s:<10}" + "".join(f"{np.mean(data[s][v]):>14.4f}" if data[s][v] else
                                     f"{'-':>14}" for v in values))
    report = {}
    print("\nleave one scene out: chosen on the other scenes, reported on the held-out one")
    for held in scenes:
        train = [s for s in scenes if s != held]
        score = {v: np.mean([np.mean(data[s][v]) for s in train if data[s][v]])
                 for v in values}
        chosen = min(score, key=lambda v: score[v])
        best = min(values, key=lambda v: np.mean(data[held][v]) if data[held][v] else np.inf)
        got, ideal = float(np.mean(data[held][chosen])), float(np.mean(data[held][best]))
        report[held] = {"chosen_on": train, "chosen": chosen, "held_out": got,
                        "best_in_hindsight": best, "best_value": ideal,
                        "worst_cell_held_out": float(np.max(data[held][chosen]))}
        print(f"  {held:<10} chosen {chosen!r} on {', '.join(train)}: {got:.4f} "
              f"(worst cell {report[held]['worst_cell_held_out']:.4f}); best in hindsight "
              f"{best!r}: {ideal:.4f}")
    out = a.sweep / f"loso_{a.axis.replace('.', '_')}" \
        f"{'' if a.log_distance_to is None else '_' + a.metric}.json"
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
