"""The particle filter's Karcher estimate with and without the last-pass covariance
(``karcher_mean(..., last_pass_cov=True)``, what the filter uses): passes over the particles
and ms per estimate, the two alternated in one process (this machine's speed drifts between
runs, so only the ratio within a run is a measurement), and how far the covariances differ.

    python benchmarks/karcher_passes.py [--particles 100000] [--reps 8] [--engine numba]

The cloud is a filter's after a few steps of ``benchmarks/pf_throughput.py``'s scene
(``default`` preset), the tolerance the filter's (``KARCHER_TOL``), started at the paper mean
as ``ParticleFilter.estimate`` starts it.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from pf_throughput import backend_settings, scene

from hybridloc.frontends.pf.filter import KARCHER_TOL, ParticleFilter, preset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=100_000)
    ap.add_argument("--reps", type=int, default=8)
    ap.add_argument("--engine", default="numba", help="numpy, numba or torch:DEVICE:DTYPE")
    a = ap.parse_args()
    z, motions = scene(7, np.random.default_rng(0))
    pf = ParticleFilter(preset("default", n_particles=a.particles,
                               **backend_settings(a.engine)), seed=0)
    pf.step((z[0][0], z[1][0]), None)
    for k in range(1, 6):
        pf.step((z[0][k], z[1][k]), motions[k])
    ops, w = pf.ops, pf.weights
    pm, _ = ops.paper_mean_cov(pf.R, pf.t, w, rotvec=pf._rotvec())
    init = ops.paper_mean_pose(pm)

    passes = {"n": 0}
    for name in ("_mean", "_moments"):
        if hasattr(ops, name):
            f = getattr(ops, name)

            def counted(*args, _f=f, **kw):
                passes["n"] += 1
                return _f(*args, **kw)
            setattr(ops, name, counted)

    def run(last: bool):
        return ops.karcher_mean(pf.R, pf.t, w, init=init, iterations=10, tol=KARCHER_TOL,
                                last_pass_cov=last)
    out = {}
    for last in (False, True):
        passes["n"] = 0
        out[last] = run(last)
        out[f"passes{last}"] = passes["n"]
    ms: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(a.reps):
        for last in (False, True):
            best = np.inf
            for _ in range(5):
                t0 = time.perf_counter()
                run(last)
                best = min(best, time.perf_counter() - t0)
            ms[last].append(best * 1e3)
    (Ra, ta, Pa), (Rb, tb, Pb) = out[False], out[True]
    print(f"{a.particles} particles, engine {a.engine}, tolerance {KARCHER_TOL:g}")
    for last, label in ((False, "covariance in a pass at the mean"),
                        (True, "covariance of the last pass (default)")):
        v = ms[last]
        passes_txt = out[f"passes{last}"] if hasattr(ops, "_mean") else "-"
        print(f"  {label:<40} passes {passes_txt}  ms (min of 5, per rep): "
              + " ".join(f"{x:.2f}" for x in v) + f"  median {np.median(v):.2f}")
    print(f"  ratio of the medians: {np.median(ms[True]) / np.median(ms[False]):.2f}; "
          f"same mean: {bool(np.array_equal(Ra, Rb) and np.array_equal(ta, tb))}; covariance "
          f"difference {np.abs(Pa - Pb).max() / np.abs(Pa).max():.1e} relative")


if __name__ == "__main__":
    main()
