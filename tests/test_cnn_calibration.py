"""The locator's covariance calibration on held-out training frames: the scale and the floor
against draws of known covariance, the held-out masks, and a calibrated localizer against the
uncalibrated one (the same poses, the covariances as stated)."""
from __future__ import annotations

import numpy as np
import pytest

from hybridloc.errors import ConfigError
from hybridloc.frontends.cnn.calibration import (
    CHI2_6DOF_MEDIAN,
    floor_from_errors,
    held_out_frames,
    scale_from_errors,
)


def _covs(rng, n):
    out = []
    for _ in range(n):
        A = rng.normal(size=(6, 6)) * np.r_[[1e-3] * 3, [1e-2] * 3][:, None]
        out.append(A @ A.T + np.diag([1e-7] * 3 + [1e-5] * 3))
    return np.array(out)


def test_chi2_median_constant():
    from scipy.stats import chi2
    assert CHI2_6DOF_MEDIAN == pytest.approx(chi2.median(6), rel=1e-12)


def test_scale_recovers_an_overconfidence_factor(rng):
    """Errors drawn with 9 times the stated covariance: the scale is 9 (within 15%); errors
    drawn with less than the stated covariance leave it at 1 (it only widens)."""
    C = _covs(rng, 600)
    E = np.array([rng.multivariate_normal(np.zeros(6), 9 * c) for c in C])
    assert scale_from_errors(E, C) == pytest.approx(9.0, rel=0.15)
    E2 = np.array([rng.multivariate_normal(np.zeros(6), 0.5 * c) for c in C])
    assert scale_from_errors(E2, C) == 1.0


def test_floor_recovers_an_unseen_error_and_is_robust_to_wrong_places(rng):
    """Errors drawn from the stated covariance plus an independent 0.01 rad / 0.02 m per axis:
    the floor found is that (within 15%), the median NEES under it chi-square's median; 10% of
    the frames 1 m off (wrong places) barely move it."""
    C = _covs(rng, 600) * 0.01
    F = np.diag([0.01 ** 2] * 3 + [0.02 ** 2] * 3)
    E = np.array([rng.multivariate_normal(np.zeros(6), c + F) for c in C])
    fr, fm = floor_from_errors(E, C)
    assert fr == pytest.approx(0.01, rel=0.15) and fm == pytest.approx(0.02, rel=0.15)
    add = np.diag([fr ** 2] * 3 + [fm ** 2] * 3)
    med = np.median([e @ np.linalg.solve(c + add, e) for e, c in zip(E, C)])
    assert med == pytest.approx(CHI2_6DOF_MEDIAN, rel=1e-6)
    E[::10, 3:] += 1.0
    fr2, fm2 = floor_from_errors(E, C)
    assert fm2 == pytest.approx(fm, rel=0.25) and fr2 == pytest.approx(fr, rel=0.25)
    assert floor_from_errors(E[:, :] * 0.0, C) == (0.0, 0.0)


def test_held_out_masks_cover_the_window_of_their_own_segment():
    ts = np.r_[np.arange(20) * 0.1, np.arange(10) * 0.1]
    seg = np.r_[[0] * 20, [1] * 10]
    picks = held_out_frames(ts, seg, 5, window_s=0.25)
    assert [j for j, _ in picks] == [0, 7, 14, 22, 29]
    j, mask = picks[1]
    assert np.flatnonzero(mask).tolist() == [5, 6, 7, 8, 9]
    j, mask = picks[3]                           # segment 1: times 0.0-0.9 again
    assert np.flatnonzero(mask).tolist() == [20, 21, 22, 23, 24]


def test_calibrated_localizer_states_its_covariance(tmp_path):
    """On a rendered room: with ``floor`` the unfused poses are those without, and each
    covariance is the fit's plus the learned floor; the held-out frames never use themselves."""
    from hybridloc.frontends.cnn.descriptor import NetConfig
    from hybridloc.frontends.cnn.source import CNNConfig, CNNLocalizer
    from hybridloc.frontends.cnn.training import TrainConfig
    from hybridloc.frontends.cnn.training import train as train_net
    from hybridloc.io.datasets import read_tum_rgbd
    from hybridloc.simulation.synth import SynthConfig, synthesize
    syn = tmp_path / "syn"
    synthesize(syn, SynthConfig(frames=40, seed=4), progress=False)
    model = tmp_path / "model"
    train_net(syn / "train", model, NetConfig(input_size=(60, 80), width=0.125),
              TrainConfig(epochs=1, pairs_per_epoch=64), resume=False, progress=False)
    query = read_tum_rgbd(syn / "query")
    sub = query.subset(range(0, len(query), 5))
    plain = CNNLocalizer(model, CNNConfig(cov_calibration="none")).localize(sub)
    loc = CNNLocalizer(model, CNNConfig(cov_calibration="floor", cov_calibration_frames=12,
                                        cov_calibration_window_s=0.1))
    cal_res = loc.localize(sub)
    cal = loc.calibration
    assert cal is not None and cal.frames == 12 and cal.localized >= 5
    assert cal.median_nees <= max(cal.median_nees_fit, CHI2_6DOF_MEDIAN) + 1e-9
    for a, b in zip(plain.unfused, cal_res.unfused):
        assert a.ok == b.ok
        if a.ok:
            assert np.array_equal(a.t, b.t)
            assert np.allclose(b.cov, a.cov + cal.cov)
    # a held-out frame excluded from the map cannot be its own candidate
    r = loc.locate_raw(loc.train.image(3), exclude=np.ones(len(loc.train), bool))
    assert not r.ok and "no retrieval candidate" in r.reason
    with pytest.raises(ConfigError, match="cov_calibration"):
        CNNLocalizer(model, CNNConfig(cov_calibration="median"))
