"""The locator's covariance calibration on held-out training frames: the scale and the floor
against draws of known covariance, the held-out masks, and a calibrated localizer against the
uncalibrated one (the same poses, the covariances as stated)."""
from __future__ import annotations

import numpy as np
import pytest

from hybridloc.errors import ConfigError
from hybridloc.frontends.cnn.calibration import (
    CHI2_6DOF_MEDIAN,
    SHARED_MIN_FRAMES,
    block_share,
    floor_from_errors,
    held_out_blocks,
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


def test_block_share_recovers_a_shared_offset_and_ignores_wrong_places(rng):
    """Blocks whose errors are one offset b plus independent noise of variance s2 per axis:
    the share is |b|^2 / (|b|^2 + 3 s2) (the expected ratio less the 1/n of independent
    errors; within the draws' spread over many blocks); without an offset it is near 0; a
    wrong place (1 m off) in a block does not move it; too few frames give NaN."""
    def draw(b, n=40, s=0.01):
        return b + rng.normal(0.0, s, (n, 3))
    b = np.array([0.01, -0.005, 0.005])          # |b|^2 = 1.5e-4 against 3e-4: 1/3
    want = (b ** 2).sum() / ((b ** 2).sum() + 3 * 0.01 ** 2)
    got = [block_share(draw(b)) for _ in range(300)]
    assert np.mean(got) == pytest.approx(want, abs=0.03)
    none = [block_share(draw(np.zeros(3))) for _ in range(300)]
    assert np.mean(none) < 0.02
    shares = []
    for _ in range(50):
        e = draw(b)
        clean = block_share(e)
        e[0] = [1.0, 0.0, 0.0]
        shares.append((clean, block_share(e)))
    a = np.array(shares)
    assert np.median(np.abs(a[:, 1] - a[:, 0])) < 0.03
    assert np.isnan(block_share(draw(b, n=SHARED_MIN_FRAMES - 1)))


def test_held_out_blocks_are_contiguous_stretches_of_their_own_segment():
    """30 frames of one segment and 10 of another at 10 Hz, 4 blocks: runs of 10 frames, each
    masking its own stretch padded by 0.15 s in its segment only; at most 4 picks per block."""
    ts = np.r_[np.arange(30) * 0.1, np.arange(10) * 0.1]
    seg = np.r_[[0] * 30, [1] * 10]
    blocks = held_out_blocks(ts, seg, 4, per_block=4, pad_s=0.15)
    assert len(blocks) == 4
    for frames, mask in blocks:
        assert len(frames) <= 4 and mask[frames].all()
        assert len(set(seg[frames])) == 1 and (seg[mask] == seg[frames[0]]).all()
    frames, mask = blocks[1]                     # frames 10-19 of segment 0, padded by 1 frame
    assert frames.min() >= 10 and frames.max() <= 19
    assert np.flatnonzero(mask).tolist() == list(range(9, 21))
    frames, mask = blocks[3]
    assert set(frames) <= set(range(30, 40))
    assert np.flatnonzero(mask).tolist() == list(range(30, 40))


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
    # the shared-error calibration measures on held-out stretches and changes no pose
    shared = CNNLocalizer(model, CNNConfig(cov_calibration="none", shared_calibration=True,
                                           cov_calibration_window_s=0.1))
    sh_res = shared.localize(sub)
    sc = shared.shared
    assert sc is not None and len(sc.shares) == len(sc.localized)
    assert all(0.0 <= x <= 1.0 for x in sc.shares)
    assert np.isnan(sc.beta) if len(sc.shares) < 2 else sc.beta == np.median(sc.shares)
    for a, b in zip(plain.unfused, sh_res.unfused):
        assert a.ok == b.ok and (not a.ok or np.array_equal(a.t, b.t))
