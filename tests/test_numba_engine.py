"""The particle filter's numba engine: each fused kernel against the numpy function it replaces
(those are tested against gtsam), serial and parallel compilations, whole seeded runs against
the numpy engine's (the same random stream, so the same run to rounding), bad settings."""
from __future__ import annotations

import sys
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("numba")

from hybridloc.errors import ConfigError  # noqa: E402
from hybridloc.frontends.pf.engines import numba_kernels as K  # noqa: E402
from hybridloc.frontends.pf.engines import ops as O  # noqa: E402
from hybridloc.frontends.pf.filter import ParticleFilter, preset  # noqa: E402
from hybridloc.frontends.pf.likelihood import LIKELIHOODS, whitening  # noqa: E402
from hybridloc.frontends.pf.motion import (  # noqa: E402
    ConstantVelocityMotion,
    OracleMotion,
    apply_body_motion,
    apply_paper_motion,
)
from hybridloc.frontends.pf.resampling import systematic  # noqa: E402
from hybridloc.frontends.pf.weights import Weights  # noqa: E402
from hybridloc.io.trajectory import read_npy  # noqa: E402
from hybridloc.lie import geometry as G  # noqa: E402
from hybridloc.lie import means  # noqa: E402

# below and above the parallel threshold: both compilations of every kernel run
COUNTS = [600, K.PARALLEL_MIN + 600]


def hard_poses(rng, n):
    """Rotation angles near 0, generic and within 1e-5 of pi; random translations."""
    k = n // 3
    ang = np.concatenate([rng.uniform(0, 1e-6, k), rng.uniform(0, np.pi, n - 2 * k),
                          np.pi - rng.uniform(1e-7, 1e-5, k)])
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    xi = np.concatenate([axis * ang[:, None], rng.normal(size=(n, 3))], 1)
    R, t = G.se3_exp(xi)
    return np.ascontiguousarray(R), t, xi


def test_lane_transcendentals_are_within_two_ulp_of_numpy(rng):
    """The branch-free atan2, sin and cos that let the kernels' loops vectorize, against numpy's
    (libm's) on angles and ratios over many orders of magnitude and at the octant edges."""
    from numba import njit

    @njit
    def run(s, c, x, at, sn, cs):
        for i in range(len(s)):
            at[i] = K._atan2_pos(s[i], c[i])
            sn[i], cs[i] = K._sincos(x[i])

    n = 200_000
    s = np.abs(rng.normal(size=n)) * np.exp(rng.uniform(-30, 5, n))
    c = rng.normal(size=n) * np.exp(rng.uniform(-30, 5, n))
    edges = np.array([0.0, 1.0, 0.0, 0.0, 1.0, 1.0, 0.66, 1.0, 1e-300])
    s[:9], c[:9] = edges, np.array([1.0, 0.0, -1.0, 0.0, 1.0, -1.0, 1.0, 0.66, -1.0])
    x = np.concatenate([rng.uniform(-60, 60, n // 2), rng.normal(scale=1e-3, size=n // 2)])
    x[:8] = np.arange(8) * np.pi / 4                       # the octant boundaries
    at, sn, cs = np.empty(n), np.empty(n), np.empty(n)
    run(s, c, x, at, sn, cs)
    ref = np.arctan2(s, c)
    assert (np.abs(at - ref) <= 2 * np.spacing(np.abs(ref))).all()
    # an absolute bound: near a zero of sin or cos the reduction's own rounding is the limit
    np.testing.assert_allclose(sn, np.sin(x), rtol=4.5e-16, atol=2.3e-16)
    np.testing.assert_allclose(cs, np.cos(x), rtol=4.5e-16, atol=2.3e-16)


def test_pcg64_lanes_draw_numpys_raw_stream():
    """The lanes' PCG64 draws are numpy's ``random_raw`` bit for bit, at counts around the
    lane and chunk boundaries, and leave the generator where numpy leaves it, a buffered 32-bit
    half included."""
    for seed in range(6):
        for n in (K.PARALLEL_MIN, K.PARALLEL_MIN + 1, 5 * K.PCG_LANES * K.PCG_CHUNKS + 3,
                  100_003):
            ours, theirs = np.random.default_rng(seed), np.random.default_rng(seed)
            for g in (ours, theirs):
                g.integers(0, 1000, size=seed % 2, dtype=np.int32)   # a buffered half or not
            np.testing.assert_array_equal(K.raw_draws(ours.bit_generator, n),
                                          theirs.bit_generator.random_raw(n))
            assert ours.bit_generator.state == theirs.bit_generator.state
            assert ours.integers(0, 1000, dtype=np.int32) == theirs.integers(0, 1000,
                                                                             dtype=np.int32)
    other = np.random.Generator(np.random.Philox(3))       # not PCG64: numpy's own draws
    np.testing.assert_array_equal(K.raw_draws(other.bit_generator, 5000),
                                  np.random.Generator(np.random.Philox(3)).bit_generator
                                  .random_raw(5000))


def test_ziggurat_draws_numpys_normals_and_no_more():
    """The bulk ziggurat gives numpy's standard normals bit for bit, over sizes whose last
    draw is often rejected (the wedge and tail tests then need draws it has not fetched), and
    leaves the generator where numpy leaves it. Its blocks are walked in parallel and
    stitched; the seeds below include blocks that the true walk enters past their first
    draw (the stitch walks those again), counted here so that the case is known to run."""
    entered_late = 0
    for seed in range(12):
        raw = np.random.default_rng(seed).bit_generator.random_raw(K.RAW_CHUNK)
        nb = -(-len(raw) // K.ZBLOCK)
        xa, cnt, end = np.empty(len(raw)), np.empty(nb, np.int64), np.empty(nb, np.int64)
        K.ziggurat_blocks(raw, xa, cnt, end)
        entered_late += int(np.sum(end[:-1] != K.ZBLOCK * np.arange(1, nb)))
        out = np.empty(len(raw))
        p, q = K._ziggurat(raw, out, 0)
        theirs = np.random.default_rng(seed)
        np.testing.assert_array_equal(out[:q], theirs.standard_normal(q))
        used = np.random.default_rng(seed).bit_generator.advance(p)   # p draws, numpy's too
        assert theirs.bit_generator.state["state"] == used.state["state"]
    assert entered_late > 0
    for seed in range(12):
        ours, theirs = np.random.default_rng(seed), np.random.default_rng(seed)
        for size in (1, 1, 2, 3, 5, 17, 1000, 300_000):
            out = np.empty(size)
            K.standard_normal_fill(ours, out)
            np.testing.assert_array_equal(out, theirs.standard_normal(size))
        assert ours.bit_generator.state == theirs.bit_generator.state
    # one normal at a time: about one call in fifty has its draw rejected and fetches more
    ours, theirs = np.random.default_rng(99), np.random.default_rng(99)
    one = np.empty(1)
    for _ in range(2000):
        K.standard_normal_fill(ours, one)
        assert one[0] == theirs.standard_normal()
    assert ours.bit_generator.state == theirs.bit_generator.state


@pytest.mark.parametrize("n", COUNTS)
def test_geometry_kernels_equal_numpy(n, rng):
    R, t, xi = hard_poses(rng, n)
    ops = O.ops_for("numba")
    np.testing.assert_allclose(ops.so3_log(R), G.so3_log(R), atol=1e-12)
    out = np.empty((n, 6))
    K.se3_log_rows_k(n, R, t, out)
    # V^-1 grows like 1/(pi - theta) near pi: compare through Exp there
    Rb, tb = G.se3_exp(out)
    np.testing.assert_allclose(Rb, R, atol=1e-12)
    np.testing.assert_allclose(tb, t, atol=1e-9)
    np.testing.assert_allclose(out[: 2 * n // 3], G.se3_log(R, t)[: 2 * n // 3], atol=1e-11)
    Rr, tr = ops.retract(R, t, xi[::-1].copy())
    Rn, tn = G.retract(R, t, xi[::-1])
    np.testing.assert_allclose(Rr, Rn, atol=1e-12)
    np.testing.assert_allclose(tr, tn, atol=1e-11)
    generic = slice(n // 3, 2 * n // 3)
    np.testing.assert_allclose(ops.local_coordinates(R[5], t[5], R, t)[generic],
                               G.local_coordinates(R[5], t[5], R, t)[generic], atol=1e-11)
    Rz, tz = G.se3_exp(rng.normal(scale=0.3, size=6))
    cov = np.diag(rng.uniform(0.01, 0.1, 6) ** 2)
    e, m2 = ops.residual_m2(R, t, Rz, tz, cov)
    e_ref = G.local_coordinates(R, t, Rz, tz)
    np.testing.assert_allclose(e[generic], e_ref[generic], atol=1e-11)
    Rz_back, tz_back = G.retract(R, t, e)               # near pi: the residual still lands on z
    np.testing.assert_allclose(Rz_back, np.broadcast_to(Rz, Rz_back.shape), atol=1e-10)
    np.testing.assert_allclose(tz_back, np.broadcast_to(tz, tz_back.shape), atol=1e-8)
    np.testing.assert_allclose(m2[generic], ((e_ref @ whitening(cov).T) ** 2).sum(1)[generic],
                               rtol=1e-10)


@pytest.mark.parametrize("name", ["paper-twist", "relative", "student-t"])
@pytest.mark.parametrize("n", COUNTS)
def test_likelihood_kernels_equal_numpy(name, n, rng):
    R, t, _ = hard_poses(rng, 3 * n)
    R, t = R[n: 2 * n].copy(), t[n: 2 * n].copy()     # n generic angles: both compilations
    Rz, tz = G.se3_exp(rng.normal(scale=0.3, size=6))
    A = rng.normal(size=(6, 6))
    cov = A @ A.T / 6 + 0.1 * np.eye(6)                    # a full covariance
    ll, rv = O.ops_for("numba").likelihood(name, R, t, Rz, tz, cov, 3.0)
    ref = LIKELIHOODS[name](R, t, Rz, tz, cov, dof=3.0)
    np.testing.assert_allclose(ll, ref, rtol=1e-10, atol=1e-12)
    if name == "paper-twist":
        np.testing.assert_allclose(rv, G.so3_log(R), atol=1e-12)
    else:
        assert rv is None


@pytest.mark.parametrize("n", COUNTS)
def test_moment_kernels_equal_numpy(n, rng):
    R, t, _ = hard_poses(rng, n)
    w = rng.random(n) ** 3
    w /= w.sum()
    ops = O.ops_for("numba")
    for weights in (None, w):
        pm, pc = ops.paper_mean_cov(R, t, weights)
        pm_ref, pc_ref = means.paper_mean_cov(R, t, weights)
        np.testing.assert_allclose(pm, pm_ref, atol=1e-12)
        np.testing.assert_allclose(pc, pc_ref, atol=1e-11)
    # a cloud around a pose, as the filter's: Karcher mean and chart covariance
    Rc, tc = G.retract(R[7], t[7], rng.normal(scale=0.2, size=(n, 6)))
    Rc = np.ascontiguousarray(Rc)
    # converged (tol), stopped by the iteration cap (1, 2), and no iteration at all
    for iterations in (10, 2, 1, 0):
        for last in (False, True):
            kw = {"iterations": iterations, "tol": 1e-10, "last_pass_cov": last}
            for a, b in zip(ops.karcher_mean(Rc, tc, w, **kw), means.karcher_mean(Rc, tc, w, **kw)):
                np.testing.assert_allclose(a, b, atol=1e-12)
    # the covariance of the pass that gave the last step: the same mean, the covariance within
    # O(|step|) relative of the one about the returned mean (a step below tol)
    for tol in (1e-10, 1e-4):
        for mean in (ops.karcher_mean, means.karcher_mean):
            Ra, ta, Pa = mean(Rc, tc, w, tol=tol)
            Rb, tb, Pb = mean(Rc, tc, w, tol=tol, last_pass_cov=True)
            np.testing.assert_array_equal(Ra, Rb)
            np.testing.assert_array_equal(ta, tb)
            assert np.abs(Pa - Pb).max() <= 10 * tol * np.abs(Pa).max()
            if tol == 1e-4:
                assert np.abs(Pa - Pb).max() > 0       # it did take the earlier pass's
    np.testing.assert_allclose(ops.sample_cov_in_chart(R[3], t[3], Rc, tc, w),
                               means.sample_cov_in_chart(R[3], t[3], Rc, tc, w), atol=1e-12)
    Rp, tp = ops.paper_mean_pose(pm)
    Rp_ref, tp_ref = means.paper_mean_pose(pm)
    np.testing.assert_allclose(Rp, Rp_ref, atol=1e-14)
    np.testing.assert_array_equal(tp, tp_ref)


@pytest.mark.parametrize("n", COUNTS)
def test_motion_and_resampling_kernels_draw_numpys_numbers(n, rng):
    """The same generator state gives the same particles and indices as the numpy code."""
    R, t, _ = hard_poses(rng, n)
    ops = O.ops_for("numba")
    C = np.array([0.02, -0.01, 0.03, 0.05, -0.02, 0.1])
    for reading in ("std", "variance"):
        a = ops.apply_paper_motion(R, t, C, np.random.default_rng(5), 0.05, reading)
        b = apply_paper_motion(R, t, C, np.random.default_rng(5), 0.05, reading)
        np.testing.assert_allclose(a[0], b[0], atol=1e-14)
        np.testing.assert_allclose(a[1], b[1], atol=1e-14)
    UR, Ut = G.se3_exp(rng.normal(scale=0.1, size=6))
    A = rng.normal(size=(6, 6))
    cov = A @ A.T * 1e-3 + 1e-4 * np.eye(6)
    a = ops.apply_body_motion(R, t, UR, Ut, cov, np.random.default_rng(6))
    b = apply_body_motion(R, t, UR, Ut, cov, np.random.default_rng(6))
    np.testing.assert_allclose(a[0], b[0], atol=1e-13)
    np.testing.assert_allclose(a[1], b[1], atol=1e-12)
    g1, g2 = np.random.default_rng(7), np.random.default_rng(7)
    np.testing.assert_array_equal(ops.normal(g1, (n, 6)), g2.normal(size=(n, 6)))
    assert g1.random() == g2.random()                     # the state advanced alike
    w = rng.random(n) ** 8
    w /= w.sum()
    resample = ops.resampler("systematic")
    np.testing.assert_array_equal(resample(w, n, np.random.default_rng(8)),
                                  systematic(w, n, np.random.default_rng(8)))


@pytest.mark.parametrize("n", COUNTS)
def test_resampling_with_roughening_draws_numpys_particles(n, rng):
    """The copy and the jitter in one pass, their spread over each picked particle once: the
    numpy engine's particles (gathered, then roughened) from the same generator state, for
    sorted indices (systematic) and shuffled ones (repeats apart), and the state after."""
    R0, t0 = G.se3_exp(rng.normal(scale=0.5, size=6))
    R, t = G.retract(R0, t0, rng.normal(scale=[0.05] * 3 + [0.2] * 3, size=(n, 6)))
    R, t = np.ascontiguousarray(R), np.ascontiguousarray(t)
    ops = O.ops_for("numba")
    w = rng.random(n) ** 8
    idx = systematic(w / w.sum(), n, np.random.default_rng(3))
    assert len(np.unique(idx)) < 0.8 * n                    # repeats to leave out
    for order in (idx, rng.permutation(idx)):
        g1, g2 = np.random.default_rng(9), np.random.default_rng(9)
        Ra, ta = ops.take_roughened(R, t, order, 0.1, g1)
        Rb, tb = O.ArrayOps.take_roughened(R, t, order, 0.1, g2)
        np.testing.assert_allclose(Ra, Rb, atol=1e-13)
        np.testing.assert_allclose(ta, tb, atol=1e-13)
        assert g1.random() == g2.random()
        xi = G.local_coordinates(R[order[0]], t[order[0]], R[order], t[order])
        moved = G.local_coordinates(R[order[0]], t[order[0]], Ra, ta) - xi
        spread = xi.max(0) - xi.min(0)
        assert (0 < np.abs(moved).max(0)).all()                  # jittered on every axis,
        assert (np.abs(moved).max(0) < 0.5 * spread).all()       # by a fraction of the spread


@pytest.mark.parametrize("nw,n", [(1, 1), (1, 7), (3, 40), (40, 3), (5000, 5000), (20000, 7000)])
def test_systematic_indices_equal_numpy(nw, n, rng):
    """Systematic resampling's indices, the outputs in parallel chunks: numpy's for any
    number of weights and outputs, peaked weights and zero ones included."""
    w = rng.random(nw) ** 12
    w[::5] = 0.0
    w = w / w.sum() if w.sum() > 0 else np.full(nw, 1.0 / nw)
    out = np.empty(n, dtype=np.int64)
    for r in (0.0, 0.37, 1 - 1e-12):
        K.systematic_indices(w, r, out)
        c = np.cumsum(w)
        c[-1] = 1.0
        ref = np.minimum(np.searchsorted(c, (r + np.arange(n)) / n, side="right"), nw - 1)
        np.testing.assert_array_equal(out, ref)


def assert_weights_equal(a, b):
    """Two weight sets equal to rounding: the same dead (-inf) particles, log-weights within
    1e-12 relative, normalized weights within 1e-15 of their sum, the same n_eff."""
    np.testing.assert_array_equal(np.isfinite(b.log), np.isfinite(a.log))
    live = np.isfinite(a.log)
    np.testing.assert_allclose(b.log[live], a.log[live], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b.w, a.w, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(b.w == 0, a.w == 0)
    assert b.n_eff == pytest.approx(a.n_eff, rel=1e-12)


@pytest.mark.parametrize("n", COUNTS)
@pytest.mark.parametrize("spread", [0.1, 30.0, 300.0])
def test_weight_kernels_equal_numpy(n, spread, rng):
    """The fused reweighting against :class:`Weights`' numpy formulas, from mild to weights
    that underflow in the linear product, in its quotient and in log-sum-exp alike."""
    log = rng.normal(scale=spread, size=n)
    log[::7] = -np.inf                               # particles already dead stay dead
    log -= np.log(np.exp(log - log.max()).sum()) + log.max()
    ll = -rng.uniform(0, 3 * spread, n)
    A, B = Weights(log), O.NumbaWeights(log)
    assert_weights_equal(A, B)
    for beta in (1.0, 0.25):
        assert_weights_equal(A.times(ll, beta), B.times(ll, beta))
        assert B.ess_of(ll, beta) == pytest.approx(A.ess_of(ll, beta), rel=1e-12)
    a, b = A.times_linear(ll), B.times_linear(ll)
    assert_weights_equal(a, b)
    assert isinstance(b, O.NumbaWeights) and isinstance(b.times(ll), O.NumbaWeights)
    assert A.times_linear(np.full(n, -2000.0)) is None        # every weight underflows
    assert B.times_linear(np.full(n, -2000.0)) is None
    ll[3] = 800.0                                    # exp(ll) overflows: numpy's sum is inf
    with np.errstate(over="ignore", invalid="ignore"):
        assert A.times_linear(ll) is None and B.times_linear(ll) is None


def floor_run(floor_dir, cfg, seed, motion="oracle"):
    gt = read_npy(floor_dir / "groundtruth.npy")
    z = read_npy(floor_dir / "fused.npy")
    src = OracleMotion(gt, cfg.motion_noise_fraction) if motion == "oracle" else \
        ConstantVelocityMotion(np.diag([0.05 ** 2] * 3 + [0.03 ** 2] * 3), window=5)
    return ParticleFilter(cfg, seed=seed, report_updates=True).run(z, src)


@pytest.mark.parametrize("name,extra,motion", [
    ("paper", {}, "oracle"),
    ("paper", {"n_particles": K.PARALLEL_MIN + 100, "weighted_mean": True}, "oracle"),
    ("default", {}, "oracle"),
    ("default", {"resampler": "stratified", "augmented_mcl": True, "recover_after": 3},
     "constant-velocity"),
    ("cnn", {"n_particles": 2000}, "constant-velocity"),
])
def test_seeded_runs_equal_the_numpy_engine(floor_dir, name, extra, motion):
    a = floor_run(floor_dir, preset(name, engine="numpy", **extra), 11, motion)
    b = floor_run(floor_dir, preset(name, engine="numba", **extra), 11, motion)
    np.testing.assert_allclose(b.trajectory.t, a.trajectory.t, atol=1e-9)
    np.testing.assert_allclose(b.trajectory.R, a.trajectory.R, atol=1e-9)
    np.testing.assert_allclose(b.covs, a.covs, atol=1e-9)
    np.testing.assert_allclose(b.paper_covs, a.paper_covs, atol=1e-9)
    np.testing.assert_allclose(b.n_eff, a.n_eff, rtol=1e-9)
    np.testing.assert_array_equal(b.resampled, a.resampled)
    assert b.events() == a.events()
    Ra, ca = a.update_priors()
    Rb, cb = b.update_priors()
    np.testing.assert_allclose(Rb.t, Ra.t, atol=1e-8)
    np.testing.assert_allclose(cb, ca, rtol=1e-6, atol=1e-12)


def test_bad_numba_settings(monkeypatch):
    with pytest.raises(ConfigError, match="numba engine runs float64"):
        preset("paper", engine="numba", dtype="float32")
    with pytest.raises(ConfigError, match="numba engine"):
        preset("paper", engine="numba", device="cuda")
    monkeypatch.setattr(O, "_NUMBA", None)
    # numba missing
    monkeypatch.setitem(sys.modules, "hybridloc.frontends.pf.engines.numba_kernels", None)
    with pytest.raises(ConfigError, match=r"needs numba: pip install 'hybridloc\[fast\]'"):
        preset("paper", engine="numba")
    lazy = replace(preset("paper"), engine="numba")          # no check until the filter is made
    with pytest.raises(ConfigError, match="needs numba"):
        ParticleFilter(lazy)


def test_auto_engine_is_numba_where_installed(monkeypatch, floor_dir):
    """``auto`` (the default) runs numba here, so a default filter gives the numpy engine's
    numbers; without numba it is numpy."""
    assert preset("paper").engine == "auto"
    assert O.resolve_engine("auto") == "numba" and O.resolve_engine("torch") == "torch"
    pf = ParticleFilter(preset("default"))
    assert pf.config.engine == "numba" and isinstance(pf.ops, O.NumbaOps)
    a = floor_run(floor_dir, preset("default", engine="numpy"), 3, "oracle")
    b = floor_run(floor_dir, preset("default"), 3, "oracle")
    np.testing.assert_allclose(b.trajectory.t, a.trajectory.t, atol=1e-9)
    monkeypatch.setattr(O.importlib.util, "find_spec", lambda name: None)
    assert O.resolve_engine("auto") == "numpy"
    assert ParticleFilter(preset("default")).config.engine == "numpy"


def test_kernel_compilation_is_announced_and_cached(monkeypatch, caplog):
    """A warm-up that takes longer than a second is announced before it ends and its count
    reported after; the kernels' second warm-up in a process compiles nothing (and numba keeps
    the machine code on disk: ``cache=True``)."""
    import logging
    import time as _time

    ops = O.ops_for("numba")
    seconds, compiled, loaded = K.warm_up()
    assert compiled == 0 and loaded == len(K._dispatchers())
    assert all(d.stats.cache_path for d in K._dispatchers())
    monkeypatch.setattr(ops.k, "warm_up", lambda: (_time.sleep(1.3), (1.3, 3, 23))[1])
    with caplog.at_level(logging.INFO, logger="hybridloc"):
        ops.warm_up()
    text = caplog.text
    assert "compiling its kernels" in text and "compiled 3 kernels in 1.3 s" in text
    assert text.index("compiling its kernels") < text.index("compiled 3 kernels")
    caplog.clear()
    monkeypatch.setattr(ops.k, "warm_up", lambda: (0.2, 0, 26))
    with caplog.at_level(logging.INFO, logger="hybridloc"):
        ops.warm_up()
    assert caplog.text == ""
