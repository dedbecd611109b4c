"""How often the ANEES bounds of ``metrics.json`` hold a consistent stream's ANEES: streams
whose whitened errors are AR(1) per axis (unit variance, lag-one correlation rho; the NEES is
then chi-square 6 at every frame, its autocorrelation time ``(1 + rho^2) / (1 - rho^2)``), for
the bounds of independent frames (``anees_bounds``) and the correlated ones
(``anees_bounds_correlated``, from the series' own autocorrelation time). A bound at 95% should
hold about 95% of them.

    python benchmarks/anees_coverage.py [--streams 400] [--seed 2]
"""
from __future__ import annotations

import argparse

import numpy as np

from hybridloc.evaluation.consistency import anees_summary
from hybridloc.simulation.poses import ar1_errors


def ar1_nees(rng: np.random.Generator, n: int, rho: float) -> np.ndarray:
    return np.sum(ar1_errors(n, rho, np.eye(6), rng) ** 2, 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--streams", type=int, default=400)
    ap.add_argument("--seed", type=int, default=2)
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)
    print("| rho | frames | tau (closed form) | tau measured (median) | independent bounds hold "
          "| correlated bounds hold |")
    print("|---|---|---|---|---|---|")
    for rho in (0.0, 0.5, 0.9, 0.95):
        for n in (200, 300, 1000):
            taus, ind, cor = [], 0, 0
            for _ in range(a.streams):
                s = anees_summary(ar1_nees(rng, n, rho))
                taus.append(s["tau"])
                ind += s["anees_bounds"][0] <= s["anees"] <= s["anees_bounds"][1]
                cor += s["anees_bounds_correlated"][0] <= s["anees"] <= \
                    s["anees_bounds_correlated"][1]
            print(f"| {rho} | {n} | {(1 + rho ** 2) / (1 - rho ** 2):.2f} | "
                  f"{np.median(taus):.2f} | {ind / a.streams:.3f} | {cor / a.streams:.3f} |")


if __name__ == "__main__":
    main()
