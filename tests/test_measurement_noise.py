"""Measurement priors: the error model of a relocalizer stream (size, coupling, correlation
length) measured against its motion chain, and the consistency it gives the graph.

References: the integrated autocorrelation time of an AR(1) sequence, ``(1 + rho) / (1 - rho)``
(closed form); the covariance the errors were drawn with; NEES against chi-square 6."""
from __future__ import annotations

import numpy as np
import pytest

from hybridloc.backends.factors import GraphInput
from hybridloc.backends.isam2 import ISAM2Config, SlidingWindowISAM2
from hybridloc.backends.measurement_noise import (
    MeasurementPriors,
    estimate_measurement_noise,
    integrated_autocorrelation,
    robust_covariance,
    segment_mean_share,
)
from hybridloc.errors import ConfigError, InputError
from hybridloc.evaluation.consistency import nees
from hybridloc.frontends.pf.motion import OracleMotion
from hybridloc.io.trajectory import Trajectory
from hybridloc.lie.geometry import retract
from hybridloc.simulation.poses import ar1_errors, handheld_path

#: The error covariance of the synthetic relocalizer (gtsam chart [rotation, translation]):
#: 10 mrad and 20 mm, rotation about x coupled with translation along y (0.8), as a camera's
#: pose error is when it turns about a point in the scene.
SD = np.array([0.01, 0.01, 0.01, 0.02, 0.02, 0.02])
CORR = np.eye(6)
CORR[0, 4] = CORR[4, 0] = 0.8
SIGMA = CORR * np.outer(SD, SD)


def ar1(n: int, rho: float, cov: np.ndarray, seed: int) -> np.ndarray:
    """A stationary 6-D AR(1) sequence with covariance ``cov`` and lag-1 correlation rho."""
    return ar1_errors(n, rho, cov, np.random.default_rng(seed))


def relocalizer_stream(n: int, rho: float, seed: int = 0, gross: int = 0):
    """Ground truth, measurements ``x_k Exp(e_k)`` with AR(1) errors (``gross`` frames 1 m /
    1 rad off instead) and the exact oracle chain."""
    gt = handheld_path(n, hz=30.0, seed=seed)
    e = ar1(n, rho, SIGMA, seed + 1)
    if gross:
        idx = np.random.default_rng(seed + 2).choice(n, gross, replace=False)
        e[idx] = 1.0
    R, t = retract(gt.R, gt.t, e)
    meas = Trajectory(gt.timestamps, R, t)
    oracle = OracleMotion(gt, factor_std=3e-5)
    return gt, meas, [oracle.motion(k) for k in range(n)]


@pytest.mark.parametrize("rho", [0.0, 0.8, 0.95])
def test_integrated_autocorrelation_of_ar1_is_its_closed_form(rho):
    u = ar1(20000, rho, np.eye(6), seed=3)
    tau, _ = integrated_autocorrelation(u, np.zeros(len(u), int), np.ones(len(u), bool))
    assert tau == pytest.approx((1 + rho) / (1 - rho), rel=0.15)


def test_autocorrelation_does_not_pair_frames_of_two_segments():
    # two halves, each constant: within a segment every pair correlates fully, across none
    u = np.repeat(np.array([[1.0] * 6, [-1.0] * 6]), 200, axis=0)
    seg = np.repeat([0, 1], 200)
    tau_seg, _ = integrated_autocorrelation(u, seg, np.ones(400, bool), max_lag=50)
    assert tau_seg == pytest.approx(1 + 2 * 50, rel=1e-9)      # all 50 lags at rho = 1
    tau_one, _ = integrated_autocorrelation(u, np.zeros(400, int), np.ones(400, bool),
                                            max_lag=50)
    assert tau_one < tau_seg                                    # the sign change is counted


def test_segment_mean_share_of_a_bias_per_segment_is_its_variance_share():
    # white noise of unit variance per axis plus one constant bias per segment of variance b:
    # the means hold b / (1 + b) of the variance (to the sampling of 40 biases), and with them
    # taken out the rest is white (tau 1); with them in, tau is about 1 + b N / (1 + b)
    rng = np.random.default_rng(7)
    n_seg, length, b = 40, 500, 0.25
    seg = np.repeat(np.arange(n_seg), length)
    bias = rng.normal(scale=np.sqrt(b), size=(n_seg, 6))
    x = rng.normal(size=(n_seg * length, 6)) + bias[seg]
    tau, share = segment_mean_share(x, seg)
    sampled = float(np.mean(bias ** 2))                # the biases' own variance as drawn
    assert share == pytest.approx(sampled / (1 + sampled), abs=0.01)
    assert tau == pytest.approx(1.0, abs=0.15)
    tau_in, _ = integrated_autocorrelation(x / np.sqrt(1 + sampled), seg,
                                           np.ones(len(x), bool), max_lag=length - 1)
    assert tau_in > 10 * tau                          # the bias is most of the correlation


def test_robust_covariance_ignores_gross_rows():
    rng = np.random.default_rng(4)
    x = rng.multivariate_normal(np.zeros(6), SIGMA, size=5000)
    x[:250] = rng.normal(scale=1.0, size=(250, 6))              # 5% gross rows, 50x larger
    C, ok = robust_covariance(x)
    assert not ok[:250].any() and ok[250:].mean() > 0.99
    assert np.abs(C - SIGMA).max() < 0.1 * np.abs(SIGMA).max()


def test_estimate_recovers_the_error_model_without_ground_truth():
    rho = 0.8
    gt, meas, motions = relocalizer_stream(4000, rho, gross=40)
    base = np.tile(np.diag([0.03 ** 2] * 6), (len(gt), 1, 1))
    est = estimate_measurement_noise(meas, np.ones(len(gt), bool), base, motions)
    S = 0.03 ** 2 * est.priors.calibration                      # L W L^T with L = 0.03 I
    assert np.abs(S - SIGMA).max() < 0.15 * np.abs(SIGMA).max()
    assert S[0, 4] / np.sqrt(S[0, 0] * S[4, 4]) == pytest.approx(0.8, abs=0.08)
    assert est.priors.inflation == pytest.approx((1 + rho) / (1 - rho), rel=0.3)
    assert est.n_frames <= len(gt) - 40                          # the gross frames left out


def test_inflated_priors_make_the_causal_graph_consistent():
    """With the measured model the causal stream's ANEES lies inside 3-12 (6 is consistent);
    the same priors taken as independent (inflation 1) are over-confident by about tau."""
    gt, meas, motions = relocalizer_stream(2500, 0.8, seed=5)
    base = np.tile(np.diag([0.03 ** 2] * 6), (len(gt), 1, 1))
    model = estimate_measurement_noise(meas, np.ones(len(gt), bool), base, motions).priors
    anees = {}
    for name, m in (("measured", model), ("white", MeasurementPriors(model.calibration, 1.0))):
        g = GraphInput(meas, np.array([m.cov(b) for b in base]), motions)
        s = SlidingWindowISAM2(ISAM2Config(lag_frames=10, robust="huber")).run(g).streams[
            "isam2_causal"]
        anees[name] = float(np.mean(nees(s.trajectory, gt, s.covs)))
    assert 3.0 <= anees["measured"] <= 12.0
    assert anees["white"] > 3 * anees["measured"]


def test_prior_covariance_is_the_scaled_calibration_in_the_frame_metric():
    rng = np.random.default_rng(6)
    A = rng.normal(size=(6, 6))
    W = A @ A.T + 6 * np.eye(6)
    B = np.diag(rng.uniform(0.01, 0.1, 6) ** 2)
    m = MeasurementPriors(W, 7.0)
    L = np.linalg.cholesky(B)
    assert np.allclose(m.cov(B), 7.0 * L @ W @ L.T)
    assert np.allclose(MeasurementPriors.from_config(None, 2.0).cov(B), 2.0 * B)


@pytest.mark.parametrize("cal, inflation, match", [
    (-np.eye(6), 1.0, "positive definite"),
    (np.eye(6), 0.5, "prior_inflation"),
    (np.triu(np.ones((6, 6))), 1.0, "symmetric"),
])
def test_bad_error_models_are_refused(cal, inflation, match):
    with pytest.raises(ConfigError, match=match):
        MeasurementPriors(cal, inflation)


def test_too_short_a_stream_is_refused():
    gt, meas, motions = relocalizer_stream(20, 0.5)
    with pytest.raises(InputError, match="at least 30 measured frames"):
        estimate_measurement_noise(meas, np.ones(20, bool),
                                   np.tile(np.eye(6), (20, 1, 1)), motions)


def test_the_gate_is_the_chi_square_quantile_asked_for():
    """prior_gate is a quantile of chi-square with 6 dof: 0.95 is 12.592 (the closed form
    2 P(3, x/2) = 0.95), the default 0.999 the filter's named constant, 1 gates nothing; the
    configuration refuses values outside [0.5, 1]."""
    from scipy.special import gammainc

    from hybridloc.app.config import BackendConfig, RunConfig, check
    from hybridloc.defaults import CHI2_6DOF_999
    g95 = MeasurementPriors.from_config(None, 1.0, 0.95).gate
    assert gammainc(3, g95 / 2) == pytest.approx(0.95, abs=1e-12)
    assert MeasurementPriors.from_config(None, 1.0).gate == CHI2_6DOF_999
    assert MeasurementPriors.from_config(None, 1.0, 1.0).gate == np.inf
    with pytest.raises(ConfigError, match="prior_gate"):
        check(RunConfig(backend=BackendConfig(prior_gate=1.5)))


@pytest.mark.parametrize("value", [-1, 2.5, True, "some", None])
def test_a_bad_consensus_window_is_refused(value, tmp_path):
    """prior_consensus is "all" (every earlier measurement votes, the default), 0 or a number
    of frames; anything else is refused by the configuration, naming the field, and a window
    given in a config file is the one the run's priors use."""
    from hybridloc.app import config as config_mod
    from hybridloc.app.config import BackendConfig, RunConfig, check, resolve_backend
    from hybridloc.app.registry import prior_model
    with pytest.raises(ConfigError, match="prior_consensus"):
        check(RunConfig(backend=BackendConfig(prior_consensus=value)))
    assert prior_model(resolve_backend(BackendConfig(), "oracle")).consensus is None
    p = tmp_path / "c.toml"
    p.write_text('[input]\nfused = "x.npy"\n[backend]\nprior_consensus = 12\n')
    assert prior_model(config_mod.resolve(config_mod.load(p)).backend).consensus == 12


def test_consensus_votes_are_the_agreements_under_the_summed_covariances(rng):
    """Each vote is one squared Mahalanobis distance under the two covariances' sum, computed
    here from the definition: six measurements near the truth, three near a pose 0.3 m off."""
    from hybridloc.backends.measurement_noise import consensus_votes
    from hybridloc.lie.geometry import local_coordinates, se3_exp
    C = np.diag([1e-4] * 3 + [1e-4] * 3)
    R0, t0 = se3_exp(np.array([0.1, -0.2, 0.3, 1.0, 2.0, 0.5]))
    Rw, tw = retract(R0, t0, np.array([0.0, 0.0, 0.0, 0.3, 0.0, 0.0]))
    others = [(*retract(R0, t0, rng.normal(scale=0.005, size=6)), C) for _ in range(6)] + \
             [(*retract(Rw, tw, rng.normal(scale=0.005, size=6)), C) for _ in range(3)]
    z, est = (R0, t0, C), (Rw, tw, 4 * C)

    def by_definition(a):
        return sum(float(d @ np.linalg.solve(a[2] + o[2], d)) <= 22.458
                   for o in others for d in [local_coordinates(a[0], a[1], o[0], o[1])])

    stacked = tuple(np.array([o[i] for o in others]) for i in range(3))
    assert consensus_votes(z, est, stacked, 22.458) == (by_definition(z), by_definition(est))
    assert consensus_votes(z, est, stacked, 22.458) == (6, 3)
    empty = (np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 6, 6)))
    assert consensus_votes(z, est, empty, 22.458) == (0, 0)


def burst_stream(n: int, burst: int, seed: int):
    """A relocalizer stream (``relocalizer_stream`` with rho 0.8) whose first ``burst``
    measurements are 0.4 m off, consistent among themselves as a relocalizer's wrong burst is:
    ground truth, the measurement stream and W, the errors whitened by its covariance."""
    from hybridloc.io.streams import MeasurementStream
    gt, meas, _ = relocalizer_stream(n, 0.8, seed=seed)
    R, t = retract(meas.R[:burst], meas.t[:burst], np.tile([0, 0, 0, 0.4, 0.0, 0.0], (burst, 1)))
    meas.R[:burst], meas.t[:burst] = R, t
    base = np.tile(np.diag([0.01 ** 2] * 3 + [0.02 ** 2] * 3), (n, 1, 1))
    Li = np.diag(1 / np.sqrt(np.diag(base[0])))
    W = Li @ SIGMA @ Li
    return gt, MeasurementStream(meas, np.ones(n, bool), base, gt), 0.5 * (W + W.T)


def test_consensus_lets_in_what_a_filter_settled_on_a_wrong_start_gates_out():
    """A sequence that starts with 15 measurements 0.4 m off (consistent among themselves, as
    a relocalizer's wrong burst is), then right ones: the filter settles on the burst and the
    gate keeps the right measurements out; with a consensus window of 10 frames the recent
    measurements outvote the filter within a window of the burst's end, with every earlier
    measurement voting (the default) once the right ones outnumber the burst, and either way
    the causal stream after the burst is nearer the ground truth."""
    from hybridloc.app.pipeline import run_pipeline
    from hybridloc.frontends.pf.filter import ParticleFilterFrontend, preset
    burst = 15
    gt, stream, W = burst_stream(200, burst, seed=7)
    n = len(gt)
    oracle = OracleMotion(gt, factor_std=3e-5)
    results = {}
    for window in (0, 10, None):
        model = MeasurementPriors(W, 5.0, consensus=window)
        r = run_pipeline(stream, oracle, ParticleFilterFrontend(preset("default",
                                                                       n_particles=500)),
                         [SlidingWindowISAM2(ISAM2Config(lag_frames=10, robust="huber"))],
                         seed=0, priors="measurement", prior_model=model)
        ev = r.events.get("priors", {})
        after = np.arange(burst, n)
        err = np.linalg.norm(r.streams["isam2_causal"].trajectory.t[after] - gt.t[after], axis=1)
        gated = [j for j in after if ev.get(j) and ev[j][0].kind.value == "prior-gated"]
        let_in = [j for j in after if ev.get(j) and ev[j][0].kind.value == "prior-consensus"]
        results[window] = (len(gated), let_in, float(err.mean()))
    gated0, let0, err0 = results[0]
    gated10, let10, err10 = results[10]
    gated_all, let_all, err_all = results[None]
    assert gated0 >= 20 and not let0             # the filter holds to the burst a while
    assert let10 and let10[0] <= burst + 10      # outvoted within a window of the burst's end
    assert gated10 < gated0 / 2
    assert err10 < err0
    # every earlier measurement votes: the burst's 15 are outvoted once 16 right ones agree
    assert let_all and burst + 10 <= let_all[0] <= burst + 20
    assert gated_all < gated0 / 2 and err_all < err0


def test_readmission_lets_in_the_gated_measurements_the_consensus_agrees_with():
    """The burst of the test above with every earlier measurement voting: when the consensus
    lets a right measurement in, the right ones the filter gated before it are let in too,
    each as its own frame's prior, where the smoother's 10-frame window still holds the frame:
    exactly the gated frames of that window (they all agree), none older. The offline graph
    input takes them as well, and the causal stream leaves the burst sooner (the burst's own
    priors, marginalized by then, stay)."""
    from hybridloc.app.localizer import Localizer
    from hybridloc.app.pipeline import stream_frame
    from hybridloc.frontends.pf.filter import preset
    burst = 15
    gt, stream, W = burst_stream(120, burst, seed=7)
    n = len(gt)
    runs = {}
    for readmit in (False, True):
        loc = Localizer(preset("default", n_particles=500), OracleMotion(gt, factor_std=3e-5),
                        [SlidingWindowISAM2(ISAM2Config(lag_frames=10, robust="huber"))],
                        "measurement", 0,
                        prior_model=MeasurementPriors(W, 5.0, readmit=readmit))
        for k in range(n):
            loc.step(stream_frame(stream, k))
        loc.finish()
        ev = {j: e[0].kind.value for j, e in loc.events.get("priors", {}).items()}
        err = np.linalg.norm(loc.streams()["isam2_causal"].trajectory.t - gt.t, axis=1)
        runs[readmit] = (ev, err, loc.graph_input().valid)
    ev0, err0, _ = runs[False]
    ev1, err1, valid1 = runs[True]
    # the first right measurement let in (the burst's own last frames may be let in as well,
    # where the filter has begun to leave it)
    first = min(j for j, v in ev1.items() if v == "prior-consensus" and j >= burst)
    assert first == min(j for j, v in ev0.items() if v == "prior-consensus" and j >= burst)
    readmitted = sorted(j for j, v in ev1.items() if v == "prior-readmitted")
    gated_before = [j for j in range(burst, first) if ev0.get(j) == "prior-gated"]
    assert len(gated_before) > 9                          # more than the window holds
    # the window holds the 10 frames added last, first-10 .. first-1, when frame `first`'s
    # measurement is let in (before the frame itself is added)
    assert readmitted == [j for j in gated_before if j >= first - 10]
    assert all(ev0[j] == "prior-gated" for j in readmitted)
    assert valid1[readmitted].all()                       # the offline graph takes them too
    assert not valid1[[j for j in gated_before if j < first - 10]].any()
    # ten more right priors behind the estimate: nearer the truth on every frame after
    after = slice(first, first + 40)
    assert np.all(err1[after] < err0[after]) and err1[after].mean() < 0.92 * err0[after].mean()
    assert np.all(err1[:first] == err0[:first])           # nothing changes before


def _shared_bias_run(shared: float, gt: Trajectory, meas: Trajectory, base: np.ndarray,
                     W: np.ndarray, inflation: float, lag: int = 10):
    from hybridloc.app.pipeline import run_pipeline
    from hybridloc.frontends.pf.filter import ParticleFilterFrontend, preset
    from hybridloc.io.streams import MeasurementStream
    n = len(gt)
    stream = MeasurementStream(meas, np.ones(n, bool), base, gt)
    model = MeasurementPriors(W, inflation, gate=np.inf, shared=shared)
    return run_pipeline(stream, OracleMotion(gt, factor_std=3e-5),
                        ParticleFilterFrontend(preset("default", n_particles=200)),
                        [SlidingWindowISAM2(ISAM2Config(lag_frames=lag))],
                        seed=0, priors="measurement", prior_model=model)


def test_shared_error_covariance_is_an_explicit_bias_variable_of_gtsam():
    """prior_shared beta against gtsam's marginals of the model it stands for: a still camera
    (exact chain: identity steps with the oracle's 3e-5 noise), every measurement ``x_k + b +
    n_k`` with ``n_k ~ N(0, tau S)`` and one bias ``b ~ N(0, beta S)`` shared by the segment
    as a variable of its own (Vector6 variables, between factors; small errors, so the Pose3
    graph is linear to about 1e-3). The causal and lagged covariances equal the bias graph's
    marginals, the estimates are those of beta = 0."""
    import gtsam
    n, beta, tau = 40, 0.2, 3.0
    gt = Trajectory(np.arange(n) / 30.0, np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3)))
    sd = 1e-4 * np.array([1.0, 2.0, 1.5, 3.0, 2.0, 1.0])
    S = np.diag(sd ** 2)
    rng = np.random.default_rng(0)
    R, t = retract(gt.R, gt.t, rng.normal(size=(n, 6)) * sd)
    meas = Trajectory(gt.timestamps, R, t)
    base = np.tile(S, (n, 1, 1))                 # W = I: one frame's error covariance is S
    with_b = _shared_bias_run(beta, gt, meas, base, np.eye(6), tau)
    without = _shared_bias_run(0.0, gt, meas, base, np.eye(6), tau)
    step = OracleMotion(gt, factor_std=3e-5).motion(1).between_cov

    def bias_graph_marginal(k: int, last: int | None = None) -> np.ndarray:
        """x_k's covariance given z_0..z_last (default k), the bias a variable (b' = -b: z_j
        = x_j - b')."""
        g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        B = gtsam.symbol("b", 0)
        g.add(gtsam.PriorFactorVector(B, np.zeros(6),
                                      gtsam.noiseModel.Gaussian.Covariance(beta * S)))
        v.insert(B, np.zeros(6))
        for j in range((k if last is None else last) + 1):
            g.add(gtsam.BetweenFactorVector(B, gtsam.symbol("x", j), np.zeros(6),
                                            gtsam.noiseModel.Gaussian.Covariance(tau * S)))
            if j:
                g.add(gtsam.BetweenFactorVector(gtsam.symbol("x", j - 1), gtsam.symbol("x", j),
                                                np.zeros(6),
                                                gtsam.noiseModel.Gaussian.Covariance(step)))
            v.insert(gtsam.symbol("x", j), np.zeros(6))
        return gtsam.Marginals(g, v).marginalCovariance(gtsam.symbol("x", k))

    Pb = with_b.streams["isam2_causal"].covs
    P0 = without.streams["isam2_causal"].covs
    for k in (0, 5, 20, n - 1):
        ref = bias_graph_marginal(k)
        np.testing.assert_allclose(Pb[k], ref, rtol=2e-3, atol=1e-3 * np.abs(ref).max())
        assert not np.allclose(P0[k], ref, rtol=0.05, atol=0)    # the floor is what differs
    lagged = with_b.streams["isam2_lagged"].covs
    for k, last in ((0, 9), (20, 29), (n - 1, n - 1)):  # final as it leaves the 10-frame window
        ref = bias_graph_marginal(k, last)
        np.testing.assert_allclose(lagged[k], ref, rtol=2e-3, atol=1e-3 * np.abs(ref).max())
    for name in ("isam2_causal", "isam2_lagged"):
        np.testing.assert_array_equal(with_b.streams[name].trajectory.t,
                                      without.streams[name].trajectory.t)


def test_shared_error_makes_a_biased_relocalizer_consistent():
    """A relocalizer whose 20 sequences each carry their own bias (``b ~ N(0, beta S)``,
    ``beta`` 0.1) on white errors ``N(0, S)``: with the exact chain the graph's covariance
    falls like S / N and its ANEES (chi-square 6 when right) is far above 6; with
    ``prior_shared = beta`` it is 6 to within the spread of 20 bias draws."""
    n_seg, per, beta = 20, 40, 0.1
    segs = [handheld_path(per, hz=30.0, seed=s) for s in range(n_seg)]
    ts = np.concatenate([s.timestamps + 10.0 * i for i, s in enumerate(segs)])
    gt = Trajectory(ts, np.concatenate([s.R for s in segs]), np.concatenate([s.t for s in segs]),
                    segments=np.repeat(np.arange(n_seg), per))
    rng = np.random.default_rng(1)
    L = np.linalg.cholesky(SIGMA)
    e = rng.normal(size=(len(gt), 6)) @ L.T
    e += np.repeat(rng.normal(size=(n_seg, 6)) @ L.T * np.sqrt(beta), per, axis=0)
    R, t = retract(gt.R, gt.t, e)
    meas = Trajectory(gt.timestamps, R, t, segments=gt.segments)
    base = np.tile(SIGMA, (len(gt), 1, 1))
    anees = {}
    for shared in (0.0, beta):
        r = _shared_bias_run(shared, gt, meas, base, np.eye(6), 1.0)
        s = r.streams["isam2_lagged"]
        anees[shared] = float(nees(s.trajectory, gt, s.covs).mean())
    assert anees[0.0] > 15
    assert 4.0 < anees[beta] < 8.5


@pytest.mark.parametrize("value", [-0.1, float("nan"), float("inf"), True, "0.1"])
def test_a_bad_shared_fraction_is_refused(value):
    from hybridloc.app.config import BackendConfig, RunConfig, check
    with pytest.raises(ConfigError, match="prior_shared"):
        check(RunConfig(backend=BackendConfig(prior_shared=value)))
    with pytest.raises(ConfigError, match="prior_shared"):
        MeasurementPriors(np.eye(6), shared=value)


def test_a_shared_fraction_needs_measurement_priors():
    from hybridloc.app.config import BackendConfig, RunConfig, check
    from hybridloc.app.localizer import Localizer
    from hybridloc.frontends.pf.filter import preset
    with pytest.raises(ConfigError, match="prior_shared.*measurement"):
        check(RunConfig(backend=BackendConfig(prior_shared=0.1, priors="posterior")))
    gt = handheld_path(10, hz=30.0, seed=0)
    with pytest.raises(ConfigError, match="prior_shared.*measurement"):
        Localizer(preset("default", n_particles=100), OracleMotion(gt), priors="posterior",
                  prior_model=MeasurementPriors(np.eye(6), shared=0.1))


def test_the_shared_fraction_defaults_to_the_chosen_value_with_measurement_priors():
    """prior_shared = "auto" (the default) resolves to PRIOR_SHARED where the graph takes
    measurement priors (the oracle, metric odometry, or asked for) and to 0 with any other
    priors, so that a posterior or update graph needs no setting; config.toml records the
    number; a value given is kept."""
    from hybridloc.app import config as C
    from hybridloc.app.config import PRIOR_SHARED, BackendConfig, RunConfig, resolve_backend
    assert BackendConfig().prior_shared == "auto"
    for source, want in (("oracle", PRIOR_SHARED), ("vo", PRIOR_SHARED),
                         ("vo-rgbd", PRIOR_SHARED), ("constant-velocity", 0.0),
                         ("vo-mono", 0.0)):
        assert resolve_backend(BackendConfig(), source).prior_shared == want, source
    assert resolve_backend(BackendConfig(priors="posterior"), "oracle").prior_shared == 0.0
    assert resolve_backend(BackendConfig(priors="measurement"),
                           "constant-velocity").prior_shared == PRIOR_SHARED
    for given in (0.0, 0.15):
        assert resolve_backend(BackendConfig(prior_shared=given), "oracle").prior_shared == given
    cfg = C.resolve(C.check(RunConfig(C.InputConfig(fused="x.npy"),
                                      backend=BackendConfig(priors="posterior"))))
    assert C.is_resolved(cfg) and "prior_shared = 0.0" in C.dumps(cfg)
    cfg = C.resolve(RunConfig(C.InputConfig(fused="x.npy")))          # oracle motion
    assert f"prior_shared = {PRIOR_SHARED}" in C.dumps(cfg)
    assert not C.is_resolved(RunConfig())


def test_a_wrong_first_measurement_is_outvoted_at_the_third_frame():
    """A segment whose first measurement alone is 0.4 m off: the filter starts on it and gates
    frame 1's right measurement (one earlier measurement against one: undecided). At frame 2
    the new measurement and frame 1's stand against frame 0's, two to one, and it is let in;
    counting only the earlier ones (one to one) it stayed out until frame 3. The causal stream
    leaves the wrong start a frame sooner (its mean error lower), within 5 mm of the
    earlier-only rule's where that one has caught up. (Readmission off, so that each frame's
    event is its own vote's.)"""
    from hybridloc.app import localizer as L
    from hybridloc.app.pipeline import run_pipeline
    from hybridloc.frontends.pf.filter import ParticleFilterFrontend, preset
    gt, stream, W = burst_stream(60, 1, seed=3)

    def run():
        model = MeasurementPriors(W, 5.0, readmit=False)
        r = run_pipeline(stream, OracleMotion(gt, factor_std=3e-5),
                         ParticleFilterFrontend(preset("default", n_particles=500)),
                         [SlidingWindowISAM2(ISAM2Config(lag_frames=10, robust="huber"))],
                         seed=0, priors="measurement", prior_model=model)
        ev = {j: e[0].kind.value for j, e in r.events.get("priors", {}).items()}
        err = np.linalg.norm(r.streams["isam2_causal"].trajectory.t - gt.t, axis=1)
        return ev, err

    ev, err = run()
    # the earlier-only rule: one vote fewer on the measurement's side (votes_z > votes_filter)
    votes = L.consensus_votes
    L.consensus_votes = lambda *a: (lambda v: (v[0], v[1] + (v[0] >= 1)))(votes(*a))
    try:
        ev_old, err_old = run()
    finally:
        L.consensus_votes = votes
    assert ev[1] == ev_old[1] == "prior-gated"
    assert ev[2] == "prior-consensus" and ev_old[2] == "prior-gated"
    assert ev_old[3] == "prior-consensus"
    assert err[2] < 0.6 * err_old[2] and err[3] < 0.6 * err_old[3]
    assert err.mean() < err_old.mean() and np.all(err[4:] <= err_old[4:] + 5e-3)
    assert err[:2].min() > 0.3 and err[20:].max() < 0.05
