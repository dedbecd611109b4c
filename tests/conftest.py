"""Shared fixtures: the real data beside the checkout (../shared/data, or $HYBRIDLOC_SHARED)."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("HYBRIDLOC_SHARED", ROOT.parent / "shared" / "data"))


#: Under CI (``CI=true``) the shared data must be there: a missing folder fails the tests that
#: need it instead of skipping them, so that a broken checkout cannot pass by skipping.
IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")

#: Test modules by speed (see the README): unit tests are pure functions on small arrays;
#: integration tests run the pipeline or the CLI on small inputs; end-to-end tests run examples,
#: the demo or a wheel build. ``pytest -m unit`` is the fast subset for development.
INTEGRATION = {"test_cli", "test_localizer", "test_cnn", "test_datasets", "test_render",
               "test_model_security", "test_readme", "test_vo", "test_bad_inputs",
               "test_sweep", "test_recording", "test_odometry_files", "test_vo_mono",
               "test_cnn_calibration"}
END_TO_END = {"test_examples", "test_packaging"}


def live_and_offline_image_run(query: Path, model: Path, motion: str, odometry, depth: bool,
                               seed: int = 2):
    """An image run two ways: offline (``CNNMeasurements`` with the configuration's CNN
    settings and ``odometry``, then ``run_pipeline``) and live (``Localizer.from_config``
    stepped frame by frame, with each frame's depth when ``depth``). Returns ``(cfg, offline,
    live streams, step results, dataset, timestamps)``; the CNN preset with 500 particles,
    iSAM2 with a 5-frame window."""
    from hybridloc import Frame, Localizer
    from hybridloc.app.config import (
        BackendConfig,
        FilterConfig,
        InputConfig,
        MotionConfig,
        RunConfig,
        dense_first,
        resolve,
    )
    from hybridloc.app.pipeline import run_pipeline
    from hybridloc.app.registry import make_backends, make_frontend, prior_model
    from hybridloc.app.sources import cnn_settings, make_motion
    from hybridloc.frontends.cnn.source import CNNMeasurements
    from hybridloc.io.datasets import read_tum_rgbd
    cfg = resolve(RunConfig(InputConfig(images=str(query), model=str(model)),
                            MotionConfig(motion), FilterConfig("cnn", {"n_particles": 500}),
                            BackendConfig(["isam2"], lag_frames=5)))
    # the CNN's settings of the run configuration, as `hybridloc run` takes them (its
    # covariance calibration included: the live localizer applies the same)
    stream = CNNMeasurements(query, model, cnn_settings(cfg.input), odometry=odometry,
                             vo_tracker=cfg.motion.vo_tracker,
                             vo_dense_first=dense_first(cfg.motion)).load()
    offline = run_pipeline(stream, make_motion(cfg.motion, stream), make_frontend(cfg),
                           make_backends(cfg), seed=seed, priors=cfg.backend.priors,
                           prior_model=prior_model(cfg.backend))
    ds = read_tum_rgbd(query)
    ts = np.array([f.timestamp for f in ds.frames])
    loc = Localizer.from_config(cfg, seed=seed, frame_interval=float(np.median(np.diff(ts))))
    steps = [loc.step(Frame(ts[k], image=ds.image(k), depth=ds.depth(k) if depth else None))
             for k in range(len(ds))]
    loc.finish()
    return cfg, offline, loc.streams(), steps, ds, ts


def shared(*parts: str) -> Path:
    p = SHARED.joinpath(*parts)
    if not p.exists():
        if IN_CI:
            pytest.fail(f"shared data not found under CI: {p} (../shared/data beside the "
                        "checkout, or $HYBRIDLOC_SHARED)")
        pytest.skip(f"shared data not found: {p}")
    return p


def pytest_configure(config) -> None:
    """Under pytest-xdist (``-n N``, the README's test command), compile the particle filter's
    numba kernels once in the controller before the workers start: on a fresh clone the workers
    then load them from numba's on-disk cache instead of each compiling (about 30 s of both
    cores) and writing the same cache entries at once."""
    if not getattr(config.option, "numprocesses", None) or hasattr(config, "workerinput"):
        return
    from hybridloc.frontends.pf.engines.ops import numba_installed, ops_for
    if numba_installed():
        ops_for("numba")


def pytest_collection_modifyitems(config, items) -> None:
    """Mark every test unit, integration or e2e by its module (slow tests count as e2e)."""
    for item in items:
        mod = item.module.__name__.rsplit(".", 1)[-1]
        if mod in END_TO_END or item.get_closest_marker("slow"):
            item.add_marker(pytest.mark.e2e)
        elif mod in INTEGRATION:
            item.add_marker(pytest.mark.integration)
        else:
            item.add_marker(pytest.mark.unit)


@pytest.fixture
def floor_dir() -> Path:
    return shared("floor_cnn_estimates")


@pytest.fixture
def sevenscenes_dir() -> Path:
    return shared("7scenes_relocalizer_estimates")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
