"""The measured effect of each option beyond the paper: starting from the ``default`` preset,
change one option at a time and run the floor CNN stream (fused, oracle motion) over 10 seeds;
and a kidnapped-camera stream (generated: the camera is carried 1.5 m away, unknown to the
motion input) for the recovery options.

    python examples/pf_ablation.py ../shared/data/floor_cnn_estimates [--runs 10]
        [--only "optimal,torch"]
"""
from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

from hybridloc.errors import ConfigError
from hybridloc.evaluation.metrics import paper_statistics
from hybridloc.frontends.pf.filter import PRESETS, ParticleFilter
from hybridloc.frontends.pf.motion import OracleMotion
from hybridloc.io.trajectory import Trajectory, read_npy
from hybridloc.lie import geometry as G
from hybridloc.simulation.poses import handheld_path

VARIANTS = {
    "default preset": {},
    "paper twist likelihood (I6)": {"likelihood": "paper-twist", "measurement_cov": None},
    "Gaussian likelihood on Log(x^-1 z)": {"likelihood": "relative"},
    "linear weights (no log-sum-exp)": {"log_weights": False},
    "paper estimate (eq. 7, unweighted)": {"estimator": "paper", "weighted_mean": False},
    "paper estimate (eq. 7, weighted)": {"estimator": "paper", "weighted_mean": True},
    "paper motion model (eq. 3, 5% std)": {"motion_model": "paper"},
    "uniform init (+-0.25 m, +-45 deg)": {"init": "uniform"},
    "no roughening": {"roughening": 0.0},
    "roughening 0.3": {"roughening": 0.3},
    "stratified resampling": {"resampler": "stratified"},
    "multinomial resampling": {"resampler": "multinomial"},
    "residual resampling": {"resampler": "residual"},
    "augmented MCL": {"augmented_mcl": True},
    "recovery after 3 gated frames": {"recover_after": 3},
    "progressive correction (0.5)": {"progressive_ess": 0.5},
    "optimal proposal": {"proposal": "optimal"},
    "200 particles": {"n_particles": 200},
    "torch engine, cpu, float64": {"engine": "torch"},
    "torch engine, cpu, float32": {"engine": "torch", "dtype": "float32"},
    "numba engine": {"engine": "numba"},
}


def kidnapped(rng) -> tuple[Trajectory, Trajectory, Trajectory]:
    gt = handheld_path(120, seed=3)
    R, t = G.retract(gt.R, gt.t, rng.normal(scale=0.02, size=(len(gt), 6)))
    truth = Trajectory(gt.timestamps, gt.R, gt.t.copy())
    truth.t[60:] += [0.0, 1.5, 0.0]
    z = Trajectory(gt.timestamps, R, t.copy())
    z.t[60:] += [0.0, 1.5, 0.0]
    return gt, z, truth


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--only", help="comma-separated parts of variant names to run (default: all)")
    a = ap.parse_args()
    keys = [k.strip() for k in a.only.split(",")] if a.only else None
    variants = {n: v for n, v in VARIANTS.items()
                if keys is None or n == "default preset" or any(k in n for k in keys)}
    gt = read_npy(a.data / "groundtruth.npy")
    z = read_npy(a.data / "fused.npy")
    kg, kz, ktruth = kidnapped(np.random.default_rng(0))
    print(f"{'variant':<38}{'floor mean dt (m)':>22}{'floor mean dR':>18}"
          f"{'kidnap: last 40 mean dt':>26}")
    for name, ov in variants.items():
        try:
            cfg = replace(PRESETS["default"], **ov).validate()
        except ConfigError as e:                  # numba not installed, say
            print(f"{name:<38}skipped: {e}")
            continue
        ts, rs, ks = [], [], []
        for seed in range(a.runs):
            s = paper_statistics(ParticleFilter(cfg, seed=seed).run(z, OracleMotion(gt))
                                 .trajectory, gt)
            ts.append(s["translation"]["mean"])
            rs.append(s["rotation"]["mean"])
        for seed in range(3):
            r = ParticleFilter(cfg, seed=seed).run(kz, OracleMotion(kg))
            ks.append(np.linalg.norm(r.trajectory.t[-40:] - ktruth.t[-40:], axis=1).mean())
        print(f"{name:<38}{np.mean(ts):>12.4f} ({np.min(ts):.3f}..{np.max(ts):.3f})"
              f"{np.mean(rs):>9.4f} ({np.max(rs):.3f})"
              f"{np.mean(ks):>17.3f}", flush=True)


if __name__ == "__main__":
    main()
