"""PF alone against graph-smoothed (iSAM2 causal and lagged, batch), with oracle and with
non-oracle (constant-velocity) motion, over 10 seeds, on the paper's floor CNN stream and on
real relocalizer streams of 7-Scenes: the grid ``examples/grids/compare_pf_vs_smoothed.toml``
run by ``hybridloc sweep`` (any engine, resumable), then the targets checked on its cells:

* floor, oracle: PF + iSAM2 mean translation <= 0.025 m and mean chordal rotation <= 0.05;
* 7-Scenes, oracle: mean translation <= raw mean / 2, worst frame <= raw worst / 3;
* constant velocity: mean and median never worse than raw, worst frame at most half the raw.

    python examples/compare_pf_vs_smoothed.py --data ../shared/data --out out/compare --workers 2
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from hybridloc.app.grid import parse_grid
from hybridloc.app.sweep import cell_folder, make_runner, run_sweep
from hybridloc.evaluation import plots

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

GRID = Path(__file__).parent / "grids" / "compare_pf_vs_smoothed.toml"


def parse_override(text: str) -> tuple[str, object]:
    """``FIELD=VALUE`` with VALUE a TOML value (``0.5``, ``true``, ``"x"``) or a bare word."""
    key, sep, value = text.partition("=")
    if not sep:
        raise SystemExit(f"--set {text!r}: expected FIELD=VALUE")
    try:
        return key.strip(), tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        return key.strip(), value.strip()


def grid_document(a) -> dict:
    """The grid file, narrowed and overridden by the command line."""
    doc = tomllib.loads(GRID.read_text())
    streams = doc["streams"]
    s7 = "${data}/7scenes_relocalizer_estimates"
    for scene in a.scenes:
        for m in a.methods:
            streams.setdefault(f"{scene}_{m}", {
                "measurements": f"{s7}/estimates/{scene}_{m}.txt",
                "groundtruth": f"{s7}/groundtruth/{scene}_test.txt"})
    keep = ["floor"] + [f"{s}_{m}" for s in a.scenes for m in a.methods]
    doc["streams"] = {k: streams[k] for k in keep if k in streams}
    doc["axes"]["motion.source"] = a.motions
    doc["axes"]["seed"] = list(range(a.runs))
    base = doc["base"]
    filt = base.setdefault("filter", {})
    filt["preset"] = a.preset
    filt.update(dict(parse_override(x) for x in a.set))
    if a.particles is not None:
        filt["n_particles"] = a.particles
    back = base.setdefault("backend", {})
    back.update(lag_frames=a.lag, priors=a.priors, motion_factors=a.motion_factors,
                robust=a.robust)
    if a.cv_acc == "measured":
        back["cv_acc_source"] = "measurements"
    elif a.cv_acc:
        rot, trans = (float(x) for x in a.cv_acc.split(","))
        back.update(cv_acc_source="config", cv_acc_rot=rot, cv_acc_trans=trans)
    if a.oracle_factor_std is not None:
        base.setdefault("motion", {})["oracle_factor_std"] = a.oracle_factor_std
    return doc


def check(name: str, motion: str, per_seed: list[dict]) -> tuple[dict, list[str]]:
    """The targets of (stream, motion) over its seed cells (``per_seed``: each cell's run)."""
    first = per_seed[0]["streams"]
    raw_name = "fused" if "fused" in first else "measurements"
    raw = first[raw_name]["translation"]
    stat = lambda s, q, k: np.array([r["streams"][s][q][k] for r in per_seed])  # noqa: E731
    res, notes = {}, []
    for s in ("isam2_causal", "isam2_lagged"):
        mean, med = stat(s, "translation", "mean"), stat(s, "translation", "median")
        worst, rot = stat(s, "translation", "max"), stat(s, "rotation", "mean")
        if motion == "oracle" and name == "floor":
            ok = bool((mean <= 0.025).all() and (rot <= 0.05).all())
            res[s] = {"target": "mean dt <= 0.025 m and mean dR <= 0.05 on every seed", "ok": ok,
                      "worst_seed_mean_dt": float(mean.max()),
                      "worst_seed_mean_dR": float(rot.max())}
        elif motion == "oracle":
            ok = bool((mean <= raw["mean"] / 2).all() and (worst <= raw["max"] / 3).all())
            res[s] = {"target": "mean <= raw/2 and worst <= raw worst/3 on every seed", "ok": ok,
                      "mean_ratio_worst_seed": float(mean.max() / raw["mean"]),
                      "worst_ratio_worst_seed": float(worst.max() / raw["max"])}
        else:
            ok = bool((mean <= raw["mean"]).all() and (med <= raw["median"]).all() and
                      (worst <= raw["max"] / 2).all())
            res[s] = {"target": "mean, median <= raw and worst <= raw worst/2 on every seed",
                      "ok": ok, "mean_ratio_worst_seed": float(mean.max() / raw["mean"]),
                      "median_ratio_worst_seed": float(med.max() / raw["median"]),
                      "worst_ratio_worst_seed": float(worst.max() / raw["max"])}
        if not ok:
            notes.append(f"{name}/{motion}/{s}: target missed: {res[s]}")
    return res, notes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("../shared/data"))
    ap.add_argument("--out", type=Path, default=Path("out/compare"))
    ap.add_argument("--runs", type=int, default=10, help="seeds 0..N-1 (one cell each)")
    ap.add_argument("--engine", choices=["local", "ray"], default="local")
    ap.add_argument("--workers", type=int, default=None, help="parallel cells (default: cores)")
    ap.add_argument("--particles", type=int, default=None,
                    help="particles (default: the preset's, 1000)")
    ap.add_argument("--lag", type=int, default=10)
    ap.add_argument("--scenes", nargs="+", default=["chess", "fire", "heads", "office"])
    ap.add_argument("--methods", nargs="+", default=["dsac_rgb"],
                    help="as, dsac_rgb, dsac_rgbd, hloc, r2d2_rgb, r2d2_rgbd")
    ap.add_argument("--motions", nargs="+", default=["oracle", "constant-velocity"])
    ap.add_argument("--preset", default="default", help="particle filter preset")
    ap.add_argument("--priors", default="auto",
                    choices=["auto", "posterior", "update", "measurement"])
    ap.add_argument("--motion-factors", default="auto",
                    choices=["auto", "between", "constant-velocity", "both", "wnoa"])
    ap.add_argument("--robust", default="auto", help="robust kernel on the priors")
    ap.add_argument("--cv-acc", default=None, metavar="measured|ROT,TRANS")
    ap.add_argument("--oracle-factor-std", type=float, default=None)
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="particle filter field override, e.g. proposal=optimal (repeatable)")
    a = ap.parse_args()
    grid = parse_grid(grid_document(a), str(GRID), {"data": str(a.data)})
    res = run_sweep(grid, a.out, make_runner(a.engine, a.workers))
    if res.failed:
        raise SystemExit(f"{len(res.failed)} cell(s) failed: see {a.out}/failures.json")
    table, checks, notes = {}, {}, []
    for name in grid.axes["stream"]:
        for motion in grid.axes["motion.source"]:
            cells = [c for c in grid.cells if c.values["stream"] == name and
                     c.values["motion.source"] == motion]
            per_seed = [json.loads((cell_folder(a.out, c) / "metrics.json").read_text())
                        ["runs"][0] for c in cells]
            key = f"{name}/{motion}"
            table[key] = {}
            for s in per_seed[0]["streams"]:
                v = lambda q, k: [r["streams"][s][q][k] for r in per_seed]  # noqa: E731
                table[key][s] = {q: [min(v("translation", q)), max(v("translation", q))]
                                 for q in ("mean", "median", "max")}
                rm = v("rotation", "mean")
                table[key][s]["rotation_mean"] = [min(rm), max(rm)]
            checks[key], n = check(name, motion, per_seed)
            notes += n
            print(f"\n{key} ({len(per_seed)} seeds; translation error in m, min..max over "
                  "seeds)")
            print(f"  {'stream':<15}{'mean':>19}{'median':>19}{'worst frame':>19}"
                  f"{'mean chordal':>19}")
            for s, v in table[key].items():
                f = lambda p: f"{p[0]:.4f}..{p[1]:.4f}"  # noqa: E731
                print(f"  {s:<15}{f(v['mean']):>19}{f(v['median']):>19}{f(v['max']):>19}"
                      f"{f(v['rotation_mean']):>19}")
            for s, c in checks[key].items():
                figures = ", ".join(f"{k}={v:.3f}" for k, v in c.items() if isinstance(v, float))
                print(f"  target {s}: {'HOLDS' if c['ok'] else 'MISSED'} ({figures})")
    (a.out / "summary.json").write_text(json.dumps({"table": table, "checks": checks,
                                                     "notes": notes}, indent=2) + "\n")
    labels = list(table)
    for q, ylabel in (("mean", "mean translation error (m)"), ("max", "worst-frame error (m)")):
        vals = {s: [table[k][s][q][1] if s in table[k] else np.nan for k in labels]
                for s in ("measurements", "fused", "pf", "isam2_causal", "isam2_lagged",
                          "batch")}
        plots.bars(vals, labels, a.out / f"compare_{q}.png", ylabel,
                   title=f"{ylabel}, worst seed of {a.runs}")
    print(f"\nwrote {a.out}/summary.json, summary.csv, compare_mean.png, compare_max.png; "
          f"{len(notes)} target(s) missed")
    for n in notes:
        print("  " + n)


if __name__ == "__main__":
    main()
