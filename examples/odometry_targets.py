"""Issue 15's table for image runs (``hybridloc run --images ... --motion M --backend isam2``):
per run folder, the unfused CNN stream's mean / median / worst translation error and, worst over
the folder's runs, the ratios to it of ``isam2_causal``'s mean and median, ``isam2_lagged``'s
mean and the worst frame of the two smoothed streams (and of each: a causal stream's first frame
holds only that frame's measurement, so where the unfused stream's worst frame is its first,
the causal ratio is 1 for any causal estimator; the last column says where that worst frame
lies); with the RGB-D targets checked (causal mean <= 0.6, causal median <= 0.8, lagged mean
<= 0.4, worst <= 0.5 of the unfused stream's).

    python examples/odometry_targets.py OUT/s0_vo-rgbd OUT/s0_vo-mono ... [--markdown]

The motion of each folder is read from its ``config.toml``.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from hybridloc.app.config import load as load_config
from hybridloc.evaluation.metrics import translation_error
from hybridloc.io.trajectory import associate, read_tum

#: issue 15's RGB-D targets: (ratio name, bound)
RGBD_TARGETS = {"causal_mean": 0.6, "causal_median": 0.8, "lagged_mean": 0.4, "worst": 0.5}


def worst_frame(folder: Path, run: int) -> tuple[int, bool]:
    """The index (in the ground truth) of the unfused stream's worst frame in run ``run``, and
    whether it is the first frame that stream estimates."""
    gt = read_tum(folder / "groundtruth.txt")
    u = read_tum(folder / f"run_{run:03d}" / "cnn_unfused.txt")
    i, j = associate(u.timestamps, gt.timestamps)
    k = int(np.argmax(translation_error(u.t[i], gt.t[j])))
    return int(j[k]), int(i[k]) == 0


def ratios(folder: Path) -> dict:
    """The worst-run ratios of one run folder and its unfused figures."""
    doc = json.loads((folder / "metrics.json").read_text())
    motion = load_config(folder / "config.toml").motion.source
    worst = {k: 0.0 for k in (*RGBD_TARGETS, "causal_worst", "lagged_worst")}
    firsts = []
    for i, run in enumerate(doc["runs"]):
        s = run["streams"]
        u = s["cnn_unfused"]["translation"]
        c, lag = s["isam2_causal"]["translation"], s["isam2_lagged"]["translation"]
        now = {"causal_mean": c["mean"] / u["mean"], "causal_median": c["median"] / u["median"],
               "lagged_mean": lag["mean"] / u["mean"],
               "worst": max(c["max"], lag["max"]) / u["max"],
               "causal_worst": c["max"] / u["max"], "lagged_worst": lag["max"] / u["max"]}
        worst = {k: max(worst[k], v) for k, v in now.items()}
        firsts.append(worst_frame(folder, i))
    return {"motion": motion, "unfused": (u["mean"], u["median"], u["max"]), **worst,
            "runs": len(doc["runs"]), "unfused_worst_at": firsts}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    a = ap.parse_args()
    print("| run | motion | unfused mean / median / max (m) | causal mean / unfused mean | "
          "causal median / unfused median | lagged mean / unfused mean | worst frame / "
          "unfused worst | causal worst / unfused worst | lagged worst / unfused worst | "
          "unfused worst frame | RGB-D targets |")
    print("|" + "---|" * 11)
    for f in a.folders:
        r = ratios(f)
        held = "-" if r["motion"] not in ("vo", "vo-rgbd") else \
            ("hold" if all(r[k] <= b for k, b in RGBD_TARGETS.items()) else "miss")
        m, md, mx = r["unfused"]
        at = sorted({f"{k}{' (first)' if first else ''}" for k, first in r["unfused_worst_at"]})
        print(f"| {f.name} | {r['motion']} | {m:.4f} / {md:.4f} / {mx:.3f} | "
              f"{r['causal_mean']:.3f} | {r['causal_median']:.3f} | {r['lagged_mean']:.3f} | "
              f"{r['worst']:.3f} | {r['causal_worst']:.3f} | {r['lagged_worst']:.3f} | "
              f"{', '.join(at)} | {held} |")


if __name__ == "__main__":
    main()
