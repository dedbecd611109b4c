"""A generated sequence for the demo and for tests: a hand-held camera walking through a room,
and pose measurements with CNN-like errors.

The path is smooth (sums of slow sinusoids), looking at a slowly moving point; camera frame as
TUM (x right, y down, z forward), poses camera-to-world, world z up. Measurement errors are a
mixture like the paper's CNN stream: most frames within a few centimetres and degrees, bursts of
outlier frames (decimetres to a metre, tens of degrees) and one gross outlier.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hybridloc.io.trajectory import Trajectory
from hybridloc.lie.geometry import retract, so3_exp


def look_at(p: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world rotations (N, 3, 3) of cameras at p (N, 3) looking at target (N, 3)."""
    z = target - p
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    x = np.cross(z, np.asarray(up))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=2)


def handheld_path(n: int = 300, hz: float = 10.0, seed: int = 0) -> Trajectory:
    """A smooth hand-held trajectory of ``n`` frames at ``hz`` in a 5 x 4 m room."""
    rng = np.random.default_rng(seed)
    s = np.arange(n) / hz
    ph = rng.uniform(0, 2 * np.pi, 8)
    p = np.stack([1.6 * np.sin(0.11 * s + ph[0]) + 0.2 * np.sin(0.53 * s + ph[1]),
                  1.2 * np.sin(0.07 * s + ph[2]) + 0.15 * np.sin(0.61 * s + ph[3]),
                  1.4 + 0.1 * np.sin(0.37 * s + ph[4])], 1)
    target = np.stack([2.5 * np.cos(0.05 * s + ph[5]), 2.0 * np.sin(0.05 * s + ph[6]),
                       1.2 + 0.3 * np.sin(0.2 * s + ph[7])], 1)
    R = look_at(p, target)
    roll = 0.08 * np.sin(0.9 * s + ph[0])
    R = R @ so3_exp(np.stack([np.zeros(n), np.zeros(n), roll], 1))
    return Trajectory(s, R, p)


@dataclass(frozen=True)
class NoiseModel:
    """CNN-like measurement errors: ``sigma_t`` (m) and ``sigma_r`` (rad) per frame, a fraction
    ``outlier_rate`` of frames in bursts with errors of ``outlier_t`` m and ``outlier_r`` rad
    scale, and ``gross`` (m) for one frame."""

    sigma_t: float = 0.03
    sigma_r: float = 0.02
    outlier_rate: float = 0.08
    outlier_t: float = 0.6
    outlier_r: float = 0.5
    gross: float = 50.0


def cnn_like_measurements(gt: Trajectory, noise: NoiseModel = NoiseModel(), seed: int = 0
                          ) -> tuple[Trajectory, np.ndarray]:
    """Noisy absolute poses of ``gt`` and the boolean mask of outlier frames."""
    rng = np.random.default_rng(seed + 1000)
    n = len(gt)
    xi = np.concatenate([rng.normal(scale=noise.sigma_r, size=(n, 3)),
                         rng.normal(scale=noise.sigma_t, size=(n, 3))], 1)
    out = np.zeros(n, dtype=bool)
    n_out = int(round(noise.outlier_rate * n))
    while out.sum() < n_out:
        start, length = rng.integers(5, max(6, n - 5)), rng.integers(1, 5)
        out[start:start + length] = True
    k = int(out.sum())
    xi[out, :3] = rng.normal(scale=noise.outlier_r, size=(k, 3))
    xi[out, 3:] = rng.normal(scale=noise.outlier_t, size=(k, 3))
    R, t = retract(gt.R, gt.t, xi)
    if noise.gross > 0 and n > 10:
        g = int(rng.integers(n // 2, n - 2))
        t[g] += noise.gross * np.array([0.6, -0.8, 0.0])
        out[g] = True
    return Trajectory(gt.timestamps, R, t), out


def ar1_errors(n: int, rho: float, cov: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A stationary AR(1) sequence of ``n`` error vectors (N, D): covariance ``cov`` (D x D) at
    every frame, lag-one correlation ``rho`` on every axis (``e_k = rho e_{k-1} + sqrt(1 -
    rho^2) L w_k``, ``cov = L L^T``); a relocalizer's slowly varying errors, in tests and
    benchmarks of the consistency measures."""
    L = np.linalg.cholesky(np.asarray(cov, dtype=np.float64))
    d = len(L)
    e = np.zeros((n, d))
    e[0] = L @ rng.normal(size=d)
    for k in range(1, n):
        e[k] = rho * e[k - 1] + np.sqrt(1 - rho ** 2) * (L @ rng.normal(size=d))
    return e
