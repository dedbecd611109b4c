"""The streaming localizer: online steps equal the offline run, the fixed-lag window finalizes
frames on time, runs without ground truth, per-frame covariances from a sidecar file."""
from __future__ import annotations

import json

import numpy as np
import pytest

from hybridloc.app.config import (
    BackendConfig,
    FilterConfig,
    InputConfig,
    MotionConfig,
    RunConfig,
    resolve,
)
from hybridloc.app.localizer import Frame, Localizer, latency_summary
from hybridloc.app.pipeline import run_pipeline, stream_frame
from hybridloc.app.registry import make_backends, make_frontend
from hybridloc.app.sources import FileMeasurements, make_motion
from hybridloc.cli.main import main
from hybridloc.errors import InputError

LAG = 10


def _cfg(floor_dir, motion="constant-velocity", names=("isam2", "batch"), factors="auto"):
    return resolve(RunConfig(InputConfig(fused=str(floor_dir / "fused.npy"),
                                 groundtruth=str(floor_dir / "groundtruth.npy")),
                     MotionConfig(motion), FilterConfig("default", {"n_particles": 300}),
                     BackendConfig(list(names), lag_frames=LAG, motion_factors=factors)))


@pytest.mark.parametrize("motion,factors", [("constant-velocity", "auto"), ("oracle", "auto"),
                                            ("constant-velocity", "wnoa")])
def test_offline_streams_equal_what_the_localizer_returned_frame_by_frame(floor_dir, motion,
                                                                          factors):
    cfg = _cfg(floor_dir, motion, factors=factors)
    stream = FileMeasurements(cfg.input).load()
    offline = run_pipeline(stream, make_motion(cfg.motion, stream), make_frontend(cfg),
                           make_backends(cfg), seed=3,
                           priors="update" if motion == "constant-velocity" else "posterior")
    loc = Localizer(make_frontend(cfg).config, make_motion(cfg.motion, stream),
                    make_backends(cfg), "update" if motion == "constant-velocity" else
                    "posterior", seed=3)
    got: dict[str, dict[int, tuple]] = {}
    for k in range(len(stream)):
        r = loc.step(stream_frame(stream, k))
        assert r.frame == k and r.pose is not None and r.pose.frame == k
        # the window holds LAG frames: frame k - LAG becomes final in step k, no other
        assert [e.frame for e in r.finalized] == ([k - LAG] if k >= LAG else [])
        assert set(r.latency_ms) == {"filter", "isam2", "total"}
        for name, es in r.estimates.items():
            for e in es:
                got.setdefault(name, {})[e.frame] = (e.R, e.t, e.cov)
    for name, es in loc.finish().items():
        assert sorted(e.frame for e in es) == list(range(len(stream) - LAG, len(stream)))
        for e in es:
            got[name][e.frame] = (e.R, e.t, e.cov)
    for name in ("pf", "isam2_causal", "isam2_lagged"):
        s = offline.streams[name]
        assert sorted(got[name]) == list(range(len(stream)))
        for k, (R, t, cov) in got[name].items():
            assert np.array_equal(R, s.trajectory.R[k]) and np.array_equal(t, s.trajectory.t[k])
            assert np.array_equal(cov, s.covs[k])
    assert r.pose.R is got["isam2_causal"][len(stream) - 1][0]       # the primary stream
    lat = offline.latency_ms
    assert all(lat[s]["p50"] <= lat[s]["p95"] <= lat[s]["max"] for s in lat)


def test_frames_before_the_first_measurement_wait_for_it(floor_dir):
    cfg = _cfg(floor_dir, names=("isam2",))
    stream = FileMeasurements(cfg.input).load()
    loc = Localizer(make_frontend(cfg).config, make_motion(cfg.motion, stream),
                    make_backends(cfg), "update", seed=0)
    first = [loc.step(Frame(float(k))) for k in range(3)]        # no measurement yet
    assert all(r.pose is None and not r.estimates for r in first)
    r = loc.step(stream_frame(stream, 3))
    assert [e.frame for e in r.estimates["pf"]] == [0, 1, 2, 3]
    assert all(np.array_equal(e.t, r.estimates["pf"][-1].t) for e in r.estimates["pf"])
    assert [e.frame for e in r.estimates["isam2_causal"]] == [0, 1, 2, 3]


def test_run_without_groundtruth_then_evaluate_gives_the_run_with_it(floor_dir, tmp_path):
    base = ["run", "--fused", str(floor_dir / "fused.npy"), "--motion", "constant-velocity",
            "--particles", "300", "--backend", "isam2", "--quiet"]
    assert main(base + ["--out", str(tmp_path / "blind")]) == 0
    assert main(base + ["--groundtruth", str(floor_dir / "groundtruth.npy"), "--out",
                        str(tmp_path / "seen")]) == 0
    blind = json.loads((tmp_path / "blind" / "metrics.json").read_text())
    assert blind["groundtruth"] is False and blind["runs"][0]["streams"] == {}
    assert {"filter", "isam2", "total"} <= set(blind["latency_ms"])
    names = {p.name for p in (tmp_path / "blind").iterdir()}
    assert {"config.toml", "report.md", "trajectory_top.png", "uncertainty.png"} <= names
    assert "groundtruth.txt" not in names and "errors_per_frame.png" not in names
    assert (tmp_path / "blind" / "run_000" / "isam2_causal_cov.npy").exists()
    seen = json.loads((tmp_path / "seen" / "metrics.json").read_text())
    js = tmp_path / "e.json"
    assert main(["evaluate", "--estimate", str(tmp_path / "blind" / "run_000" / "isam2_causal.txt"),
                 "--groundtruth", str(floor_dir / "groundtruth.npy"), "--json", str(js),
                 "--quiet"]) == 0
    later = json.loads(js.read_text())
    ref = seen["runs"][0]["streams"]["isam2_causal"]
    assert later["translation"]["mean"] == pytest.approx(ref["translation"]["mean"], rel=1e-6)
    assert later["rotation"]["mean"] == pytest.approx(ref["rotation"]["mean"], rel=1e-6)


def test_sidecar_covariances_replace_the_configured_noise(floor_dir, tmp_path):
    """A relocalizer's per-frame covariances beside its pose file reach the filter: the run
    equals the library run with those covariances in the stream, and differs from one without
    them; a sidecar of the wrong shape is refused, naming the file."""
    import shutil
    poses = tmp_path / "reloc.npy"
    shutil.copy(floor_dir / "fused.npy", poses)
    n = len(np.load(poses))
    rng = np.random.default_rng(0)
    s = np.exp(rng.uniform(np.log(0.005), np.log(0.05), n))
    covs = np.array([np.diag([x ** 2] * 3 + [(2 * x) ** 2] * 3) for x in s])
    base = ["run", "--measurements", str(poses), "--groundtruth",
            str(floor_dir / "groundtruth.npy"), "--motion", "oracle", "--particles", "300",
            "--backend", "none", "--quiet"]
    assert main(base + ["--out", str(tmp_path / "plain")]) == 0
    np.save(tmp_path / "reloc_cov.npy", covs)
    assert main(base + ["--out", str(tmp_path / "side")]) == 0
    side = json.loads((tmp_path / "side" / "metrics.json").read_text())
    plain = json.loads((tmp_path / "plain" / "metrics.json").read_text())
    assert side["info"]["measurement_covs"] == str(tmp_path / "reloc_cov.npy")
    assert "measurement_covs" not in plain["info"]
    pf = side["runs"][0]["streams"]["pf"]["translation"]["mean"]
    assert pf != plain["runs"][0]["streams"]["pf"]["translation"]["mean"]
    cfg = RunConfig(InputConfig(measurements=str(poses),
                                groundtruth=str(floor_dir / "groundtruth.npy")),
                    MotionConfig("oracle"), FilterConfig("default", {"n_particles": 300}),
                    BackendConfig(["none"]))
    cfg = resolve(cfg)
    stream = FileMeasurements(cfg.input).load()
    assert np.array_equal(stream.covs, covs)
    r = run_pipeline(stream, make_motion(cfg.motion, stream), make_frontend(cfg), [], seed=0)
    from hybridloc.evaluation.metrics import paper_statistics
    assert paper_statistics(r.streams["pf"].trajectory, stream.groundtruth)["translation"][
        "mean"] == pytest.approx(pf, rel=1e-12)
    np.save(tmp_path / "reloc_cov.npy", covs[:-1])
    assert main(base + ["--out", str(tmp_path / "bad")]) == 2
    assert not (tmp_path / "bad").exists()


def test_latency_summary_percentiles():
    rows = [{"filter": float(v), "total": 2.0 * v} for v in range(1, 101)]
    lat = latency_summary(rows)
    assert lat["filter"]["p50"] == pytest.approx(np.percentile(np.arange(1, 101), 50))
    assert lat["total"]["p95"] == pytest.approx(2 * np.percentile(np.arange(1, 101), 95))
    assert lat["filter"]["max"] == 100.0


def test_the_live_localizer_gives_the_motion_source_its_frames_times(floor_dir):
    """Frame timestamps reach the motion source, so that a constant-velocity input spans each
    frame's own interval on a live stream whose frames come at uneven times."""
    cfg = _cfg(floor_dir, names=("isam2",))
    stream = FileMeasurements(cfg.input).load()
    seen: list[tuple[int, list[float]]] = []
    inner = make_motion(cfg.motion, stream)

    class Spy:
        name = "spy"

        def motion(self, k, history=(), stamps=()):
            seen.append((k, list(stamps)))
            return inner.motion(k, history, stamps)

    loc = Localizer(make_frontend(cfg).config, Spy(), make_backends(cfg), "update", seed=0)
    times = np.cumsum([0.1, 0.3, 0.1, 0.2, 0.05, 0.4, 0.1, 0.1])
    for k, ts in enumerate(times):
        f = stream_frame(stream, k)
        loc.step(Frame(float(ts), f.pose, f.cov))
    loc.finish()
    assert [k for k, _ in seen] == list(range(1, len(times)))
    for k, stamps in seen:
        np.testing.assert_array_equal(stamps, times[:k + 1])


@pytest.mark.parametrize("stamp,says", [(float("nan"), "nan"), (0.2, "does not increase"),
                                        (0.3, "does not increase"), ("soon", "not a number")])
def test_a_live_frame_whose_time_is_bad_is_refused_before_anything_is_kept(floor_dir, stamp,
                                                                         says):
    cfg = _cfg(floor_dir, names=("isam2",))
    stream = FileMeasurements(cfg.input).load()
    loc = Localizer(make_frontend(cfg).config, make_motion(cfg.motion, stream),
                    make_backends(cfg), "update", seed=0)
    for k, ts in enumerate((0.1, 0.2, 0.3)):
        f = stream_frame(stream, k)
        loc.step(Frame(ts, f.pose, f.cov))
    f = stream_frame(stream, 3)
    with pytest.raises(InputError, match=says) as e:
        loc.step(Frame(stamp, f.pose, f.cov))
    assert e.value.frame == 3
    assert loc.step(Frame(0.4, f.pose, f.cov)).frame == 3        # the stream goes on
    assert loc.step(Frame(0.35, f.pose, f.cov, segment=1)).frame == 4   # a new segment may
