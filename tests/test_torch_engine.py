"""The particle filter's torch engine: the geometry on tensors against the numpy functions
(themselves tested against gtsam), one filter update on the same particles against the numpy
backend, the resamplers with the same uniforms, seeded runs, the paper's band, bad settings."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from hybridloc.errors import ConfigError  # noqa: E402
from hybridloc.evaluation.metrics import frame_errors  # noqa: E402
from hybridloc.frontends.pf.filter import ParticleFilter, PFConfig, preset  # noqa: E402
from hybridloc.frontends.pf.motion import OracleMotion  # noqa: E402
from hybridloc.frontends.pf.resampling import RESAMPLERS  # noqa: E402
from hybridloc.io.trajectory import read_npy  # noqa: E402
from hybridloc.lie import geometry as G  # noqa: E402

TOL = {"float64": 1e-11, "float32": 2e-5}


def hard_twists(rng, n=600):
    """Rotation angles near 0, generic and near pi, random translations."""
    ang = np.concatenate([rng.uniform(0, 1e-6, n // 3), rng.uniform(0, np.pi, n // 3),
                          np.pi - rng.uniform(1e-7, 1e-5, n // 3)])
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return np.concatenate([axis * ang[:, None], rng.normal(size=(n, 3))], 1)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_geometry_on_tensors_equals_numpy(dtype, rng):
    xi = hard_twists(rng)
    R, t = G.se3_exp(xi)
    T = lambda a: torch.as_tensor(a, dtype=getattr(torch, dtype))  # noqa: E731
    tol = TOL[dtype]
    Rt, tt = G.se3_exp(T(xi))
    assert isinstance(Rt, torch.Tensor) and Rt.dtype == getattr(torch, dtype)
    np.testing.assert_allclose(Rt.numpy(), R, atol=tol)
    np.testing.assert_allclose(tt.numpy(), t, atol=tol * 10)
    # the log near pi is defined up to the sign of the axis: compare through Exp
    Rb, tb = G.se3_exp(G.se3_log(T(R), T(t)).double().numpy())
    np.testing.assert_allclose(Rb, R, atol=tol * 10)
    np.testing.assert_allclose(tb, t, atol=tol * 1e3)          # V^-1 is large near pi
    generic = slice(0, 400)
    np.testing.assert_allclose(G.local_coordinates(T(R[0]), T(t[0]), T(R), T(t)).numpy()[generic],
                               G.local_coordinates(R[0], t[0], R, t)[generic], atol=tol * 100)
    rpy = rng.uniform(-3, 3, size=(50, 3))
    np.testing.assert_allclose(G.euler_zyx_to_matrix(T(rpy)).numpy(), G.euler_zyx_to_matrix(rpy),
                               atol=tol)
    np.testing.assert_allclose(G.paper_twist(T(R), T(t)).numpy()[generic],
                               G.paper_twist(R, t)[generic], atol=tol * 100)
    # numpy arguments mixed in are moved to the tensor's kind
    Rc, tc = G.compose(R[0], t[0], T(R), T(t))
    assert isinstance(Rc, torch.Tensor)
    np.testing.assert_allclose(Rc.numpy(), G.compose(R[0], t[0], R, t)[0], atol=tol * 10)


def twin_filters(cfg: PFConfig, rng, device="cpu"):
    """A numpy and a torch float64 filter holding the very same particles and weights."""
    a = ParticleFilter(cfg, seed=0)
    b = ParticleFilter(replace(cfg, engine="torch", device=device), seed=0)
    R, t = G.se3_exp(rng.normal(scale=0.2, size=(cfg.n_particles, 6)))
    logw = np.log(rng.random(cfg.n_particles))
    a.set_particles(R, t, logw - np.log(np.exp(logw).sum()))
    b.set_particles(*(torch.as_tensor(x, device=device) for x in (a.R, a.t, a.logw)))
    return a, b


@pytest.mark.parametrize("name", ["paper", "default", "cnn"])
def test_one_update_and_estimate_equal_numpy(name, rng):
    cfg = preset(name, n_particles=500)
    a, b = twin_filters(cfg, rng)
    Rz, tz = G.se3_exp(rng.normal(scale=0.1, size=6))
    cov = np.diag([0.02, 0.03, 0.02, 0.05, 0.04, 0.06]) ** 2
    if cfg.progressive_ess > 0:                    # its stages resample: different draws
        a, b = twin_filters(replace(cfg, progressive_ess=0.0), rng)
    na, _ = a.update(Rz, tz, cov)
    nb, _ = b.update(Rz, tz, cov)
    assert nb == pytest.approx(na, rel=1e-9)
    np.testing.assert_allclose(b.logw.numpy(), a.logw, atol=1e-9)
    for x, y in zip(a.estimate(), b.estimate()):
        assert isinstance(y, np.ndarray)
        np.testing.assert_allclose(y, x, atol=1e-9)


class FixedUniforms:
    """The same uniforms for both engines (numpy Generator API)."""

    def __init__(self, u, like=None):
        self.u, self.like = u, like

    def random(self, size=None):
        x = self.u[0] if size is None else self.u[:size]
        return x if self.like is None else torch.as_tensor(x, dtype=torch.float64)


@pytest.mark.parametrize("name", ["systematic", "stratified", "multinomial", "residual"])
def test_resamplers_pick_the_same_particles(name, rng):
    w = rng.random(200) ** 4
    w /= w.sum()
    u = rng.random(200)
    ia = RESAMPLERS[name](w, 200, FixedUniforms(u))
    ib = RESAMPLERS[name](torch.as_tensor(w), 200, FixedUniforms(u, like=True))
    assert isinstance(ib, torch.Tensor)
    np.testing.assert_array_equal(np.sort(ib.numpy()), np.sort(ia))


def floor_run(floor_dir, cfg, seed):
    gt = read_npy(floor_dir / "groundtruth.npy")
    z = read_npy(floor_dir / "fused.npy")
    res = ParticleFilter(cfg, seed=seed).run(z, OracleMotion(gt, cfg.motion_noise_fraction))
    e = frame_errors(res.trajectory, gt)
    return res, e["translation"].mean(), e["rotation"].mean()


def test_torch_runs_are_seeded(floor_dir):
    cfg = preset("paper", engine="torch", dtype="float32")
    r1, *_ = floor_run(floor_dir, cfg, 3)
    r2, *_ = floor_run(floor_dir, cfg, 3)
    r3, *_ = floor_run(floor_dir, cfg, 4)
    np.testing.assert_array_equal(r1.trajectory.t, r2.trajectory.t)
    assert np.abs(r1.trajectory.t - r3.trajectory.t).max() > 1e-6
    assert r1.covs.shape == (len(r1.trajectory), 6, 6) and r1.covs.dtype == np.float64


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_torch_paper_preset_lands_in_the_papers_band(floor_dir, dtype):
    """The paper's 10 runs: mean translation 0.025-0.113 m, chordal 0.137-0.397 (per run); the
    mean over 10 seeded torch runs lies in that band, as the numpy engine's does."""
    cfg = preset("paper", engine="torch", dtype=dtype)
    errs = np.array([floor_run(floor_dir, cfg, s)[1:] for s in range(10)])
    t, r = errs.mean(0)
    assert 0.025 <= t <= 0.113 and 0.137 <= r <= 0.397


def test_bad_engine_settings():
    with pytest.raises(ConfigError, match="auto engine runs float64"):
        preset("paper", dtype="float32")
    with pytest.raises(ConfigError, match="numpy engine runs float64"):
        preset("paper", engine="numpy", dtype="float32")
    with pytest.raises(ConfigError, match="numpy engine"):
        preset("paper", engine="numpy", device="cuda")
    with pytest.raises(ConfigError, match="engine must be"):
        preset("paper", engine="jax")
    with pytest.raises(ConfigError, match="unknown torch device|only cpu and cuda"):
        preset("paper", engine="torch", device="tpu")
    with pytest.raises(ConfigError, match="dtype must be"):
        preset("paper", engine="torch", dtype="float16")
    with pytest.raises(ConfigError, match="rng is a numpy Generator"):
        ParticleFilter(preset("paper", engine="torch"), rng=np.random.default_rng(0))
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="no CUDA GPU"):
            preset("paper", engine="torch", device="cuda")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("name", ["paper", "default"])
def test_cuda_update_equals_numpy(name, rng):
    a, b = twin_filters(preset(name, n_particles=2000), rng, device="cuda")
    Rz, tz = G.se3_exp(rng.normal(scale=0.1, size=6))
    cov = np.diag([0.03] * 3 + [0.05] * 3) ** 2
    assert b.update(Rz, tz, cov)[0] == pytest.approx(a.update(Rz, tz, cov)[0], rel=1e-9)
    for x, y in zip(a.estimate(), b.estimate()):
        np.testing.assert_allclose(y, x, atol=1e-9)
    b.resample()
    assert b.R.device.type == "cuda" and b.logw.device.type == "cuda"
