"""``--rerun FILE.rrd``: a recording written by a run and read back with rerun's own reader
holds every stream's poses, covariance ellipsoids and errors, equal to the run's files."""
from __future__ import annotations

import importlib.util
import json
from collections import defaultdict

import numpy as np
import pytest
from conftest import IN_CI

from hybridloc.cli.main import main
from hybridloc.evaluation.recording import position_ellipsoids
from hybridloc.io.trajectory import read_tum
from hybridloc.lie import geometry as G

HAS_RERUN = importlib.util.find_spec("rerun") is not None
needs_rerun = pytest.mark.skipif(not HAS_RERUN and not IN_CI, reason="rerun-sdk not installed "
                                 "(pip install -e '.[viz]'); required under CI")


def test_position_ellipsoids_reproduce_the_world_covariance(rng):
    n = 5
    R, _ = G.se3_exp(rng.normal(size=(n, 6)))
    A = rng.normal(size=(n, 6, 6))
    P = A @ A.transpose(0, 2, 1)
    half, q = position_ellipsoids(R, P, sigma=1.0)
    V = G.quat_xyzw_to_matrix(q)
    world = V @ (half[:, :, None] ** 2 * np.transpose(V, (0, 2, 1)))
    np.testing.assert_allclose(world, R @ P[:, 3:, 3:] @ np.transpose(R, (0, 2, 1)), atol=1e-9)


@needs_rerun
def test_run_writes_a_recording_that_reads_back(floor_dir, tmp_path):
    import rerun.chunk as rc
    out, rrd = tmp_path / "out", tmp_path / "run.rrd"
    assert main(["run", "--fused", str(floor_dir / "fused.npy"), "--unfused",
                 str(floor_dir / "unfused.npy"), "--groundtruth",
                 str(floor_dir / "groundtruth.npy"), "--backend", "isam2", "--out", str(out),
                 "--rerun", str(rrd), "--quiet"]) == 0
    rows: dict = defaultdict(list)
    for ch in rc.RrdReader(str(rrd)).stream():
        rb = ch.to_record_batch()
        for name in rb.schema.names:
            rows[(ch.entity_path, name)] += rb.column(name).to_pylist()
    pf = read_tum(out / "run_000" / "pf.txt")
    n = len(pf)
    assert rows[("/world/pf/pose", "frame")] == list(range(n))
    np.testing.assert_allclose(np.array(rows[("/world/pf/pose", "Transform3D:translation")])
                               .reshape(n, 3), pf.t, atol=1e-6)
    assert len(rows[("/world/isam2_causal/cov", "Ellipsoids3D:half_sizes")]) == n
    doc = json.loads((out / "metrics.json").read_text())["runs"][0]["streams"]
    err = np.ravel(rows[("/errors/pf/translation_m", "Scalars:scalars")])
    assert err.mean() == pytest.approx(doc["pf"]["translation"]["mean"], rel=1e-9)
    assert len(np.ravel(rows[("/errors/fused/translation_m", "Scalars:scalars")])) == \
        doc["fused"]["n_frames"]


def test_rerun_flag_refuses_a_folder(floor_dir, tmp_path, capsys):
    if not HAS_RERUN:
        pytest.skip("rerun-sdk not installed")
    assert main(["run", "--fused", str(floor_dir / "fused.npy"), "--groundtruth",
                 str(floor_dir / "groundtruth.npy"), "--out", str(tmp_path / "o"),
                 "--rerun", str(tmp_path)]) == 2
    assert "--rerun names a folder" in capsys.readouterr().err
