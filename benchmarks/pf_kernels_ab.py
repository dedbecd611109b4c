"""The numba engine's kernels of an earlier commit against today's, alternated in one process:
ms per filter step (``pf_throughput.py``'s scene and timing) for both presets, and the ratio
today / earlier (this machine's speed drifts between runs by up to 1.5x, so only a ratio within
one run is a measurement).

    python benchmarks/pf_kernels_ab.py [--ref 2b170cc] [--particles 100000] [--reps 4]

The earlier ``frontends/pf/engines/numba_kernels.py`` is read with ``git show REF:...`` and
loaded as a module of its own (compiled here, not cached); everything else (the filter, the
random numbers' order) is today's, so the ratio is the kernels' alone. The weights go with
the kernels: where the earlier module has no weight kernels (before the twentieth session),
its runs use numpy's :class:`Weights`. Both
kernel sets give the same runs to rounding (``tests/test_numba_engine.py`` holds each against
numpy).
Not smoke-tested in CI: compiling a second set of kernels takes about a minute.
"""
from __future__ import annotations

import argparse
import tempfile
from functools import partial
from pathlib import Path

import numpy as np
from git_ref import load_at
from pf_throughput import scene, time_filter

from hybridloc.frontends.pf.engines import numba_kernels
from hybridloc.frontends.pf.engines.ops import NumbaWeights, ops_for
from hybridloc.frontends.pf.filter import preset
from hybridloc.frontends.pf.weights import Weights

KERNELS = "frontends/pf/engines/numba_kernels.py"


def load_kernels(ref: str, folder: Path):
    """The kernels module as it was at ``ref`` (numba's disk cache off for it)."""
    module = load_at(ref, KERNELS, "numba_kernels_ref", folder,
                     lambda src: src.replace("cache=True, ", ""))
    if not hasattr(module, "systematic_indices"):       # before that kernel: its two passes
        def systematic_indices(w, r, out):
            c = np.cumsum(w)
            c[-1] = 1.0
            module.inverse_cdf_sorted(c, (r + np.arange(len(out))) / len(out), out)
        module.systematic_indices = systematic_indices
    if not hasattr(module, "student_t_ll_k"):           # before that kernel: numpy's formula
        def student_t_ll_k(n, m2, dof, out):
            out[:] = -0.5 * (dof + 6) * np.log1p(m2 / dof)
        module.student_t_ll_k = student_t_ll_k
    if not hasattr(module, "local_range_at_k"):         # before the fused resampling copy
        module.take_roughened = _gather_then_roughen
    return module                     # compiled as called (the warm-up steps of each timing)


def _gather_then_roughen(ops, R, t, idx, k: float, rng):
    """Resampling with roughening as the kernels before the twenty-fourth session ran it: the
    copy (``gather_k``), then the spread over every copied particle (``local_rows_range_k``)
    and the jitter (``retract_scaled_rows_k``)."""
    R, t = ops.take(R, t, idx)
    n = len(t)
    xi, lo, hi = ops.empty((n, 6)), np.empty(6), np.empty(6)
    ops.k.local_rows_range_k(n, np.ascontiguousarray(R[0]), np.ascontiguousarray(t[0]), R, t,
                             xi, lo, hi)
    noise = ops.normal(rng, (n, 6))
    Ro, to = ops.empty((n, 3, 3)), ops.empty((n, 3))
    ops.k.retract_scaled_rows_k(n, R, t, noise, np.ascontiguousarray(k * (hi - lo) *
                                                                      n ** (-1 / 6)), Ro, to)
    return Ro, to


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ref", default="2b170cc", help="the earlier commit (default: the "
                    "nineteenth session's start)")
    ap.add_argument("--particles", type=int, default=100_000)
    ap.add_argument("--reps", type=int, default=4)
    ap.add_argument("--steps", type=int, default=12)
    a = ap.parse_args()
    ops = ops_for("numba")
    with tempfile.TemporaryDirectory() as tmp:
        earlier = load_kernels(a.ref, Path(tmp))
        z, motions = scene(a.steps, np.random.default_rng(0))
        ms: dict[tuple[str, str], list[float]] = {}
        for _ in range(a.reps):
            for label, kernels in ((a.ref, earlier), ("today", numba_kernels)):
                ops.k = kernels
                ops.weights = NumbaWeights if hasattr(kernels, "reweigh_k") else Weights
                if hasattr(kernels, "take_roughened"):
                    ops.take_roughened = partial(kernels.take_roughened, ops)
                else:
                    ops.__dict__.pop("take_roughened", None)
                for name in ("paper", "default"):
                    cfg = preset(name, engine="numba", n_particles=a.particles)
                    ms.setdefault((name, label), []).append(time_filter(cfg, z, motions))
        ops.k = numba_kernels
        ops.weights = NumbaWeights
        ops.__dict__.pop("take_roughened", None)
    print(f"{a.particles} particles, {a.reps} alternations of {a.steps - 2} timed steps")
    print(f"{'preset':8s} {a.ref + ' ms':>14s} {'today ms':>14s} {'ratio (median)':>15s}")
    for name in ("paper", "default"):
        old, new = np.median(ms[(name, a.ref)]), np.median(ms[(name, "today")])
        print(f"{name:8s} {old:14.2f} {new:14.2f} {new / old:15.3f}")


if __name__ == "__main__":
    main()
