"""Trajectory file formats: round trips, evo reading what we write, and every bad-input case."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hybridloc.errors import InputError
from hybridloc.io.trajectory import (
    Trajectory,
    associate,
    detect_format,
    format_tum,
    read_7scenes_folder,
    read_colmap_list,
    read_npy,
    read_trajectory,
    read_tum,
    write_colmap_list,
    write_npy,
    write_tum,
)
from hybridloc.lie import geometry as G


def random_traj(rng, n=40, t0=1305031229.7282):
    xi = rng.normal(scale=0.8, size=(n, 6))
    R, t = G.se3_exp(xi)
    ts = t0 + np.cumsum(rng.uniform(0.02, 0.1, n))
    return Trajectory(ts, R, t)


def test_tum_round_trip_exact_to_printed_precision(tmp_path, rng):
    tr = random_traj(rng)
    p = write_tum(tmp_path / "a.txt", tr)
    back = read_tum(p)
    assert np.abs(back.t - tr.t).max() <= 0.5e-9 + 1e-15
    assert np.abs(back.timestamps - tr.timestamps).max() <= 0.5e-6
    assert np.abs(back.R - tr.R).max() < 1e-8
    # text is a fixed point: reading and writing again prints the same characters
    assert format_tum(back) == p.read_text()


def test_evo_reads_what_we_write(tmp_path, rng):
    from evo.tools import file_interface
    tr = random_traj(rng)
    p = write_tum(tmp_path / "a.txt", tr)
    ev = file_interface.read_tum_trajectory_file(str(p))
    assert np.abs(ev.positions_xyz - tr.t).max() < 1e-9
    assert np.abs(ev.timestamps - tr.timestamps).max() < 1e-6
    Rev = np.array([T[:3, :3] for T in ev.poses_se3])
    assert np.abs(Rev - tr.R).max() < 1e-8


def test_npy_floor_data(floor_dir, tmp_path):
    tr = read_npy(floor_dir / "groundtruth.npy")
    T = np.load(floor_dir / "groundtruth.npy")
    assert len(tr) == 50 and np.array_equal(tr.matrices(), T)
    assert np.array_equal(read_npy(write_npy(tmp_path / "g.npy", tr)).matrices(), T)
    assert detect_format(floor_dir / "fused.npy") == "npy"


def test_colmap_list_is_world_to_camera(sevenscenes_dir, tmp_path):
    p = sevenscenes_dir / "groundtruth" / "heads_test.txt"
    tr = read_colmap_list(p)
    assert len(tr) == 1000 and detect_format(p) == "colmap"
    # first line by hand: p_cam = R(q) p_world + t  =>  camera centre = -R^T t
    first = next(line for line in p.read_text().splitlines() if line.strip())
    f = first.split()
    Rcw = G.quat_wxyz_to_matrix(np.array([float(x) for x in f[1:5]]))
    c = -Rcw.T @ np.array([float(x) for x in f[5:8]])
    k = tr.names.index(f[0])
    assert np.allclose(tr.t[k], c) and np.allclose(tr.R[k], Rcw.T)
    # sorted in time within a sequence, segments from seq-XX
    assert np.all(np.diff(tr.timestamps) > 0) and set(tr.segments) == {1}
    back = read_colmap_list(write_colmap_list(tmp_path / "c.txt", tr))
    assert np.abs(back.t - tr.t).max() < 1e-8 and back.names == tr.names


def test_colmap_extra_columns_and_segments(sevenscenes_dir):
    tr = read_colmap_list(sevenscenes_dir / "estimates" / "chess_dsac_rgb.txt")  # 10 columns
    assert len(tr) == 2000 and len(np.unique(tr.segments)) == 2
    assert tr.segment_starts().sum() == 2


def test_7scenes_folder(tmp_path, rng):
    tr = random_traj(rng, 6)
    for k in range(6):
        d = tmp_path / f"seq-0{1 + k // 3}"
        d.mkdir(exist_ok=True)
        np.savetxt(d / f"frame-{k % 3:06d}.pose.txt", tr.matrices()[k])
    back = read_7scenes_folder(tmp_path)
    assert np.allclose(back.matrices(), tr.matrices()) and list(back.segments) == [1, 1, 1, 2, 2, 2]
    assert detect_format(tmp_path) == "7scenes"
    one = read_trajectory(tmp_path / "seq-01" / "frame-000001.pose.txt")
    assert np.allclose(one.matrices()[0], tr.matrices()[1])


def test_association_matches_evo(rng):
    from evo.core import sync
    from evo.core.trajectory import PoseTrajectory3D
    a = random_traj(rng, 80)
    b_ts = np.sort(a.timestamps + rng.normal(scale=0.006, size=80))[5:70]
    b = Trajectory(b_ts, a.R[5:70], a.t[5:70])
    i, j = associate(a.timestamps, b.timestamps, max_diff=0.01)

    def evo_traj(t):
        return PoseTrajectory3D(t.t, G.matrix_to_quat_wxyz(t.R), t.timestamps)
    ea, eb = sync.associate_trajectories(evo_traj(a), evo_traj(b), max_diff=0.01)
    assert np.array_equal(a.timestamps[i], ea.timestamps)
    assert np.array_equal(b.timestamps[j], eb.timestamps)


# ------------------------------------------------------------------------------ bad input

BAD_TUM = {
    "too few columns": "0.0 1 2 3 0 0 0\n",
    "not a number": "0.0 1 2 x 0 0 0 1\n",
    "not finite": "0.0 1 2 nan 0 0 0 1\n",
    "zero norm": "0.0 1 2 3 0 0 0 0\n",
    "empty file": "# only a comment\n\n",
    "duplicate timestamp": "1.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n",
    "decreasing timestamp": "2.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n",
    "too many columns": "0.0 1 2 3 0 0 0 1 5\n",
}


@pytest.mark.parametrize("what", sorted(BAD_TUM))
def test_tum_bad_input_names_file_and_line(tmp_path, what):
    p = tmp_path / "bad.txt"
    p.write_text("# header\n" + BAD_TUM[what])
    with pytest.raises(InputError) as e:
        read_tum(p)
    msg = str(e.value)
    assert str(p) in msg and what in msg
    if what != "empty file":
        assert e.value.line is not None and f"{p}:{e.value.line}" in msg


def test_npy_bad_input(tmp_path):
    cases = {"not (N, 4, 4)": np.zeros((3, 3, 3)), "empty": np.zeros((0, 4, 4)),
             "NaN": np.full((2, 4, 4), np.nan)}
    T = np.tile(np.eye(4), (3, 1, 1))
    T[1, :3, :3] *= 1.01
    cases["not orthonormal"] = T
    T2 = np.tile(np.eye(4), (2, 1, 1))
    T2[1, 3, 0] = 1
    cases["last row"] = T2
    for what, arr in cases.items():
        p = tmp_path / "x.npy"
        np.save(p, arr)
        with pytest.raises(InputError, match=what.replace("(", r"\(").replace(")", r"\)")):
            read_npy(p)
    # projection only when asked
    np.save(tmp_path / "y.npy", T)
    R = read_npy(tmp_path / "y.npy", project=True).R
    assert np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max() < 1e-12
    with pytest.raises(InputError, match="file not found"):
        read_trajectory(tmp_path / "missing.txt")


def test_colmap_bad_input(tmp_path):
    p = tmp_path / "c.txt"
    p.write_text("a 1 0 0 0 0 0 0\na 1 0 0 0 0 0 0\n")
    with pytest.raises(InputError, match="duplicate image name"):
        read_colmap_list(p)
    p.write_text("a 1 0 0\n")
    with pytest.raises(InputError, match="too few columns"):
        read_colmap_list(p)


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet=st.sampled_from(list("0123456789.-+eE #\nnaif,x \t")), max_size=200))
def test_tum_parser_fuzz_parses_or_raises_input_error(tmp_path_factory, text):
    p = tmp_path_factory.mktemp("fz") / "f.txt"
    p.write_text(text)
    try:
        tr = read_tum(p)
    except InputError:
        return
    assert len(tr) > 0 and np.isfinite(tr.t).all() and np.isfinite(tr.R).all()
    assert np.all(np.diff(tr.timestamps) > 0)


VALID_TUM = ["1305031102.175304 1.3 0.62 1.61 0.6574 0.6126 -0.2949 -0.3248",
             "1305031102.211214 1.31 0.63 1.62 0.6579 0.6123 -0.2941 -0.3245"]


@settings(max_examples=200, deadline=None)
@given(bom=st.booleans(), newline=st.sampled_from(["\n", "\r\n", "\r"]),
       comments=st.lists(st.sampled_from(["# tum", "#", "# timestamp tx ty tz qx qy qz qw"]),
                         max_size=2),
       noise=st.text(alphabet=st.sampled_from(list("0123456789.-e ,#\r\n\ufeff")), max_size=40))
def test_detection_reads_tum_whatever_the_bom_and_line_ends(tmp_path_factory, bom, newline,
                                                            comments, noise):
    """A TUM file with or without a UTF-8 byte order mark, with \\n, \\r\\n or \\r line ends and
    comment lines is detected as TUM and read to the same poses; appended noise is either
    read or refused with an InputError (never a traceback, never another format silently)."""
    d = tmp_path_factory.mktemp("det")
    text = newline.join(comments + VALID_TUM) + newline
    p = d / "t.txt"
    p.write_bytes((b"\xef\xbb\xbf" if bom else b"") + text.encode())
    assert detect_format(p) == "tum"
    tr = read_trajectory(p)
    np.testing.assert_allclose(tr.timestamps, [1305031102.175304, 1305031102.211214])
    q = d / "n.txt"
    q.write_bytes((b"\xef\xbb\xbf" if bom else b"") + (text + noise).encode())
    try:
        fmt = detect_format(q)
        read_trajectory(q)
    except InputError:
        return
    assert fmt in ("tum", "colmap")


def test_fill_missing_takes_the_last_valid_pose():
    from hybridloc.io.trajectory import fill_missing
    R = np.stack([G.so3_exp(np.array([0.0, 0.0, a])) for a in range(5)])
    t = np.arange(15.0).reshape(5, 3)
    valid = np.array([False, True, False, False, True])
    R2, t2 = fill_missing(R, t, valid)
    assert np.array_equal(t2[:, 0], t[[1, 1, 1, 1, 4], 0]) and np.array_equal(R2[3], R[1])


def test_a_multi_sequence_name_list_reads_back_from_the_tum_file_it_writes(tmp_path):
    """7-Scenes chess has two test sequences: their times increase over the whole stream (the
    second starts SEQUENCE_SPAN after the first), so the TUM file a run writes reads back with
    the same poses, times and sequences, and evo (which skips the segment comments) reads and
    associates it."""
    from conftest import shared
    from evo.core import sync
    from evo.tools import file_interface

    from hybridloc.io.trajectory import SEQUENCE_SPAN, read_trajectory, write_tum
    gt = read_trajectory(shared("7scenes_relocalizer_estimates", "groundtruth", "chess_test.txt"))
    assert len(np.unique(gt.segments)) == 2 and (np.diff(gt.timestamps) > 0).all()
    first = gt.timestamps[gt.segments == gt.segments[0]]
    assert gt.timestamps[len(first)] - first[0] >= SEQUENCE_SPAN - 1e-9
    write_tum(tmp_path / "gt.txt", gt)
    back = read_trajectory(tmp_path / "gt.txt")
    np.testing.assert_allclose(back.timestamps, gt.timestamps, atol=1e-6)
    np.testing.assert_allclose(back.t, gt.t, atol=1e-9)
    assert np.array_equal(back.segments, gt.segments)        # the '# segment N' comments
    a = file_interface.read_tum_trajectory_file(str(tmp_path / "gt.txt"))
    b, c = sync.associate_trajectories(a, a, max_diff=0.01)
    assert b.num_poses == len(gt) == c.num_poses
