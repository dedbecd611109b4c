"""Image dataset loaders on real TUM images and a 7-Scenes folder written here; the rendered
sequences through the same loader; every bad-input case names the path."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import shared

from hybridloc.cli.main import main
from hybridloc.errors import InputError
from hybridloc.io.datasets import SEVEN_SCENES_CAMERA, TUM_CAMERAS, read_7scenes, read_tum_rgbd
from hybridloc.io.trajectory import associate, read_tum
from hybridloc.lie import geometry as G


def test_tum_real_fr1_rpy():
    root = shared("tum_fr1_rpy_10hz")
    ds = read_tum_rgbd(root)
    assert ds.camera == TUM_CAMERAS["freiburg1"] and ds.info["camera"] == "freiburg1"
    assert len(ds) == 241
    gt = read_tum(root / "groundtruth.txt")
    i, j = associate(np.array([f.timestamp for f in ds.frames]), gt.timestamps, 0.02)
    assert ds.has_pose().sum() == len(i) and ds.info["frames_without_groundtruth"] == 241 - len(i)
    k = int(i[10])
    assert np.allclose(ds.frames[k].pose[1], gt.t[j[10]])
    img = ds.image(0)
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    train, query = ds.split(0.6)
    assert len(train) == 145 and len(query) == 96
    assert train.frames[-1].timestamp < query.frames[0].timestamp


def write_7scenes(root, rng):
    for s in (1, 2):
        d = root / f"seq-{s:02d}"
        d.mkdir(parents=True)
        for k in range(3):
            cv2.imwrite(str(d / f"frame-{k:06d}.color.png"), np.zeros((480, 640, 3), np.uint8))
            depth = np.full((480, 640), 1500 + k, np.uint16)          # millimetres
            depth[:10] = 65535                                        # no depth there
            cv2.imwrite(str(d / f"frame-{k:06d}.depth.png"), depth)
            R, t = G.se3_exp(rng.normal(size=6))
            np.savetxt(d / f"frame-{k:06d}.pose.txt", G.as_matrix(R, t))
    (root / "TrainSplit.txt").write_text("sequence1\n")
    (root / "TestSplit.txt").write_text("sequence2\n")


def test_7scenes_folder(tmp_path, rng):
    write_7scenes(tmp_path, rng)
    all_ = read_7scenes(tmp_path)
    assert len(all_) == 6 and all_.camera == SEVEN_SCENES_CAMERA
    tr, te = read_7scenes(tmp_path, "train"), read_7scenes(tmp_path, "test")
    assert [f.name for f in tr.frames] == [f"seq-01/frame-{k:06d}.color.png" for k in range(3)]
    assert {f.segment for f in te.frames} == {2}
    M = np.loadtxt(tmp_path / "seq-02" / "frame-000001.pose.txt")
    assert np.allclose(G.as_matrix(*te.frames[1].pose), M)
    assert te.poses().names[1] == "seq-02/frame-000001.color.png"
    d = te.depth(2)                                 # millimetres, not TUM's 1/5000 m
    assert d.dtype == np.float32 and d[100, 100] == np.float32(1.502)
    assert (d[:10] == 0).all() and (d[10:] > 0).all()          # 65535: no depth


def test_synth_writes_tum_folders_the_loader_reads(tmp_path):
    out = tmp_path / "s"
    assert main(["synth", "--out", str(out), "--frames", "12", "--size", "160x120",
                 "--quiet"]) == 0
    q = read_tum_rgbd(out / "query")
    t = read_tum_rgbd(out / "train")
    assert len(q) == 12 and len(t) == 24 and q.info["camera"] == "calibration.txt"
    assert q.camera.width == 160 and q.camera.fx == pytest.approx(517.3 / 4)
    assert q.has_pose().all() and q.info["has_depth"]
    d = q.depth(3)
    assert d.dtype == np.float32 and 0.3 < d.min() and d.max() < 8
    # deterministic per seed
    out2 = tmp_path / "s2"
    main(["synth", "--out", str(out2), "--frames", "12", "--size", "160x120", "--quiet"])
    assert np.array_equal(q.image(5), read_tum_rgbd(out2 / "query").image(5))
    assert not list(tmp_path.rglob("*.partial"))


def test_bad_input_names_the_path(tmp_path):
    with pytest.raises(InputError, match="folder not found"):
        read_tum_rgbd(tmp_path / "nope")
    root = tmp_path / "rgbd_dataset_freiburg1_x"
    (root / "rgb").mkdir(parents=True)
    with pytest.raises(InputError, match="rgb.txt: file not found"):
        read_tum_rgbd(root)
    (root / "rgb.txt").write_text("1.0 rgb/1.0.png\n")
    with pytest.raises(InputError, match=r"rgb.txt:1: lists 'rgb/1.0.png', which does not exist"):
        read_tum_rgbd(root)
    (root / "rgb" / "1.0.png").write_bytes(b"not a png")
    (root / "rgb" / "0.5.png").write_bytes(b"x")
    (root / "rgb.txt").write_text("1.0 rgb/1.0.png\n0.5 rgb/0.5.png\n")
    with pytest.raises(InputError, match=r"rgb.txt:2: timestamps out of order"):
        read_tum_rgbd(root)
    (root / "rgb.txt").write_text("1.0 rgb/1.0.png\n")
    ds = read_tum_rgbd(root)
    with pytest.raises(InputError, match=r"1.0.png: cannot read the image"):
        ds.image(0)
    other = tmp_path / "unknown_camera"
    other.mkdir()
    with pytest.raises(InputError, match="cannot tell the camera"):
        read_tum_rgbd(other)
    with pytest.raises(InputError, match="no seq-XX folders"):
        read_7scenes(tmp_path)


def test_synth_paths_keep_clear_of_furniture_for_many_seeds():
    from hybridloc.simulation.render import make_room
    from hybridloc.simulation.synth import SynthConfig, paths
    for seed in range(12):
        room = make_room(seed)
        for name, tr in paths(room, SynthConfig(seed=seed, frames=200)).items():
            assert room.free(tr.t, margin=0.25).all(), (seed, name)
