"""PF alone against graph-smoothed (iSAM2 causal and lagged, batch), with oracle and with
non-oracle (constant-velocity) motion, over 10 seeds, on the paper's floor CNN stream and on
real relocalizer streams of 7-Scenes.

For every (stream, motion) it runs a full experiment (report folder with figures) and then
prints and plots the comparison: mean, median and worst-frame translation error of each stream
(min / max over seeds), and whether the targets hold:

* floor, oracle: PF + iSAM2 mean translation <= 0.025 m and mean chordal rotation <= 0.05;
* 7-Scenes, oracle: mean translation <= raw mean / 2, worst frame <= raw worst / 3;
* constant velocity: mean and median never worse than raw, worst frame at most half the raw.

    python examples/compare_pf_vs_smoothed.py --data ../shared/data --out out/compare
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from hybridloc.app.config import BackendConfig, FilterConfig, InputConfig, MotionConfig, RunConfig
from hybridloc.app.experiment import run_experiment
from hybridloc.app.sources import FileMeasurements
from hybridloc.cli.run import parse_cv_acc
from hybridloc.evaluation import plots

STREAMS = ("pf", "isam2_causal", "isam2_lagged", "batch")


def datasets(data: Path, scenes, methods):
    f = data / "floor_cnn_estimates"
    yield "floor", InputConfig(fused=str(f / "fused.npy"), unfused=str(f / "unfused.npy"),
                               groundtruth=str(f / "groundtruth.npy"))
    s = data / "7scenes_relocalizer_estimates"
    for scene in scenes:
        for m in methods:
            yield f"{scene}_{m}", InputConfig(
                measurements=str(s / "estimates" / f"{scene}_{m}.txt"),
                groundtruth=str(s / "groundtruth" / f"{scene}_test.txt"))


def parse_override(text: str) -> tuple[str, object]:
    """``FIELD=VALUE`` with VALUE a TOML value (``0.5``, ``true``, ``"x"``) or a bare word."""
    import tomllib
    key, sep, value = text.partition("=")
    if not sep:
        raise SystemExit(f"--set {text!r}: expected FIELD=VALUE")
    try:
        return key.strip(), tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        return key.strip(), value.strip()


def seeds_stat(doc, stream, q, stat):
    return np.array([r["streams"][stream][q][stat] for r in doc["runs"]])


def check(name: str, motion: str, doc) -> tuple[dict, list[str]]:
    raw_name = "fused" if "fused" in doc["runs"][0]["streams"] else "measurements"
    raw = doc["runs"][0]["streams"][raw_name]["translation"]
    res, notes = {}, []
    for s in ("isam2_causal", "isam2_lagged"):
        mean, med = seeds_stat(doc, s, "translation", "mean"), seeds_stat(doc, s, "translation",
                                                                          "median")
        worst = seeds_stat(doc, s, "translation", "max")
        rot = seeds_stat(doc, s, "rotation", "mean")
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
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--particles", type=int, default=None,
                    help="particles (default: the preset's, 1000)")
    ap.add_argument("--lag", type=int, default=10)
    ap.add_argument("--scenes", nargs="+", default=["chess", "fire", "heads", "office"])
    ap.add_argument("--methods", nargs="+", default=["dsac_rgb"],
                    help="as, dsac_rgb, dsac_rgbd, hloc, r2d2_rgb, r2d2_rgbd")
    ap.add_argument("--motions", nargs="+", default=["oracle", "constant-velocity"])
    ap.add_argument("--preset", default="default", help="particle filter preset")
    ap.add_argument("--priors", default="auto", choices=["auto", "posterior", "update"],
                    help="backend priors: the filter's estimates or its measurement updates "
                         "(auto: update with constant-velocity motion, else posterior)")
    ap.add_argument("--motion-factors", default="auto",
                    choices=["auto", "between", "constant-velocity", "both"],
                    help="backend motion factors (auto: zero-acceleration factors with "
                         "constant-velocity motion, else between factors)")
    ap.add_argument("--robust", default="auto", help="robust kernel on the priors (auto: "
                    "huber with constant-velocity motion, else none)")
    ap.add_argument("--cv-acc", default=None, metavar="measured|ROT,TRANS",
                    help="accelerations of the constant-velocity graph (default 0.3,0.15; "
                         "measured: from each stream's own velocity changes)")
    ap.add_argument("--oracle-factor-std", type=float, default=None,
                    help="between factor std of oracle motion, rad and m per frame (default: "
                         "MotionConfig's, 3e-5; 0: the paper's 5%% noise, the first sessions' "
                         "graph)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="particle filter field override, e.g. proposal=optimal (repeatable)")
    a = ap.parse_args()
    overrides = dict(parse_override(x) for x in a.set)
    cv_acc = {} if a.cv_acc is None else parse_cv_acc(a.cv_acc)
    table, checks, notes = {}, {}, []
    for name, inp in datasets(a.data, a.scenes, a.methods):
        stream = FileMeasurements(inp).load()
        for motion in a.motions:
            ov = dict(overrides) if a.particles is None else {**overrides,
                                                              "n_particles": a.particles}
            mc = MotionConfig(motion) if a.oracle_factor_std is None else \
                MotionConfig(motion, oracle_factor_std=a.oracle_factor_std)
            cfg = RunConfig(inp, mc, FilterConfig(a.preset, ov),
                            BackendConfig(["isam2", "batch"], lag_frames=a.lag, priors=a.priors,
                                          motion_factors=a.motion_factors, robust=a.robust,
                                          **cv_acc),
                            a.runs, 0)
            doc = run_experiment(cfg, stream, a.out / name / motion, title=f"{name}, {motion}")
            key = f"{name}/{motion}"
            table[key] = {s: {q: [float(seeds_stat(doc, s, "translation", q).min()),
                                  float(seeds_stat(doc, s, "translation", q).max())]
                              for q in ("mean", "median", "max")}
                          for s in doc["runs"][0]["streams"]}
            for s in doc["runs"][0]["streams"]:
                rot_means = seeds_stat(doc, s, "rotation", "mean")
                table[key][s]["rotation_mean"] = [float(rot_means.min()), float(rot_means.max())]
            checks[key], n = check(name, motion, doc)
            notes += n
            print(f"\n{key} ({len(doc['runs'])} seeds; translation error in m, min..max over "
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
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "summary.json").write_text(json.dumps({"table": table, "checks": checks,
                                                     "notes": notes}, indent=2) + "\n")
    labels = list(table)
    for q, ylabel in (("mean", "mean translation error (m)"), ("max", "worst-frame error (m)")):
        vals = {}
        for s in ("measurements", "fused", "pf", "isam2_causal", "isam2_lagged", "batch"):
            vals[s] = [table[k][s][q][1] if s in table[k] else np.nan for k in labels]
        plots.bars(vals, labels, a.out / f"compare_{q}.png", ylabel,
                   title=f"{ylabel}, worst seed of {a.runs}")
    print(f"\nwrote {a.out}/summary.json, compare_mean.png, compare_max.png; "
          f"{len(notes)} target(s) missed")
    for n in notes:
        print("  " + n)


if __name__ == "__main__":
    main()
