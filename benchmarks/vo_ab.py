"""The RGB-D (or monocular) odometry of an earlier commit against today's, alternated in one
process on the same frames: ms per frame of ``RGBDOdometry.step`` (``MonoOdometry.step`` with
``--odometry mono``; images in memory, the default config), the ratio of the medians today /
earlier, whether every pair's pose, covariance, method and tracker are equal between the two,
and where they are not, the largest difference (pose, and covariance relative to its largest
entry) (this machine's speed drifts between runs, so only a ratio within one run is a
measurement).

    python benchmarks/vo_ab.py FOLDER [FOLDER ...] [--ref 9ea1b1c] [--frames 100] [--reps 3]
        [--odometry rgbd|mono]

FOLDER: a TUM RGB-D folder with depth (a ``hybridloc synth`` output's ``query`` folder, or
``../shared/data/tum_fr1_rpy_10hz``); its first ``--frames`` frames are used. The earlier
``frontends/vo/rgbd.py`` is read with ``git show REF:...`` and loaded as a module of its own;
everything it imports is today's.
Not smoke-tested in CI (it needs the repository's history).
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from git_ref import load_at

from hybridloc.frontends.vo import mono as today_mono
from hybridloc.frontends.vo import rgbd as today
from hybridloc.io.datasets import read_tum_rgbd

#: --odometry: today's module, its path in the repository, the odometry and its config
MODULES = {"rgbd": (today, "frontends/vo/rgbd.py", "RGBDOdometry", "VOConfig"),
           "mono": (today_mono, "frontends/vo/mono.py", "MonoOdometry", "MonoConfig")}


def difference(a, b) -> float:
    """The largest difference of two results' rotation, translation and (relative)
    covariance; 0 where both are None, inf where their kind or outcome differs."""
    if a is None or b is None:
        return 0.0 if a is None and b is None else float("inf")
    if (a.ok, a.method) != (b.ok, b.method):
        return float("inf")
    if not a.ok:
        return 0.0
    scale = max(float(np.abs(b.cov).max()), 1e-300)
    return max(float(np.abs(a.R - b.R).max()), float(np.abs(a.t - b.t).max()),
               float(np.abs(a.cov - b.cov).max()) / scale)


def same(a, b) -> bool:
    """Two odometry results equal to the bit, their tracker too (both None for a stream's
    first frame)."""
    return difference(a, b) == 0.0 and getattr(a, "tracker", None) == getattr(b, "tracker",
                                                                               None)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--ref", default="9ea1b1c", help="the earlier commit (default: the "
                    "twenty-fourth session's start)")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--odometry", choices=sorted(MODULES), default="rgbd")
    a = ap.parse_args()
    current, path, cls, cfg = MODULES[a.odometry]
    with tempfile.TemporaryDirectory() as tmp:
        earlier = load_at(a.ref, path, f"{a.odometry}_ref", Path(tmp))
        print(f"{'folder':<20}{a.ref + ' median':>16}{'today median':>14}"
              f"{'ratio of medians':>18}  equal  largest difference  (every repetition: "
              f"{a.ref}; today)")
        for folder in a.folders:
            ds = read_tum_rgbd(folder)
            frames = [(ds.gray(i), ds.depth(i)) for i in range(min(a.frames, len(ds)))]
            ms: dict[str, list[float]] = {"earlier": [], "today": []}
            equal, diff = True, 0.0
            for _ in range(a.reps):
                out = {}
                for name, mod in (("earlier", earlier), ("today", current)):
                    vo = getattr(mod, cls)(ds.camera, getattr(mod, cfg)())
                    t0 = time.perf_counter()
                    out[name] = [vo.step(g, d) for g, d in frames]
                    ms[name].append((time.perf_counter() - t0) / len(frames) * 1e3)
                equal &= all(same(x, y) for x, y in zip(out["earlier"], out["today"]))
                diff = max([diff] + [difference(x, y) for x, y in zip(out["earlier"],
                                                                      out["today"])])
            name = folder.parent.name if folder.name == "query" else folder.name
            fmt = " ".join(f"{v:.1f}" for v in ms["earlier"]), \
                " ".join(f"{v:.1f}" for v in ms["today"])
            m0, m1 = np.median(ms["earlier"]), np.median(ms["today"])
            print(f"{name:<20}{m0:>16.2f}{m1:>14.2f}{m1 / m0:>18.3f}  {str(equal):5s}  "
                  f"{diff:18.1e}  ({fmt[0]}; {fmt[1]})", flush=True)


if __name__ == "__main__":
    main()
