"""End-to-end tests of ``hybridloc run``, ``evaluate`` and ``demo``: the files exist, parse, hold
the numbers the library API gives for the same input; error paths exit with code 2."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hybridloc.app import config as config_mod
from hybridloc.app.config import BackendConfig, FilterConfig, InputConfig, MotionConfig, RunConfig
from hybridloc.app.experiment import decide_prior_noise, resolve_config
from hybridloc.app.pipeline import evaluate, run_pipeline
from hybridloc.app.registry import make_backends, make_frontend, prior_model
from hybridloc.app.sources import FileMeasurements, make_motion
from hybridloc.cli.main import main
from hybridloc.errors import ConfigError
from hybridloc.io.trajectory import read_tum

STATS = {"min", "max", "mean", "var", "median", "rmse"}


def check_schema(doc: dict, streams: set[str]) -> None:
    assert set(doc) >= {"runs", "table1", "timings_ms_per_frame"}
    for run in doc["runs"]:
        assert isinstance(run["seed"], int)
        assert set(run["streams"]) == streams
        for s in run["streams"].values():
            for k in ("translation", "rotation", "rotation_deg"):
                assert set(s[k]) == STATS and all(np.isfinite(list(s[k].values())))
            assert "ate" in s and "rpe" in s and s["ate"]["translation"]["rmse"] > 0
            assert set(s["recall"]) == {"1cm_1deg", "2cm_2deg", "5cm_5deg", "10cm_5deg",
                                        "25cm_2deg"}
            assert all(0 <= v <= 1 for v in s["recall"].values())
    for row, v in doc["table1"].items():
        assert set(v) == {"min", "max", "mean", "var"}, row
    # every stage that ran was timed (a stage left out of the timing reads 0)
    assert "pf" in doc["timings_ms_per_frame"]
    assert all(v > 0 for v in doc["timings_ms_per_frame"].values())
    lat = doc["latency_ms"]
    assert all(lat[k]["p50"] <= lat[k]["p95"] <= lat[k]["max"] for k in lat)
    assert lat["total"]["max"] >= lat["filter"]["max"]


def test_run_on_floor_matches_library_api(floor_dir, tmp_path, capsys):
    out = tmp_path / "out"
    args = ["run", "--fused", str(floor_dir / "fused.npy"), "--unfused",
            str(floor_dir / "unfused.npy"), "--groundtruth", str(floor_dir / "groundtruth.npy"),
            "--motion", "oracle", "--preset", "paper", "--particles", "200", "--backend",
            "isam2,batch", "--runs", "2", "--seed", "3", "--out", str(out), "--quiet"]
    assert main(args) == 0
    doc = json.loads((out / "metrics.json").read_text())
    names = {"unfused", "fused", "pf", "isam2_causal", "isam2_lagged", "isam2_smoothed", "batch"}
    check_schema(doc, names)
    assert [r["seed"] for r in doc["runs"]] == [3, 4] and doc["complete"]
    assert {"unfused.translation", "fused.rotation", "pf_upper.translation",
            "pf_lower.rotation"} <= set(doc["table1"])
    for f in ("report.md", "config.toml", "errors_per_frame.png", "trajectory_3d.png",
              "trajectory_top.png", "trajectory_zoom.png", "error_distributions.png",
              "groundtruth.txt"):
        assert (out / f).stat().st_size > 0, f
    # the same through the library API
    cfg = RunConfig(InputConfig(fused=str(floor_dir / "fused.npy"),
                                unfused=str(floor_dir / "unfused.npy"),
                                groundtruth=str(floor_dir / "groundtruth.npy")),
                    MotionConfig("oracle"), FilterConfig("paper", {"n_particles": 200}),
                    BackendConfig(["isam2", "batch"]))
    cfg = resolve_config(cfg)
    stream = FileMeasurements(cfg.input).load()
    cfg = decide_prior_noise(cfg, stream)             # oracle: measurement priors, measured
    r = run_pipeline(stream, make_motion(cfg.motion, stream), make_frontend(cfg),
                     make_backends(cfg), seed=4, priors=cfg.backend.priors,
                     prior_model=prior_model(cfg.backend))
    ev = evaluate(r)
    for name in names:
        assert doc["runs"][1]["streams"][name]["translation"]["mean"] == \
            pytest.approx(ev[name]["translation"]["mean"], rel=1e-12)
    pf = read_tum(out / "run_001" / "pf.txt")
    assert np.abs(pf.t - r.streams["pf"].trajectory.t).max() < 1e-8
    assert np.load(out / "run_001" / "pf_cov.npy").shape == (50, 6, 6)
    # the config printed back runs again to the same numbers
    out2 = tmp_path / "again"
    assert main(["run", "--config", str(out / "config.toml"), "--out", str(out2), "--quiet"]) == 0
    doc2 = json.loads((out2 / "metrics.json").read_text())
    assert doc2["runs"] == doc["runs"]


def test_evo_reads_outputs(floor_dir, tmp_path):
    out = tmp_path / "o"
    assert main(["run", "--measurements", str(floor_dir / "fused.npy"), "--groundtruth",
                 str(floor_dir / "groundtruth.npy"), "--backend", "none", "--out", str(out),
                 "--quiet"]) == 0
    from evo.tools import file_interface
    for f in ("groundtruth.txt", "run_000/pf.txt", "run_000/measurements.txt"):
        assert file_interface.read_tum_trajectory_file(str(out / f)).num_poses == 50
    evo_ape = Path(sys.executable).parent / "evo_ape"
    if evo_ape.exists():
        res = subprocess.run([str(evo_ape), "tum", str(out / "groundtruth.txt"),
                              str(out / "run_000" / "pf.txt")], capture_output=True, text=True)
        assert res.returncode == 0, res.stderr
        doc = json.loads((out / "metrics.json").read_text())
        rmse = doc["runs"][0]["streams"]["pf"]["ate"]["translation"]["rmse"]
        assert f"{rmse:.6f}"[:7] in res.stdout


def test_run_on_7scenes_stream(sevenscenes_dir, tmp_path):
    out = tmp_path / "h"
    assert main(["run", "--measurements", str(sevenscenes_dir / "estimates" / "heads_as.txt"),
                 "--groundtruth", str(sevenscenes_dir / "groundtruth" / "heads_test.txt"),
                 "--motion", "constant-velocity", "--particles", "200", "--backend", "isam2",
                 "--out", str(out), "--quiet"]) == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["info"]["frames"] == 1000
    # the same through the library API (the stream has a 14-frame consistent error burst near
    # frame 300 that any filter follows, so no worst-frame property is asserted here)
    cfg = RunConfig(InputConfig(measurements=str(sevenscenes_dir / "estimates" / "heads_as.txt"),
                                groundtruth=str(sevenscenes_dir / "groundtruth" /
                                                "heads_test.txt")),
                    MotionConfig("constant-velocity"),
                    FilterConfig("default", {"n_particles": 200}),
                    BackendConfig(["isam2"]))
    cfg = resolve_config(cfg)          # constant velocity: zero-acceleration graph, update priors
    assert (cfg.backend.motion_factors, cfg.backend.priors, cfg.backend.robust) == \
        ("constant-velocity", "update", "huber")
    stream = FileMeasurements(cfg.input).load()
    r = run_pipeline(stream, make_motion(cfg.motion, stream), make_frontend(cfg),
                     make_backends(cfg), seed=0, priors=cfg.backend.priors)
    ev = evaluate(r)
    for name in ("measurements", "pf", "isam2_lagged"):
        assert doc["runs"][0]["streams"][name]["translation"]["mean"] == \
            pytest.approx(ev[name]["translation"]["mean"], rel=1e-12)
    raw = doc["runs"][0]["streams"]["measurements"]["translation"]
    # smoothing must not make the stream worse (measured: 0.90 of the raw mean)
    assert doc["runs"][0]["streams"]["isam2_lagged"]["translation"]["mean"] < raw["mean"]


def test_evaluate_command(floor_dir, tmp_path, capsys):
    j = tmp_path / "e.json"
    assert main(["evaluate", "--estimate", str(floor_dir / "unfused.npy"), "--groundtruth",
                 str(floor_dir / "groundtruth.npy"), "--json", str(j)]) == 0
    res = json.loads(j.read_text())
    from hybridloc.evaluation.metrics import paper_statistics
    from hybridloc.io.trajectory import read_npy
    ref = paper_statistics(read_npy(floor_dir / "unfused.npy"), read_npy(floor_dir /
                                                                         "groundtruth.npy"))
    assert res["translation"]["mean"] == pytest.approx(ref["translation"]["mean"], rel=1e-12)
    assert "ATE" in capsys.readouterr().out


def test_evaluate_several_estimates_equals_the_run(floor_dir, tmp_path, capsys):
    """evaluate over a run's TUM files (and their sidecar covariances) gives the run's own
    metrics.json figures, one CSV row per estimate."""
    import csv
    out = tmp_path / "run"
    assert main(["run", "--fused", str(floor_dir / "fused.npy"), "--groundtruth",
                 str(floor_dir / "groundtruth.npy"), "--backend", "isam2", "--out", str(out),
                 "--quiet"]) == 0
    doc = json.loads((out / "metrics.json").read_text())["runs"][0]["streams"]
    names = ["pf", "isam2_causal"]
    assert main(["evaluate", "--estimate", *[str(out / "run_000" / f"{n}.txt") for n in names],
                 "--groundtruth", str(out / "groundtruth.txt"), "--csv", str(tmp_path / "e.csv"),
                 "--json", str(tmp_path / "e.json")]) == 0
    rows = list(csv.DictReader(open(tmp_path / "e.csv")))
    assert [r["estimate"] for r in rows] == names
    res = json.loads((tmp_path / "e.json").read_text())["estimates"]
    for r, n in zip(rows, names):
        assert r["frames"] == str(doc[n]["n_frames"])
        assert float(r["mean Δt (m)"]) == pytest.approx(doc[n]["translation"]["mean"], rel=1e-6)
        assert float(r["ANEES"]) == pytest.approx(doc[n]["nees"]["anees"], rel=1e-3)
        assert res[n]["covariances"].endswith(f"{n}_cov.npy")
    assert "| pf | 50 |" in capsys.readouterr().out


def test_a_stream_with_unestimated_frames_is_written_and_read_back_alike(floor_dir, tmp_path):
    """A stream that leaves frames 0-2 out (a graph stream before its first prior): its TUM
    file and its sidecar covariances hold the same 47 frames (the sidecar held all 50 before,
    and evaluate refused it), and evaluate over them gives the ANEES computed here with gtsam
    (``Pose3.localCoordinates`` of the estimate to the truth, under each covariance)."""
    from types import SimpleNamespace

    import gtsam

    from hybridloc.app.experiment import write_run
    from hybridloc.io.streams import EstimateStream
    from hybridloc.io.trajectory import Trajectory, read_npy, write_tum
    gt = read_npy(floor_dir / "groundtruth.npy")
    est = read_npy(floor_dir / "fused.npy")
    est = Trajectory(gt.timestamps, est.R, est.t)
    rng = np.random.default_rng(3)
    A = rng.normal(size=(len(gt), 6, 6))
    covs = 1e-3 * (A @ A.transpose(0, 2, 1) + np.eye(6))
    covs[:3] = np.nan                                   # no estimate there
    valid = np.arange(len(gt)) >= 3
    write_tum(tmp_path / "gt.txt", gt)
    d = write_run(tmp_path, 0, SimpleNamespace(streams={"isam2_causal": EstimateStream(
        est, covs, valid)}))
    lines = [ln for ln in (d / "isam2_causal.txt").read_text().splitlines()
             if not ln.startswith("#")]
    written = np.load(d / "isam2_causal_cov.npy")
    assert len(lines) == 47 and written.shape == (47, 6, 6)
    assert np.array_equal(written, covs[3:])
    assert main(["evaluate", "--estimate", str(d / "isam2_causal.txt"), "--groundtruth",
                 str(tmp_path / "gt.txt"), "--json", str(tmp_path / "e.json"), "--quiet"]) == 0
    res = json.loads((tmp_path / "e.json").read_text())          # one estimate: its doc
    nees = []
    for k in range(3, len(gt)):
        e = gtsam.Pose3(gtsam.Rot3(est.R[k]), est.t[k]).localCoordinates(
            gtsam.Pose3(gtsam.Rot3(gt.R[k]), gt.t[k]))
        nees.append(e @ np.linalg.solve(covs[k], e))
    assert res["n_frames"] == 47 and res["covariances"].endswith("isam2_causal_cov.npy")
    assert res["nees"]["anees"] == pytest.approx(np.mean(nees), rel=1e-4)
    from scipy.stats import chi2
    n_eff = 47 / res["nees"]["tau"]                     # the correlated bounds' definition
    assert res["nees"]["n_effective"] == pytest.approx(n_eff)
    assert res["nees"]["anees_bounds_correlated"] == pytest.approx(
        [chi2.ppf(0.025, 6 * n_eff) / n_eff, chi2.ppf(0.975, 6 * n_eff) / n_eff], rel=1e-6)


def test_demo_fast(tmp_path):
    out = tmp_path / "d"
    assert main(["demo", "--out", str(out), "--frames", "60", "--runs", "1", "--quiet",
                 "--poses-only"]) == 0
    doc = json.loads((out / "metrics.json").read_text())
    check_schema(doc, {"measurements", "pf", "isam2_causal", "isam2_lagged", "isam2_smoothed",
                       "batch"})
    s = doc["runs"][0]["streams"]
    assert s["isam2_lagged"]["translation"]["max"] < 0.2 * s["measurements"]["translation"]["max"]
    assert (out / "inputs" / "measurements.txt").exists()


@pytest.mark.parametrize("argv, message", [
    (["run", "--measurements", "/nonexistent.txt", "--groundtruth", "/nonexistent.txt"],
     "/nonexistent.txt: file not found"),
    (["run", "--measurements", "{bad}", "--groundtruth", "{gt}"], "{bad}:2: too few columns"),
    (["run", "--measurements", "{gt}", "--groundtruth", "{gt}", "--preset", "nope"],
     "unknown preset 'nope'"),
    (["run", "--measurements", "{gt}", "--groundtruth", "{gt}", "--backend", "gpu"],
     "unknown backend 'gpu'"),
    (["run", "--measurements", "{gt}", "--groundtruth", "{gt}", "--particles", "0"],
     "n_particles must be a positive integer"),
    (["evaluate", "--estimate", "{bad}", "--groundtruth", "{gt}"], "too few columns"),
    (["run", "--measurements", "{gt}", "--groundtruth", "{gt}", "--pf-device", "tpu"],
     "device 'tpu'"),
])
def test_error_paths_exit_2_with_message(tmp_path, argv, message):
    gt = tmp_path / "gt.txt"
    gt.write_text("".join(f"{k}.0 {k * 0.1} 0 0 0 0 0 1\n" for k in range(5)))
    bad = tmp_path / "bad.txt"
    bad.write_text("0.0 0 0 0 0 0 0 1\n1.0 0 0\n")
    sub = {"{gt}": str(gt), "{bad}": str(bad)}
    argv = [sub.get(a, a) for a in argv] + ["--out", str(tmp_path / "o")] * (argv[0] == "run")
    message = message.replace("{bad}", str(bad))
    res = subprocess.run([sys.executable, "-m", "hybridloc.cli.main", *argv],
                         capture_output=True, text=True)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], res.stderr


def test_unknown_config_key_exits_2(tmp_path):
    c = tmp_path / "c.toml"
    c.write_text("[filter]\npreset = 'paper'\nparticles = 3\n")
    res = subprocess.run([sys.executable, "-m", "hybridloc.cli.main", "run", "--config", str(c),
                          "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert res.returncode == 2 and "'particles'" in res.stderr


def test_interrupted_run_keeps_finished_runs(floor_dir, tmp_path, monkeypatch):
    from hybridloc.app.localizer import Localizer
    real = Localizer.finish
    calls = {"n": 0}

    def flaky(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(self, *a, **k)
    monkeypatch.setattr(Localizer, "finish", flaky)
    out = tmp_path / "i"
    code = main(["run", "--measurements", str(floor_dir / "fused.npy"), "--groundtruth",
                 str(floor_dir / "groundtruth.npy"), "--backend", "none", "--runs", "5",
                 "--out", str(out), "--quiet"])
    assert code == 130
    doc = json.loads((out / "metrics.json").read_text())
    assert len(doc["runs"]) == 2 and doc["complete"] is False and doc["runs_planned"] == 5
    assert "Interrupted: 2 of 5" in (out / "report.md").read_text()
    assert (out / "run_001" / "pf.txt").exists() and not (out / "run_002").exists()
    assert not list(out.rglob("*.tmp"))


def test_motion_noise_scales_with_frame_interval():
    from hybridloc.io.streams import MeasurementStream
    from hybridloc.io.trajectory import Trajectory
    for dt in (1.0, 1 / 30):
        tr = Trajectory(np.arange(10) * dt, np.tile(np.eye(3), (10, 1, 1)), np.zeros((10, 3)))
        m = make_motion(MotionConfig("constant-velocity", rot_std=0.1, trans_std=0.06),
                        MeasurementStream(tr, np.ones(10, bool)))
        assert np.allclose(np.diag(m.cov), dt * np.r_[[0.01] * 3, [0.0036] * 3])


def test_torch_filter_and_update_priors_through_the_cli(floor_dir, tmp_path):
    """--pf-device/--pf-dtype run the filter in torch, --priors update feeds the smoother the
    filter's updates; both are recorded in config.toml and run again from it."""
    out = tmp_path / "out"
    args = ["run", "--fused", str(floor_dir / "fused.npy"), "--groundtruth",
            str(floor_dir / "groundtruth.npy"), "--motion", "constant-velocity", "--particles",
            "300", "--pf-device", "cpu", "--pf-dtype", "float32", "--priors", "update",
            "--backend", "isam2", "--out", str(out), "--quiet"]
    assert main(args) == 0
    cfg = (out / "config.toml").read_text()
    assert 'engine = "torch"' in cfg and 'dtype = "float32"' in cfg and 'priors = "update"' in cfg
    doc = json.loads((out / "metrics.json").read_text())
    assert {"pf", "isam2_causal", "isam2_lagged"} <= set(doc["runs"][0]["streams"])
    out2 = tmp_path / "again"
    assert main(["run", "--config", str(out / "config.toml"), "--out", str(out2), "--quiet"]) == 0
    assert json.loads((out2 / "metrics.json").read_text())["runs"] == doc["runs"]


def test_numba_filter_through_the_cli_gives_the_numpy_run(floor_dir, tmp_path):
    """--pf-engine numba is recorded in config.toml, and its metrics equal the numpy run's
    (the same random stream, fused kernels)."""
    pytest.importorskip("numba")
    docs = {}
    for backend in ("numpy", "numba"):
        out = tmp_path / backend
        assert main(["run", "--fused", str(floor_dir / "fused.npy"), "--groundtruth",
                     str(floor_dir / "groundtruth.npy"), "--motion", "oracle", "--particles",
                     "500", "--pf-engine", backend, "--backend", "isam2", "--out", str(out),
                     "--quiet"]) == 0
        assert f'engine = "{backend}"' in (out / "config.toml").read_text()
        docs[backend] = json.loads((out / "metrics.json").read_text())["runs"][0]["streams"]
    for name, stats in docs["numpy"].items():
        for what in ("translation", "rotation"):
            assert docs["numba"][name][what]["mean"] == pytest.approx(stats[what]["mean"],
                                                                      rel=1e-9)
    with pytest.raises(SystemExit):
        main(["run", "--fused", "x.npy", "--pf-engine", "jax", "--out", str(tmp_path / "x")])


@pytest.mark.parametrize("motion,flags,expect", [
    ("constant-velocity", [], ("constant-velocity", "update", "huber")),
    ("oracle", [], ("between", "measurement", "huber")),
    ("constant-velocity", ["--motion-factors", "between", "--priors", "posterior"],
     ("between", "posterior", "huber")),
])
def test_backend_graph_follows_the_motion_source(floor_dir, tmp_path, motion, flags, expect):
    """The backend's auto fields are decided for the motion source and recorded as run."""
    out = tmp_path / "out"
    assert main(["run", "--fused", str(floor_dir / "fused.npy"), "--groundtruth",
                 str(floor_dir / "groundtruth.npy"), "--motion", motion, "--particles", "200",
                 "--backend", "isam2", "--out", str(out), "--quiet", *flags]) == 0
    backend = config_mod.load(out / "config.toml").backend
    assert (backend.motion_factors, backend.priors, backend.robust) == expect
    doc = json.loads((out / "metrics.json").read_text())
    assert np.isfinite(doc["runs"][0]["streams"]["isam2_causal"]["translation"]["mean"])


def test_update_priors_need_a_reporting_frontend(floor_dir):
    from hybridloc.errors import ConfigError
    from hybridloc.frontends.pf.filter import ParticleFilterFrontend, preset
    cfg = RunConfig(InputConfig(fused=str(floor_dir / "fused.npy"),
                                groundtruth=str(floor_dir / "groundtruth.npy")),
                    MotionConfig("oracle"), FilterConfig("default", {"n_particles": 100}),
                    BackendConfig(["isam2"], priors="update"))
    cfg = resolve_config(cfg)
    stream = FileMeasurements(cfg.input).load()
    motion = make_motion(cfg.motion, stream)
    silent = ParticleFilterFrontend(preset("default", n_particles=100))
    with pytest.raises(ConfigError, match="does not \\(report_updates=False\\)"):
        run_pipeline(stream, motion, silent, make_backends(cfg), priors="update")
    with pytest.raises(ConfigError, match="priors must be one of"):
        run_pipeline(stream, motion, silent, make_backends(cfg), priors="prior")
    r = run_pipeline(stream, motion, make_frontend(cfg), make_backends(cfg), priors="update")
    assert np.isfinite(r.streams["isam2_causal"].trajectory.t).all()


def test_oracle_factor_std_is_recorded_and_checked(floor_dir, tmp_path, capsys):
    """--oracle-factor-std reaches the between factors (0: the paper's noise, a looser chain,
    other estimates) and config.toml; a negative value is refused before anything is written."""
    base = ["run", "--fused", str(floor_dir / "fused.npy"), "--groundtruth",
            str(floor_dir / "groundtruth.npy"), "--particles", "200", "--backend", "batch",
            "--quiet"]
    means = {}
    for std in ("3e-5", "0"):
        out = tmp_path / std
        assert main([*base, "--oracle-factor-std", std, "--out", str(out)]) == 0
        assert config_mod.load(out / "config.toml").motion.oracle_factor_std == float(std)
        doc = json.loads((out / "metrics.json").read_text())
        means[std] = doc["runs"][0]["streams"]["batch"]["translation"]["mean"]
    assert means["3e-5"] != pytest.approx(means["0"], rel=1e-3)
    bad = tmp_path / "bad"
    assert main([*base, "--oracle-factor-std", "-1", "--out", str(bad)]) == 2
    assert "[motion] oracle_factor_std = -1.0: expected >= 0" in capsys.readouterr().err
    assert not bad.exists()


def test_cv_acc_flag_measured_or_given(floor_dir, tmp_path, capsys):
    """--cv-acc measured and motion record the accelerations measured on the fed stream (the
    same as the library functions on it); ROT,TRANS is taken as given; anything else is
    refused; a group the fit does not resolve keeps the configured value."""
    from hybridloc.backends.factors import measured_cv_acc, motion_cv_acc
    from hybridloc.defaults import CV_ACC_TRANS
    base = ["run", "--fused", str(floor_dir / "fused.npy"), "--groundtruth",
            str(floor_dir / "groundtruth.npy"), "--motion", "constant-velocity", "--particles",
            "200", "--backend", "isam2", "--quiet"]
    assert main([*base, "--cv-acc", "measured", "--out", str(tmp_path / "m")]) == 0
    b = config_mod.load(tmp_path / "m" / "config.toml").backend
    stream = FileMeasurements(InputConfig(fused=str(floor_dir / "fused.npy"),
                                          groundtruth=str(floor_dir / "groundtruth.npy"))).load()
    assert b.cv_acc_source == "measurements"
    assert (b.cv_acc_rot, b.cv_acc_trans) == pytest.approx(measured_cv_acc(stream.frames,
                                                                           stream.valid))
    assert main([*base, "--cv-acc", "motion", "--out", str(tmp_path / "mo")]) == 0
    b = config_mod.load(tmp_path / "mo" / "config.toml").backend
    assert b.cv_acc_source == "motion"
    rot, trans = motion_cv_acc(stream.frames, stream.valid)
    assert rot > 0 and trans == 0.0             # this 1 Hz stream's translation: not resolved
    assert (b.cv_acc_rot, b.cv_acc_trans) == pytest.approx((rot, CV_ACC_TRANS))   # kept
    assert main([*base, "--cv-acc", "0.5,0.2", "--out", str(tmp_path / "g")]) == 0
    b = config_mod.load(tmp_path / "g" / "config.toml").backend
    assert (b.cv_acc_source, b.cv_acc_rot, b.cv_acc_trans) == ("config", 0.5, 0.2)
    assert main([*base, "--cv-acc", "fast", "--out", str(tmp_path / "bad")]) == 2
    assert "--cv-acc 'fast'" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
    toml = tmp_path / "c.toml"
    toml.write_text('[backend]\ncv_acc_source = "groundtruth"\n')
    assert main([*base, "--config", str(toml), "--out", str(tmp_path / "bad2")]) == 2
    assert "cv_acc_source must be one of" in capsys.readouterr().err
    assert not (tmp_path / "bad2").exists()


@pytest.mark.parametrize("toml, message", [
    ('runs = "three"', "runs = 'three': expected an integer"),
    ("seed = 1.5", "seed = 1.5: expected an integer"),
    ("seed = -1", "seed = -1: expected an integer >= 0"),
    ('[motion]\nrot_std = "big"', "[motion] rot_std = 'big': expected float"),
    ("[motion]\nsource = 5", "[motion] source = 5: expected str"),
    ('[motion]\ncv_adaptive = "false"', "[motion] cv_adaptive = 'false': expected bool"),
    ('[backend]\nlag_frames = "x"', "[backend] lag_frames = 'x'"),
    ('[backend]\nnames = "isam2"', "[backend] names = 'isam2': expected list[str]"),
    ("[filter]\nn_particles = 5.5", "[filter] n_particles = 5.5: expected int"),
    ('[filter]\nbackend = "numba"', "[filter] 'backend' is now 'engine'"),
])
def test_config_values_of_the_wrong_type_are_refused_by_key(tmp_path, toml, message):
    c = tmp_path / "c.toml"
    c.write_text(toml + "\n")
    res = subprocess.run([sys.executable, "-m", "hybridloc.cli.main", "run", "--config", str(c),
                          "--measurements", "x.txt", "--out", str(tmp_path / "o")],
                         capture_output=True, text=True)
    assert res.returncode == 2 and message in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "o").exists()


def test_old_pf_backend_flag_names_the_new_one(tmp_path, capsys):
    assert main(["run", "--fused", "x.npy", "--pf-backend", "numba", "--out",
                 str(tmp_path / "x")]) == 2
    assert "--pf-backend is now --pf-engine" in capsys.readouterr().err


def test_measurement_priors_are_measured_recorded_and_replayed_live(floor_dir, tmp_path,
                                                                    capsys):
    """``--priors measurement``: the error model is measured before the run and recorded in
    config.toml (as ``config``); the graph takes the raw measurements the filter does not rule
    out; a live localizer made from the recorded config gives the offline run's causal stream
    frame by frame; a motion the model cannot be measured against is refused before anything
    is written."""
    from hybridloc.app.localizer import Localizer
    from hybridloc.app.pipeline import stream_frame
    base = ["run", "--fused", str(floor_dir / "fused.npy"), "--groundtruth",
            str(floor_dir / "groundtruth.npy"), "--particles", "200", "--backend", "isam2",
            "--priors", "measurement", "--quiet"]
    outs = [tmp_path / "s0"]
    assert main([*base, "--motion", "oracle", "--out", str(outs[0])]) == 0
    cfg = config_mod.load(outs[0] / "config.toml")
    b = cfg.backend
    assert (b.priors, b.prior_noise_source) == ("measurement", "config")
    assert len(b.prior_calibration) == 36 and b.prior_inflation >= 1.0
    assert np.allclose(np.reshape(b.prior_calibration, (6, 6)),
                       np.reshape(b.prior_calibration, (6, 6)).T)
    # the filter rules out the floor's 150 m failure (frame 33): no prior there
    doc = json.loads((outs[0] / "metrics.json").read_text())
    assert doc["events"]["0"]["priors"]["33"] == ["prior-gated"]
    causal = [read_tum(o / "run_000" / "isam2_causal.txt") for o in outs]
    gt = np.load(floor_dir / "groundtruth.npy")
    assert np.linalg.norm(causal[0].t[33] - gt[33, :3, 3]) < 0.1
    # live, from the recorded configuration
    stream = FileMeasurements(cfg.input).load()
    loc = Localizer.from_config(cfg, groundtruth=stream.groundtruth)
    live = np.array([loc.step(stream_frame(stream, k)).pose.t for k in range(len(stream))])
    assert np.allclose(live, causal[0].t, atol=1e-6)         # the TUM file's 7 decimals
    # constant velocity takes its input from the filter: nothing to measure the model against
    bad = tmp_path / "cv"
    assert main([*base, "--motion", "constant-velocity", "--out", str(bad)]) == 2
    assert "--motion constant-velocity is not" in capsys.readouterr().err
    assert not bad.exists()


def test_prior_gate_one_gates_nothing(floor_dir, tmp_path):
    """``prior_gate = 1.0``: the floor's 150 m failure (frame 33), gated by default, reaches the
    graph, whose Huber kernel is then all that weighs it; config.toml records the value."""
    c = tmp_path / "c.toml"
    c.write_text("[backend]\nprior_gate = 1.0\n")
    out = tmp_path / "o"
    assert main(["run", "--config", str(c), "--fused", str(floor_dir / "fused.npy"),
                 "--groundtruth", str(floor_dir / "groundtruth.npy"), "--particles", "200",
                 "--backend", "isam2", "--priors", "measurement", "--out", str(out),
                 "--quiet"]) == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert "priors" not in doc["events"].get("0", {})
    assert config_mod.load(out / "config.toml").backend.prior_gate == 1.0


def test_a_config_file_that_names_no_preset_keeps_the_image_run_defaults(tmp_path):
    """--images without a preset or motion named anywhere takes the 'cnn' preset and the
    image folder's own motion; a config file that names neither (here only a [backend] key)
    must not turn them into the file defaults ('default', oracle), and one that names them
    keeps them."""
    from hybridloc.cli.main import build_parser
    from hybridloc.cli.run import config_from_args
    from hybridloc.simulation.synth import SynthConfig, synthesize
    syn = tmp_path / "syn"
    synthesize(syn, SynthConfig(frames=10, seed=1), progress=False)
    part = tmp_path / "part.toml"
    part.write_text("[backend]\nlag_frames = 12\n")
    named = tmp_path / "named.toml"
    named.write_text('[filter]\npreset = "default"\n[motion]\nsource = "constant-velocity"\n')
    parser = build_parser()

    def cfg(*extra):
        return config_from_args(parser.parse_args(["run", "--images", str(syn / "query"),
                                                   "--model", str(tmp_path), "--out",
                                                   str(tmp_path / "o"), *extra]))
    plain, partial = cfg(), cfg("--config", str(part))
    assert plain.filter.preset == partial.filter.preset == "cnn"
    assert plain.motion.source == partial.motion.source == "vo"
    assert partial.backend.lag_frames == 12
    given = cfg("--config", str(named))
    assert given.filter.preset == "default" and given.motion.source == "constant-velocity"
    # the filter gets the locator's own poses unless the command line or the file says
    assert plain.input.feed == partial.input.feed == given.input.feed == "unfused"
    assert cfg("--feed", "fused").input.feed == "fused"
    fed = tmp_path / "fed.toml"
    fed.write_text('[input]\nfeed = "fused"\n')
    assert cfg("--config", str(fed)).input.feed == "fused"
    assert RunConfig().input.feed == "fused"        # pose files: the paper's fused stream


def test_prior_shared_training_takes_the_share_the_cnn_measured(floor_dir):
    """``prior_shared = "training"`` becomes the beta the CNN stream measured on its training
    part (what config.toml then records), the default where it measured none, and is refused
    without an image run (the check names the setting)."""
    from dataclasses import replace

    from hybridloc.app.config import PRIOR_SHARED
    from hybridloc.app.experiment import decide_prior_shared, prepare_config
    base = RunConfig(InputConfig(fused=str(floor_dir / "fused.npy"),
                                 groundtruth=str(floor_dir / "groundtruth.npy")),
                     MotionConfig("oracle"), FilterConfig("paper", {"n_particles": 100}),
                     BackendConfig(["isam2"], prior_shared="training"))
    with pytest.raises(ConfigError, match="prior_shared.*image run"):
        prepare_config(base)
    cfg = resolve_config(replace(base, input=replace(base.input, images="imgs", model="m",
                                                     fused=None, groundtruth=None)))
    assert cfg.backend.prior_shared == "training"
    with pytest.raises(ConfigError, match="shared error of measurement priors.*update"):
        prepare_config(replace(cfg, motion=replace(cfg.motion, source="constant-velocity"),
                               backend=replace(cfg.backend, priors="auto")))
    stream = FileMeasurements(base.input).load()
    with pytest.raises(ConfigError, match="training part"):
        decide_prior_shared(cfg, stream)
    stream.info["cnn_shared_calibration"] = {"beta": 0.21, "block_shares": [0.2, 0.21, 0.3],
                                             "block_frames": [12, 12, 11]}
    assert decide_prior_shared(cfg, stream).backend.prior_shared == 0.21
    stream.info["cnn_shared_calibration"]["beta"] = None
    assert decide_prior_shared(cfg, stream).backend.prior_shared == PRIOR_SHARED
    other = replace(cfg, backend=replace(cfg.backend, prior_shared=0.1))
    assert decide_prior_shared(other, stream) is other


def test_too_few_measured_frames_take_posteriors_and_no_shared_error(floor_dir):
    """Measurement priors need MIN_FRAMES measured frames to measure their error model; with
    fewer the graph takes the filter's posteriors, and prior_shared (0.07 by default with
    measurement priors) becomes 0, which a posterior graph needs; the run goes through."""
    from hybridloc.app.config import PRIOR_SHARED
    from hybridloc.backends.measurement_noise import MIN_FRAMES
    cfg = resolve_config(RunConfig(InputConfig(fused=str(floor_dir / "fused.npy"),
                                               groundtruth=str(floor_dir / "groundtruth.npy")),
                                   MotionConfig("oracle"),
                                   FilterConfig("paper", {"n_particles": 100}),
                                   BackendConfig(["isam2"])))
    assert cfg.backend.priors == "measurement" and cfg.backend.prior_shared == PRIOR_SHARED
    stream = FileMeasurements(cfg.input).load()
    stream.valid[MIN_FRAMES - 1:] = False
    low = decide_prior_noise(cfg, stream)
    assert low.backend.priors == "posterior" and low.backend.prior_shared == 0.0
    r = run_pipeline(stream, make_motion(low.motion, stream), make_frontend(low),
                     make_backends(low), seed=0, priors=low.backend.priors,
                     prior_model=prior_model(low.backend))
    assert "isam2_causal" in r.streams
