"""The paper's metrics against direct formulas, and ATE/RPE against the evo package itself."""
from __future__ import annotations

import numpy as np
import pytest

from hybridloc.evaluation.metrics import (
    ape,
    ate_rpe_summary,
    chordal_distance,
    evo_stats,
    frame_errors,
    rotation_error_deg,
    rpe,
    stats,
    table1,
    translation_error,
    umeyama,
)
from hybridloc.io.trajectory import Trajectory, align_pair, read_colmap_list, read_npy
from hybridloc.lie import geometry as G

RELATIONS = ["translation_part", "rotation_angle_deg", "rotation_angle_rad", "rotation_part",
             "full_transformation"]


def test_eq9_eq10_direct_formulas_and_chordal_angle_relation(rng):
    w = rng.normal(size=(100, 3))
    w *= rng.uniform(0, np.pi, (100, 1)) / np.linalg.norm(w, axis=1, keepdims=True)
    R1 = G.so3_exp(rng.normal(size=(100, 3)))
    R2 = R1 @ G.so3_exp(w)
    d = chordal_distance(R2, R1)
    direct = np.sqrt(((R2 - R1) ** 2).sum(axis=(1, 2)))
    assert np.allclose(d, direct, atol=1e-12)
    theta = np.linalg.norm(w, axis=1)
    assert np.allclose(d, 2 * np.sqrt(2) * np.abs(np.sin(theta / 2)), atol=1e-12)
    assert np.allclose(rotation_error_deg(R2, R1), np.degrees(theta), atol=1e-9)
    t1, t2 = rng.normal(size=(100, 3)), rng.normal(size=(100, 3))
    assert np.allclose(translation_error(t1, t2), np.sqrt(((t1 - t2) ** 2).sum(1)))


def test_stats_population_variance():
    s = stats(np.array([1.0, 2.0, 4.0]))
    assert s["var"] == pytest.approx(np.mean((np.array([1, 2, 4]) - 7 / 3) ** 2))
    assert s["rmse"] == pytest.approx(np.sqrt(21 / 3)) and s["median"] == 2.0


def test_table1_bounds(floor_dir):
    gt = read_npy(floor_dir / "groundtruth.npy")
    un = read_npy(floor_dir / "unfused.npy")
    fu = read_npy(floor_dir / "fused.npy")
    rows = table1({"unfused": un, "fused": fu}, [un, fu], gt)
    e = frame_errors(un, gt)["translation"]
    assert rows["unfused.translation"]["mean"] == pytest.approx(e.mean())
    assert rows["unfused.translation"]["var"] == pytest.approx(e.var())
    for q in ("translation", "rotation"):
        for k in ("min", "max", "mean", "var"):
            lo, hi = rows[f"pf_lower.{q}"][k], rows[f"pf_upper.{q}"][k]
            assert lo == min(rows[f"unfused.{q}"][k], rows[f"fused.{q}"][k])
            assert hi == max(rows[f"unfused.{q}"][k], rows[f"fused.{q}"][k])


def _evo(tr: Trajectory):
    from evo.core.trajectory import PoseTrajectory3D
    return PoseTrajectory3D(poses_se3=list(tr.matrices()), timestamps=tr.timestamps)


def _pairs(floor_dir, sevenscenes_dir):
    gt = read_npy(floor_dir / "groundtruth.npy")
    yield "floor_unfused", read_npy(floor_dir / "unfused.npy"), gt
    yield "floor_fused", read_npy(floor_dir / "fused.npy"), gt
    ref = read_colmap_list(sevenscenes_dir / "groundtruth" / "heads_test.txt")
    est = read_colmap_list(sevenscenes_dir / "estimates" / "heads_dsac_rgb.txt")
    e, r = align_pair(est, ref)
    yield "heads_dsac_rgb", e, r


WORST = {"diff": 0.0}


@pytest.mark.parametrize("alignment", ["none", "se3", "sim3"])
def test_ape_rpe_equal_evo(floor_dir, sevenscenes_dir, alignment):
    import copy

    from evo.core import metrics as em
    for name, est, ref in _pairs(floor_dir, sevenscenes_dir):
        eref, eest = _evo(ref), _evo(est)
        if alignment != "none":
            eest = copy.deepcopy(eest)
            eest.align(eref, correct_scale=(alignment == "sim3"))
        for rel in RELATIONS:
            pr = getattr(em.PoseRelation, rel)
            a = em.APE(pr)
            a.process_data((eref, eest))
            mine = ape(est, ref, rel, alignment)
            d = np.abs(mine - a.error).max()
            WORST["diff"] = max(WORST["diff"], d)
            assert d < 1e-9, (name, rel, alignment, d)
            for k, v in a.get_all_statistics().items():
                assert evo_stats(mine)[k] == pytest.approx(v, rel=1e-9, abs=1e-9)
            for delta in (1, 5):
                r = em.RPE(pr, delta=delta, delta_unit=em.Unit.frames, all_pairs=False)
                r.process_data((eref, eest))
                mine = rpe(est, ref, rel, delta, alignment)
                d = np.abs(mine - r.error).max()
                WORST["diff"] = max(WORST["diff"], d)
                assert d < 1e-9, (name, rel, alignment, delta, d)
    print(f"worst |hybridloc - evo| so far: {WORST['diff']:.3e}")


def test_umeyama_recovers_known_similarity(rng):
    x = rng.normal(size=(50, 3))
    R = G.so3_exp(np.array([0.3, -1.0, 0.4]))
    y = 2.5 * x @ R.T + [1, 2, 3]
    Re, te, c = umeyama(x, y, with_scale=True)
    assert np.allclose(Re, R) and np.allclose(te, [1, 2, 3]) and c == pytest.approx(2.5)


def test_summary_keys(floor_dir):
    gt = read_npy(floor_dir / "groundtruth.npy")
    s = ate_rpe_summary(read_npy(floor_dir / "unfused.npy"), gt)
    assert set(s) == {"ate", "rpe"} and s["ate"]["translation"]["rmse"] > 0


def test_relocalization_recall_counts_frames_within_both_thresholds():
    from hybridloc.errors import InputError
    from hybridloc.evaluation.metrics import parse_recall_thresholds, recall
    n = 4
    gt = Trajectory(np.arange(n), np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3)))
    # errors: (0.5 cm, 0.5 deg), (1.5 cm, 0.5 deg), (0.5 cm, 3 deg), (30 cm, 0.1 deg)
    t = np.array([[0.005, 0, 0], [0.015, 0, 0], [0, 0.005, 0], [0, 0, 0.3]])
    ang = np.radians([0.5, 0.5, 3.0, 0.1])
    R = np.array([G.so3_exp(np.array([0.0, 0.0, a])) for a in ang])
    r = recall(Trajectory(np.arange(n), R, t), gt)
    assert r == {"1cm_1deg": 0.25, "2cm_2deg": 0.5, "5cm_5deg": 0.75, "10cm_5deg": 0.75,
                 "25cm_2deg": 0.5}
    assert parse_recall_thresholds("0.05,5;0.1,5") == ((0.05, 5.0), (0.1, 5.0))
    with pytest.raises(InputError, match="expected 'M,DEG"):
        parse_recall_thresholds("5cm")
    with pytest.raises(InputError, match="must be > 0"):
        parse_recall_thresholds("0,5")


def test_running_mean_reference_closed_form():
    """Errors alternating +d, -d along x: the running mean is d/(k+1) at even k, 0 at odd k;
    a new sequence starts anew, and frames without a measurement add nothing."""
    from hybridloc.evaluation.metrics import running_mean_error
    n, d = 8, 0.02
    k = np.arange(n)
    seg = np.array([0] * 4 + [1] * 4)
    gt = Trajectory(k * 0.1, np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3)), segments=seg)
    j = k % 4
    est = Trajectory(gt.timestamps, gt.R, np.c_[d * (-1.0) ** j, 0 * k, 0 * k], segments=seg)
    valid = np.ones(n, bool)
    want = np.where(j % 2 == 0, d / (j + 1), 0.0)
    np.testing.assert_allclose(running_mean_error(est, valid, gt), want, atol=1e-15)
    valid[1] = False                                   # frame 1 missing: 0, 2 and 3 remain
    got = running_mean_error(est, valid, gt)
    np.testing.assert_allclose(got[:4], [d, d, d, d / 3], atol=1e-15)
