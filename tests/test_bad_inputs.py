"""Every class of bad input or misuse (issue 17), one row each: the command, the expected exit
code and the message; no row may end in a traceback, a hang or a half-written output."""
from __future__ import annotations

import json
import os
import stat

import cv2
import numpy as np
import pytest
from conftest import shared

from hybridloc.cli.main import main
from hybridloc.io.trajectory import read_npy, write_tum


@pytest.fixture
def floor():
    d = shared("floor_cnn_estimates")
    return {"fused": str(d / "fused.npy"), "unfused": str(d / "unfused.npy"),
            "gt": str(d / "groundtruth.npy")}


def _tum(path, traj):
    write_tum(path, traj)
    return str(path)


def _model_with(tmp, what: str) -> tuple[str, str]:
    """A query folder of one 32x32 image and a model folder whose ``what`` is broken."""
    q = tmp / "query"
    (q / "rgb").mkdir(parents=True)
    cv2.imwrite(str(q / "rgb" / "0.png"), np.zeros((32, 32, 3), np.uint8))
    (q / "rgb.txt").write_text("0.0 rgb/0.png\n")
    (q / "groundtruth.txt").write_text("0.0 0 0 0 0 0 0 1\n")
    (q / "calibration.txt").write_text("30 30 15.5 15.5\n")
    m = tmp / "model"
    m.mkdir()
    from hybridloc.frontends.cnn.descriptor import NetConfig
    from hybridloc.frontends.cnn.training import MODEL_FORMAT
    (m / "model.json").write_text(json.dumps({"format": MODEL_FORMAT,
                                              "net": NetConfig(width=0.125).to_dict(),
                                              "data": str(q)}))
    np.savez(m / "database.npz", descriptors=np.zeros((1, 128)), timestamps=np.zeros(1),
             R=np.eye(3)[None], t=np.zeros((1, 3)), names=np.array(["rgb/0.png"]))
    (m / "checkpoint.pt").write_bytes(b"not a checkpoint")
    if what == "model.json":
        (m / "model.json").write_text("{")
    return str(q), str(m)


def case(tmp, floor, name):
    """(argv, expected exit code, message regex) of one row."""
    run = ["run", "--particles", "100", "--backend", "none", "--quiet"]
    fused = ["--fused", floor["fused"], "--groundtruth", floor["gt"]]
    out = ["--out", str(tmp / "out")]
    gt = read_npy(floor["gt"])
    if name == "out is a file":
        (tmp / "f").write_text("x")
        return run + fused + ["--out", str(tmp / "f")], 2, "is a file or lies under a file"
    if name == "out under a file":
        (tmp / "f").write_text("x")
        return run + fused + ["--out", str(tmp / "f" / "o")], 2, "lies under a file"
    if name == "out holds an input":
        d = tmp / "o"
        d.mkdir()
        g = _tum(d / "gt.txt", gt)
        return run + ["--fused", floor["fused"], "--groundtruth", g, "--out", str(d)], 2, \
            "holds an input of this run"
    if name == "out not empty":
        (tmp / "out").mkdir()
        (tmp / "out" / "notes.txt").write_text("mine")
        return run + fused + out + ["--overwrite"], 2, "holds no config.toml"
    if name == "seed -1":
        return run + fused + out + ["--seed", "-1"], 2, "seed = -1"
    if name == "motion rot std nan":
        return run + fused + out + ["--motion", "constant-velocity", "--motion-rot-std",
                                    "nan"], 2, r"\[motion\] rot_std = nan"
    if name == "motion rot std negative":
        return run + fused + out + ["--motion-rot-std", "-1"], 2, r"rot_std = -1.0"
    if name == "huge ground truth under oracle":
        g = gt.subset(np.arange(len(gt)))
        g.t[5] = 1e30
        return run + ["--fused", floor["fused"], "--groundtruth", _tum(tmp / "g.txt", g),
                      "--motion", "oracle"] + out, 2, "beyond 1e\\+09 m"
    if name == "npy of strings":
        np.save(tmp / "s.npy", np.array([["a"] * 4] * 4, dtype=str)[None].repeat(3, 0))
        return run + ["--measurements", str(tmp / "s.npy"), "--groundtruth", floor["gt"]] + \
            out, 2, "array of <U1, expected numbers"
    if name == "text named npy":
        (tmp / "t.npy").write_text("0 0 0 0 0 0 0 1\n")
        return run + ["--measurements", str(tmp / "t.npy")] + out, 2, "not a .npy file"
    if name == "named pipe":
        os.mkfifo(tmp / "p.txt")
        return run + ["--measurements", str(tmp / "p.txt")] + out, 2, "not a regular file"
    if name == "feed unfused without unfused":
        return run + fused + out + ["--feed", "unfused"], 2, "feed 'unfused' needs --unfused"
    if name == "unmatched above the limit":
        half = gt.subset(np.arange(len(gt) // 2))
        return run + ["--measurements", _tum(tmp / "m.txt", read_npy(floor["fused"])),
                      "--groundtruth", _tum(tmp / "h.txt", half)] + out, 2, \
            r"25 of 50 measurements \(50.0%\) dropped.*above --max-unmatched 0.1"
    if name == "corrupt checkpoint":
        q, m = _model_with(tmp, "checkpoint.pt")
        return ["run", "--images", q, "--model", m, "--quiet"] + out, 2, \
            "checkpoint.pt: not a weights-only checkpoint"
    if name == "corrupt model.json":
        q, m = _model_with(tmp, "model.json")
        return ["run", "--images", q, "--model", m, "--quiet"] + out, 2, \
            "model.json: not a readable JSON file"
    if name == "train batch 0":
        return ["train", "--data", str(tmp), "--out", str(tmp / "m"), "--batch", "0",
                "--quiet"], 2, "--batch >= 1"
    if name == "train lr nan":
        return ["train", "--data", str(tmp), "--out", str(tmp / "m"), "--lr", "nan",
                "--quiet"], 2, "lr = nan"
    if name == "synth huge size":
        return ["synth", "--out", str(tmp / "s"), "--size", "100000x100000", "--quiet"], 2, \
            "at most 16777216 pixels"
    if name == "synth negative noise":
        return ["synth", "--out", str(tmp / "s"), "--noise", "-1", "--quiet"], 2, "noise = -1"
    if name == "evaluate json to a folder":
        return ["evaluate", "--estimate", floor["fused"], "--groundtruth", floor["gt"],
                "--json", str(tmp), "--quiet"], 2, "--json names a folder"
    if name == "sim3 on 2 frames":
        two = gt.subset([0, 1])
        e = _tum(tmp / "e.txt", two)
        return ["evaluate", "--estimate", e, "--groundtruth", _tum(tmp / "g.txt", two),
                "--alignment", "sim3", "--quiet"], 2, "needs at least 3 frames, got 2"
    if name == "demo runs 0":
        return ["demo", "--poses-only", "--runs", "0", "--out", str(tmp / "d"), "--quiet"], 2, \
            "--runs >= 1"
    if name == "config of the wrong type":
        (tmp / "c.toml").write_text('[motion]\ncv_adaptive = "false"\n')
        return run + fused + out + ["--config", str(tmp / "c.toml")], 2, \
            "cv_adaptive = 'false': expected bool"
    raise KeyError(name)


ROWS = ["out is a file", "out under a file", "out holds an input", "out not empty", "seed -1",
        "motion rot std nan", "motion rot std negative", "huge ground truth under oracle",
        "npy of strings", "text named npy", "named pipe", "feed unfused without unfused",
        "unmatched above the limit", "corrupt checkpoint", "corrupt model.json",
        "train batch 0", "train lr nan", "synth huge size", "synth negative noise",
        "evaluate json to a folder", "sim3 on 2 frames", "demo runs 0",
        "config of the wrong type"]


@pytest.mark.parametrize("name", ROWS)
def test_bad_input_is_refused_in_one_line(name, tmp_path, floor, capsys):
    argv, code, message = case(tmp_path, floor, name)
    before = {p.name for p in tmp_path.iterdir()}
    assert main(argv) == code
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    last = err.splitlines()[-1]
    assert last.startswith("hybridloc ") and ": error: " in last, err
    import re
    assert re.search(message, last), last
    # nothing half-written: no output folder, no staging folder left beside it
    after = {p.name for p in tmp_path.iterdir()}
    new = after - before
    assert not any(n.startswith(".out.partial") for n in after), after
    if name not in ("out holds an input", "out not empty"):
        assert "out" not in new, new


def test_overwrite_replaces_an_earlier_output_whole(tmp_path, floor):
    out = tmp_path / "out"
    base = ["run", "--fused", floor["fused"], "--groundtruth", floor["gt"], "--particles", "100",
            "--backend", "none", "--quiet", "--out", str(out)]
    assert main(base + ["--runs", "2"]) == 0
    assert (out / "run_001").exists()
    assert main(base) == 2                                   # not without --overwrite
    assert (out / "run_001").exists()                         # the earlier output untouched
    assert main(base + ["--overwrite", "--seed", "5"]) == 0
    assert not (out / "run_001").exists()                     # no stale run of the old config
    assert json.loads((out / "metrics.json").read_text())["runs"][0]["seed"] == 5
    assert not list(tmp_path.glob(".out.*"))


def test_outputs_have_the_usual_permissions(tmp_path, floor):
    old = os.umask(0o022)
    try:
        assert main(["run", "--fused", floor["fused"], "--groundtruth", floor["gt"],
                     "--particles", "100", "--backend", "none", "--quiet", "--out",
                     str(tmp_path / "out")]) == 0
    finally:
        os.umask(old)
    for f in ("metrics.json", "config.toml", "run_000/pf.txt"):
        assert stat.S_IMODE((tmp_path / "out" / f).stat().st_mode) == 0o644, f


def test_unmatched_below_the_limit_warns(tmp_path, floor, caplog):
    gt = read_npy(floor["gt"])
    write_tum(tmp_path / "g.txt", gt.subset(np.arange(46)))
    assert main(["run", "--fused", floor["fused"], "--groundtruth", str(tmp_path / "g.txt"),
                 "--particles", "100", "--backend", "none", "--quiet", "--out",
                 str(tmp_path / "out")]) == 0
    assert "4 of 50 measurements (8.0%) dropped" in caplog.text      # logged (stderr)


def test_byte_order_mark_and_crlf_read_as_plain_tum(tmp_path, floor):
    gt = read_npy(floor["gt"])
    plain = tmp_path / "plain.txt"
    write_tum(plain, gt)
    marked = tmp_path / "marked.txt"
    marked.write_bytes(b"\xef\xbb\xbf" + plain.read_bytes().replace(b"\n", b"\r\n"))
    from hybridloc.io.trajectory import detect_format, read_trajectory
    assert detect_format(marked) == "tum"
    a, b = read_trajectory(plain), read_trajectory(marked)
    assert np.array_equal(a.t, b.t) and np.array_equal(a.R, b.R)


def test_euroc_is_read_as_euroc_not_as_tum(tmp_path, floor):
    """An EuRoC data.csv (nanosecond stamps, w-first quaternions) gives the same poses as the
    TUM file of the same trajectory (it used to be read as TUM, 172 degrees wrong)."""
    gt = read_npy(floor["gt"])
    from hybridloc.io.trajectory import read_trajectory
    from hybridloc.lie.geometry import matrix_to_quat_xyzw
    q = matrix_to_quat_xyzw(gt.R)
    lines = ["#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],"
             "q_RS_y [],q_RS_z []"]
    for k in range(len(gt)):
        ns = 1403636579758555392 + k * 50_000_000
        lines.append(",".join([str(ns)] + [repr(float(x)) for x in gt.t[k]] +
                              [repr(float(q[k, 3]))] + [repr(float(x)) for x in q[k, :3]]))
    (tmp_path / "data.csv").write_text("\n".join(lines) + "\n")
    e = read_trajectory(tmp_path / "data.csv")
    assert np.allclose(e.t, gt.t) and np.allclose(e.R, gt.R, atol=1e-12)
    assert np.allclose(np.diff(e.timestamps), 0.05)


@pytest.mark.slow
def test_a_run_failing_midway_leaves_nothing(tmp_path, floor, monkeypatch, capsys):
    """The smoother fails at frame 20 of the first run (as gtsam does on an indeterminate
    system): exit 2 with the frame named in one line, no output folder and no staging."""
    from hybridloc.backends.isam2 import SlidingWindowISAM2
    from hybridloc.errors import BackendError
    add = SlidingWindowISAM2.add

    def failing(self, *a, **k):
        if len(self.buffer) == 20:
            raise BackendError("iSAM2 could not solve: indeterminate linear system", frame=20)
        return add(self, *a, **k)
    monkeypatch.setattr(SlidingWindowISAM2, "add", failing)
    out = tmp_path / "out"
    assert main(["run", "--fused", floor["fused"], "--groundtruth", floor["gt"], "--particles",
                 "100", "--backend", "isam2", "--quiet", "--out", str(out)]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith("hybridloc run: error: frame 20: iSAM2 could not solve"), last
    assert not list(tmp_path.iterdir())


def test_out_of_memory_is_one_line_and_leaves_nothing(tmp_path, floor):
    """10^7 particles under a 3 GiB address-space limit: exit 2, one line, no output."""
    import resource
    import subprocess
    import sys

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (3 * 2 ** 30, 3 * 2 ** 30))
    res = subprocess.run([sys.executable, "-m", "hybridloc.cli.main", "run", "--fused",
                          floor["fused"], "--motion", "constant-velocity", "--particles",
                          "10000000", "--backend", "none", "--quiet", "--out",
                          str(tmp_path / "out")], preexec_fn=limit, capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.strip().splitlines()[-1].startswith("hybridloc run: error: out of memory")
    assert not list(tmp_path.iterdir())


def test_interrupted_overwrite_keeps_the_earlier_output_whole(tmp_path, floor, monkeypatch):
    """A rerun with --overwrite interrupted before its first run is written leaves the earlier
    output as it was (no config.toml of the new run beside the old metrics) and no staging."""
    out = tmp_path / "out"
    base = ["run", "--fused", floor["fused"], "--groundtruth", floor["gt"], "--particles", "100",
            "--backend", "none", "--quiet", "--out", str(out)]
    assert main(base + ["--seed", "3"]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    from hybridloc.app.localizer import Localizer

    def interrupted(self, *a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(Localizer, "finish", interrupted)
    assert main(base + ["--seed", "7", "--overwrite"]) == 130
    after = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    assert after == before
    assert not list(tmp_path.glob(".out.*"))


def test_unreadable_input_is_one_line(tmp_path, floor, capsys, monkeypatch):
    """A file that cannot be read (permission denied; root reads everything, so the error is
    raised by hand where the reader opens it) ends in one line naming it."""
    import pathlib
    real = pathlib.Path.read_text
    target = tmp_path / "m.txt"
    write_tum(target, read_npy(floor["fused"]))

    def denied(self, *a, **k):
        if self == target:
            raise PermissionError(13, "Permission denied", str(self))
        return real(self, *a, **k)
    monkeypatch.setattr(pathlib.Path, "read_text", denied)
    assert main(["run", "--measurements", str(target), "--motion", "constant-velocity",
                 "--backend", "none", "--quiet", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"hybridloc run: error: {target}: Permission denied"


def test_oracle_motion_refuses_nan_ground_truth_by_frame(floor):
    from hybridloc.errors import InputError
    from hybridloc.frontends.pf.motion import OracleMotion
    gt = read_npy(floor["gt"])
    gt.t[7, 1] = np.nan
    with pytest.raises(InputError, match="frame 7: ground truth has NaN or inf"):
        OracleMotion(gt)
