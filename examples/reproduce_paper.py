"""Reproduce the paper's experiment, then beat it.

Runs the particle filter of "Localization Through Particle Filter Powered Neural Network
Estimated Monocular Camera Poses" on its own CNN stream (``floor_cnn_estimates``: unfused and
fused CNN poses with ground truth): 10 runs of the ``paper`` preset with oracle motion (ground
truth differences with 5% noise), the paper's Table 1 rows (unfused, fused, PF upper and lower
bound over the runs) and Figures 2 to 5; then the same with the improved ``default`` preset and
iSAM2. The grid ``examples/grids/reproduce_paper.toml`` (run by ``hybridloc sweep``), then the
paper's bands checked on its two cells.

    python examples/reproduce_paper.py ../shared/data/floor_cnn_estimates --out out/paper
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from hybridloc.app.grid import load_grid
from hybridloc.app.sweep import cell_folder, make_runner, run_sweep

GRID = Path(__file__).parent / "grids" / "reproduce_paper.toml"

#: The paper's PF mean errors over its 10 runs (45-frame stream): translation m, chordal.
PAPER_PF_MEAN_T = (0.025, 0.113)
PAPER_PF_MEAN_R = (0.137, 0.397)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path, help="folder with groundtruth.npy, unfused.npy, fused.npy")
    ap.add_argument("--out", type=Path, default=Path("out/reproduce_paper"))
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=None, help="parallel cells (default: cores)")
    a = ap.parse_args()
    grid = load_grid(GRID, {"data": "."})
    for c in grid.cells:                  # the folder and runs given here, not the grid's
        c.config.update(runs=a.runs, seed=a.seed)
        c.config["input"].update({k: str(a.data / f"{k}.npy")
                                  for k in ("fused", "unfused", "groundtruth")})
    res = run_sweep(grid, a.out, make_runner("local", a.workers))
    if res.failed:
        raise SystemExit(f"{len(res.failed)} cell(s) failed: see {a.out}/failures.json")
    docs = {c.values["filter.preset"]: json.loads((cell_folder(a.out, c) / "metrics.json")
                                                  .read_text()) for c in grid.cells}
    print("\nTable 1 (translation m, rotation chordal); paper preset, oracle motion, "
          f"{a.runs} runs:")
    print(f"{'row':<26}{'min':>9}{'max':>9}{'mean':>9}{'var':>11}")
    for row, v in docs["paper"]["table1"].items():
        print(f"{row:<26}{v['min']:>9.4f}{v['max']:>9.4f}{v['mean']:>9.4f}{v['var']:>11.6f}")
    summary = {}
    for preset, doc in docs.items():
        for stream_name in ("pf", "isam2_lagged"):
            if stream_name not in doc["runs"][0]["streams"]:
                continue
            t = np.array([r["streams"][stream_name]["translation"]["mean"] for r in doc["runs"]])
            r = np.array([r["streams"][stream_name]["rotation"]["mean"] for r in doc["runs"]])
            summary[f"{preset}/{stream_name}"] = {
                "translation_mean_over_runs": [float(t.min()), float(np.median(t)),
                                               float(t.max())],
                "rotation_mean_over_runs": [float(r.min()), float(np.median(r)), float(r.max())],
                "runs_in_paper_band_translation": int(((t >= PAPER_PF_MEAN_T[0]) &
                                                       (t <= PAPER_PF_MEAN_T[1])).sum()),
                "runs_in_paper_band_rotation": int(((r >= PAPER_PF_MEAN_R[0]) &
                                                    (r <= PAPER_PF_MEAN_R[1])).sum()),
                "runs_beating_paper_best": int(((t < PAPER_PF_MEAN_T[0]) &
                                                (r < PAPER_PF_MEAN_R[0])).sum())}
    print(f"\nper-run mean errors (min / median / max over {a.runs} runs); the paper: "
          f"translation {PAPER_PF_MEAN_T[0]}..{PAPER_PF_MEAN_T[1]} m, "
          f"rotation {PAPER_PF_MEAN_R[0]}..{PAPER_PF_MEAN_R[1]}")
    for k, v in summary.items():
        t, r = v["translation_mean_over_runs"], v["rotation_mean_over_runs"]
        print(f"  {k:<22} translation {t[0]:.4f} / {t[1]:.4f} / {t[2]:.4f} m   rotation "
              f"{r[0]:.4f} / {r[1]:.4f} / {r[2]:.4f}   in paper band: "
              f"{v['runs_in_paper_band_translation']}/{a.runs} (t), "
              f"{v['runs_in_paper_band_rotation']}/{a.runs} (R); better than the paper's best on "
              f"both: {v['runs_beating_paper_best']}/{a.runs}")
    (a.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print("\nreports: " + ", ".join(f"{cell_folder(a.out, c)}/report.md" for c in grid.cells))


if __name__ == "__main__":
    main()
