"""The formats of issue 18, each cross-checked: KITTI and EuRoC against evo's readers, COLMAP
models (images.txt, images.bin) against poses written by the format's specification, Cambridge
Landmarks names sorted and split into sequences."""
from __future__ import annotations

import struct

import numpy as np
import pytest

from hybridloc.errors import InputError
from hybridloc.io import colmap_model
from hybridloc.io.trajectory import (
    FORMATS,
    Trajectory,
    detect_format,
    read_colmap_list,
    read_kitti,
    read_trajectory,
    write_kitti,
)
from hybridloc.lie import geometry as G


def random_traj(rng, n=30) -> Trajectory:
    R, t = G.se3_exp(rng.normal(scale=0.8, size=(n, 6)))
    return Trajectory(np.arange(n) * 0.1, R, t)


def test_cli_lists_every_format():
    from hybridloc.cli import main
    assert tuple(main.FORMATS) == FORMATS


# ------------------------------------------------------------------------------------ KITTI

def test_kitti_equals_evo_and_takes_its_times(tmp_path, rng):
    from evo.tools import file_interface
    tr = random_traj(rng)
    p = write_kitti(tmp_path / "00.txt", tr)
    assert detect_format(p) == "kitti"
    ours = read_trajectory(p)
    evo = file_interface.read_kitti_poses_file(str(p))
    np.testing.assert_allclose(ours.matrices(), np.array(evo.poses_se3), atol=1e-8)
    np.testing.assert_allclose(ours.timestamps, np.arange(len(tr)) / 10.0)   # KITTI's 10 Hz
    assert np.allclose(read_kitti(p, rate=30.0).timestamps, np.arange(len(tr)) / 30.0)
    times = np.cumsum(rng.uniform(0.05, 0.2, len(tr)))
    (tmp_path / "times.txt").write_text("\n".join(f"{x:.6e}" for x in times) + "\n")
    np.testing.assert_allclose(read_trajectory(p).timestamps, times, rtol=1e-6)


def test_kitti_bad_lines_are_named(tmp_path, rng):
    p = write_kitti(tmp_path / "00.txt", random_traj(rng, 5))
    lines = p.read_text().splitlines()
    lines[2] = " ".join(lines[2].split()[:11])
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"00.txt:3: 11 numbers, expected 12"):
        read_kitti(p)
    q = write_kitti(tmp_path / "01.txt", random_traj(rng, 5))
    (tmp_path / "t.txt").write_text("0\n1\n")
    with pytest.raises(InputError, match="2 times for 5 poses"):
        read_kitti(q, times=tmp_path / "t.txt")


# ------------------------------------------------------------------------------------ EuRoC

def test_euroc_equals_evo(tmp_path, rng):
    from evo.tools import file_interface
    tr = random_traj(rng)
    q = G.matrix_to_quat_wxyz(tr.R)
    ns = (1403636579758555392 + np.arange(len(tr)) * 5_000_000).astype(np.int64)
    rows = ["#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],"
            "q_RS_y [],q_RS_z [],v_RS_R_x [m s^-1]"]
    rows += [f"{n}," + ",".join(f"{x:.12f}" for x in (*t, *qq)) + ",0.0"
             for n, t, qq in zip(ns, tr.t, q)]
    p = tmp_path / "data.csv"
    p.write_text("\n".join(rows) + "\n")
    assert detect_format(p) == "euroc"
    ours = read_trajectory(p)
    evo = file_interface.read_euroc_csv_trajectory(str(p))
    np.testing.assert_allclose(ours.timestamps, evo.timestamps, rtol=0, atol=1e-6)
    np.testing.assert_allclose(ours.matrices(), np.array(evo.poses_se3), atol=1e-9)


# ----------------------------------------------------------------------------------- COLMAP

def world_to_camera(tr: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    Rcw, tcw = G.inverse(tr.R, tr.t)
    return G.matrix_to_quat_wxyz(Rcw), tcw


def write_images_bin(path, names, q, t, points=3) -> None:
    """images.bin as COLMAP's write_images_binary lays it out (the format specification)."""
    out = struct.pack("<Q", len(names))
    for k, (n, qq, tt) in enumerate(zip(names, q, t), start=1):
        out += struct.pack("<I7dI", k, *qq, *tt, 1) + n.encode() + b"\0"
        out += struct.pack("<Q", points)
        for p in range(points):
            out += struct.pack("<ddq", 10.0 * p, 5.0 * p, p - 1)
    path.write_bytes(out)


def test_colmap_model_txt_bin_and_folder(tmp_path, rng):
    tr = random_traj(rng, 12)
    names = [f"seq-01/frame-{k:06d}.color.png" for k in range(len(tr))]
    q, t = world_to_camera(tr)
    order = rng.permutation(len(tr))                    # COLMAP's order is its image ids
    txt = tmp_path / "txt" / "images.txt"
    txt.parent.mkdir()
    colmap_model.write_images_txt(txt, colmap_model.ImageRecords(
        [names[k] for k in order], q[order], t[order], []))
    # a points line that is not empty, for the reader's pairing of lines
    lines = txt.read_text().splitlines()
    lines[4] = "1.5 2.5 -1 3.5 4.5 17"
    txt.write_text("\n".join(lines) + "\n")
    binf = tmp_path / "bin" / "images.bin"
    binf.parent.mkdir()
    write_images_bin(binf, [names[k] for k in order], q[order], t[order])
    for p in (txt, binf, txt.parent, binf.parent):
        assert detect_format(p) == "colmap-model"
        got = read_trajectory(p)
        assert got.names == names                     # sorted by frame
        np.testing.assert_allclose(got.R, tr.R, atol=1e-9)
        np.testing.assert_allclose(got.t, tr.t, atol=1e-9)
        np.testing.assert_allclose(got.timestamps, 1e4 + np.arange(len(tr)) / 30.0)  # seq 1


def test_colmap_bin_truncated_and_trailing_bytes(tmp_path, rng):
    tr = random_traj(rng, 4)
    q, t = world_to_camera(tr)
    p = tmp_path / "images.bin"
    write_images_bin(p, [f"frame-{k}.png" for k in range(4)], q, t)
    data = p.read_bytes()
    p.write_bytes(data[:-30])
    with pytest.raises(InputError, match="truncated COLMAP images.bin"):
        read_trajectory(p)
    p.write_bytes(data + b"xx")
    with pytest.raises(InputError, match="2 bytes after the last image record"):
        read_trajectory(p)
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 0 1\n\n")
    with pytest.raises(InputError, match="images.txt:1: expected IMAGE_ID"):
        read_trajectory(tmp_path / "images.txt")


def test_cambridge_names_sorted_and_split_into_sequences(tmp_path, rng):
    tr = random_traj(rng, 6)
    q, t = world_to_camera(tr)
    names = ["seq3/frame00002.png", "seq2/frame00010.png", "seq2/frame00001.png",
             "seq3/frame00001.png", "seq2/frame00002.png", "seq3/frame00010.png"]
    lines = [f"{n} " + " ".join(f"{x:.12f}" for x in (*qq, *tt)) for n, qq, tt in
             zip(names, q, t)]
    p = tmp_path / "cambridge.txt"
    p.write_text("\n".join(lines) + "\n")
    got = read_colmap_list(p)
    want = sorted(names, key=lambda n: (int(n[3]), int(n.split("frame")[1][:5])))
    assert got.names == want
    assert got.segments.tolist() == [2, 2, 2, 3, 3, 3]
    assert got.segment_starts().tolist() == [True, False, False, True, False, False]
    k = names.index("seq2/frame00010.png")                 # its pose follows its name
    j = got.names.index("seq2/frame00010.png")
    np.testing.assert_allclose(got.t[j], tr.t[k], atol=1e-9)
