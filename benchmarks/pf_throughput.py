"""ms per particle-filter step (predict + update + estimate + resampling when due) for 200 to
10^6 particles on each array engine (numpy float64; numba's fused kernels when numba is
installed; torch on the cpu in float64 and float32; torch on cuda when there is a GPU), and, in
the same run, a straightforward per-particle loop of the paper preset at 200 particles (the
reference, kept here only), with the ratio.

    python benchmarks/pf_throughput.py [--steps 20] [--max-particles 1000000]
        [--backends numpy,numba,torch:cpu:float64,torch:cpu:float32]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.stats import multivariate_normal

from hybridloc.frontends.pf.filter import ParticleFilter, preset
from hybridloc.frontends.pf.motion import motion_from_poses
from hybridloc.lie import geometry as G


def scene(steps: int, rng):
    xi = np.cumsum(rng.normal(scale=0.02, size=(steps + 1, 6)), 0)
    R, t = G.se3_exp(xi)
    z = G.retract(R, t, rng.normal(scale=0.03, size=(steps + 1, 6)))
    motions = [None] + [motion_from_poses(R[k - 1], t[k - 1], R[k], t[k],
                                          np.diag([1e-4] * 3 + [1e-4] * 3))
                        for k in range(1, steps + 1)]
    return z, motions


def _sync(cfg) -> None:
    if cfg.engine == "torch" and cfg.device.startswith("cuda"):
        import torch
        torch.cuda.synchronize()


def time_filter(cfg, z, motions) -> float:
    pf = ParticleFilter(cfg, seed=0)
    pf.step((z[0][0], z[1][0]), None)
    pf.step((z[0][1], z[1][1]), motions[1])        # warm-up (torch allocators, cuda kernels)
    _sync(cfg)
    t0 = time.perf_counter()
    for k in range(2, len(motions)):
        pf.step((z[0][k], z[1][k]), motions[k])
    _sync(cfg)
    return (time.perf_counter() - t0) / (len(motions) - 2) * 1e3


def backend_settings(spec: str) -> dict:
    """``numpy``, ``numba`` or ``torch:DEVICE:DTYPE`` as PFConfig fields."""
    if spec == "numpy":
        return {"engine": "numpy"}     # not the default: that is 'auto', numba where installed
    if spec == "numba":
        return {"engine": "numba"}
    kind, device, dtype = (spec.split(":") + ["cpu", "float64"])[:3]
    if kind != "torch":
        raise SystemExit(f"backend {spec!r}: numpy, numba or torch:DEVICE:DTYPE")
    return {"engine": "torch", "device": device, "dtype": dtype}


def default_backends() -> str:
    specs = ["numpy", "torch:cpu:float64", "torch:cpu:float32"]
    try:
        import numba  # noqa: F401
        specs.insert(1, "numba")
    except ImportError:
        pass
    try:
        import torch
        if torch.cuda.is_available():
            specs += ["torch:cuda:float64", "torch:cuda:float32"]
    except ImportError:
        specs = [s for s in specs if not s.startswith("torch")]
    return ",".join(specs)


class LoopPaperFilter:
    """The paper's filter as its authors would write it: one Python loop iteration per particle
    in every stage (scipy logm/expm for the log map, multivariate_normal.pdf per particle)."""

    def __init__(self, n, R0, t0, rng):
        from scipy.linalg import expm, logm  # noqa: F401
        self.rng = rng
        self.n = n
        self.parts = []
        for _ in range(n):
            rpy = rng.uniform(-np.pi / 4, np.pi / 4, 3)
            self.parts.append((R0 @ G.euler_zyx_to_matrix(rpy), t0 + rng.uniform(-.25, .25, 3)))
        self.w = np.ones(n) / n

    @staticmethod
    def twist(R, t):
        from scipy.linalg import logm
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        L = np.real(logm(T))
        return np.array([L[0, 3], L[1, 3], L[2, 3], L[2, 1], L[0, 2], L[1, 0]])

    def step(self, Rz, tz, C):
        new = []
        for R, t in self.parts:
            c = C + self.rng.normal(size=6) * 0.05 * np.abs(C)
            new.append((R @ G.euler_zyx_to_matrix(c[3:]), t + c[:3]))
        self.parts = new
        tz_tw = self.twist(Rz, tz)
        for i, (R, t) in enumerate(self.parts):
            self.w[i] *= multivariate_normal.pdf(tz_tw, mean=self.twist(R, t), cov=np.eye(6))
        self.w /= self.w.sum()
        n_eff = 1 / np.sum(self.w ** 2)
        tw = np.array([np.r_[t, G.so3_log(R[None])[0]] for R, t in self.parts])
        mean = tw.mean(0)
        for j in range(3, 6):
            mean[j] = np.arctan2(np.mean(np.sin(tw[:, j])), np.mean(np.cos(tw[:, j])))
        cov = np.zeros((6, 6))
        for x in tw:
            d = x - mean
            cov += np.outer(d, d) / self.n
        if n_eff < self.n / 3:
            W = np.cumsum(self.w)
            r = self.rng.random() / self.n
            count, out = 0, []
            for j in range(self.n):
                u = r + j / self.n
                while u > W[count]:
                    count += 1
                out.append(self.parts[count])
            self.parts = out
            self.w = np.ones(self.n) / self.n
        return mean, cov


def time_loop(z, motions, steps) -> float:
    f = LoopPaperFilter(200, z[0][0], z[1][0], np.random.default_rng(0))
    t0 = time.perf_counter()
    for k in range(1, steps + 1):
        f.step(z[0][k], z[1][k], motions[k].paper)
    return (time.perf_counter() - t0) / steps * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--loop-steps", type=int, default=5)
    ap.add_argument("--max-particles", type=int, default=10 ** 6)
    ap.add_argument("--backends", default=None, help="comma-separated: numpy, "
                    "numba, torch:DEVICE:DTYPE (default: numpy, numba when installed, torch cpu "
                    "float64/float32, plus cuda when torch sees a GPU)")
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    z, motions = scene(max(a.steps, 2) + 1, rng)
    counts = [n for n in (200, 10 ** 3, 10 ** 4, 10 ** 5, 10 ** 6) if n <= a.max_particles]
    specs = (a.backends or default_backends()).split(",")
    print(f"{'backend':<19} {'particles':>10} {'paper ms/step':>14} {'default ms/step':>16} "
          f"{'paper us/particle':>18}")
    rows: dict[str, dict[int, tuple[float, float]]] = {}
    for n in counts:                 # backends side by side per count: one noise level each
        steps = a.steps if n <= 10 ** 5 else max(3, a.steps // 5)
        for spec in specs:
            be = backend_settings(spec)
            ms_p = time_filter(preset("paper", n_particles=n, **be), z, motions[:steps + 2])
            ms_d = time_filter(preset("default", n_particles=n, **be), z, motions[:steps + 2])
            rows.setdefault(spec, {})[n] = (ms_p, ms_d)
            print(f"{spec:<19} {n:>10} {ms_p:>14.3f} {ms_d:>16.3f} {ms_p / n * 1e3:>18.3f}",
                  flush=True)
    base = rows[specs[0]]
    for spec in specs[1:]:
        print(f"speed-up of {spec} over {specs[0]} (paper / default preset): " +
              ", ".join(f"{n}: {base[n][0] / rows[spec][n][0]:.2f} / "
                        f"{base[n][1] / rows[spec][n][1]:.2f}" for n in counts))
    loop = time_loop(z, motions, a.loop_steps)
    print(f"\nper-particle loop reference, paper preset, 200 particles: {loop:.1f} ms/step")
    for spec in specs:
        print(f"ratio loop / vectorized ({spec}) at 200 particles: "
              f"{loop / rows[spec][200][0]:.0f}x")
    if 10 ** 4 in base and counts[-1] > 10 ** 4:
        big = counts[-1]
        for spec in specs:
            r = rows[spec]
            print(f"linearity ({spec}): ms/step ratio {big} vs 10^4 particles = "
                  f"{r[big][0] / r[10 ** 4][0]:.1f} (paper), "
                  f"{r[big][1] / r[10 ** 4][1]:.1f} (default); linear = {big / 10 ** 4:.0f}")


if __name__ == "__main__":
    main()
