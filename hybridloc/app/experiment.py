"""A whole experiment: K seeded runs of the pipeline and the output folder that records them.

Output folder (every file written atomically; see docs/METRICS.md for the JSON schema)::

    config.toml                 the configuration as run
    groundtruth.txt             TUM, the frames of the stream
    run_000/<stream>.txt        each estimate stream of run 0 as a TUM trajectory (evo reads it):
                                the frames the stream estimates
    run_000/<stream>_cov.npy    their (N, 6, 6) covariances (gtsam chart), in the file's order,
                                where it has them
    metrics.json                statistics per run and stream, Table 1 rows, timings
    report.md                   tables and the figures below
    errors_per_frame.png  trajectory_3d.png  trajectory_top.png  trajectory_zoom.png
    error_distributions.png

``metrics.json`` and ``report.md`` are rewritten after every finished run, so an interrupted
experiment keeps the runs it finished (``"complete": false`` says so).
"""
from __future__ import annotations

import logging
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from hybridloc.app import config as cfgmod
from hybridloc.app.config import PRIOR_SHARED_TRAINING, RunConfig
from hybridloc.app.localizer import PRIORS
from hybridloc.app.pipeline import (
    MeasurementStream,
    PipelineResult,
    evaluate,
    run_pipeline,
    table1_over_runs,
)
from hybridloc.app.registry import make_backends, make_frontend, prior_model
from hybridloc.app.sources import make_motion, vo_kind
from hybridloc.backends.factors import measured_cv_acc, motion_cv_acc
from hybridloc.backends.measurement_noise import MIN_FRAMES, estimate_measurement_noise
from hybridloc.errors import ConfigError
from hybridloc.evaluation import plots, recording
from hybridloc.evaluation.consistency import DOF, chi2_interval, nees
from hybridloc.evaluation.metrics import RECALL_THRESHOLDS, frame_errors
from hybridloc.evaluation.tables import Column, Table, metric_table
from hybridloc.events import as_text
from hybridloc.frontends.pf.filter import measurement_covariance
from hybridloc.frontends.vo.motion import VisualOdometryMotion
from hybridloc.io.files import OutputFolder, atomic_write, write_json, write_text
from hybridloc.io.trajectory import write_tum

log = logging.getLogger("hybridloc")

SCHEMA_VERSION = 1


#: The configuration as a run records and runs it (see :func:`hybridloc.app.config.resolve`).
resolve_config = cfgmod.resolve


CV_ACC_SOURCES = ("config", "measurements", "motion")


def prepare_config(cfg: RunConfig) -> RunConfig:
    """Check a run configuration whole, before any work (types and ranges, the names of the
    filter preset, frontend, backends and motion source), and resolve it (``auto`` choices made,
    :func:`hybridloc.app.config.resolve`)."""
    cfgmod.check(cfg)
    if cfg.runs < 1:
        raise ConfigError(f"--runs must be >= 1, got {cfg.runs}")
    cfg = resolve_config(cfg)
    make_frontend(cfg)
    make_backends(cfg)
    if cfg.motion.source.startswith("vo"):
        vo_kind(cfg.motion.source)              # refuses a name that is no odometry
        if not cfg.input.images:
            raise ConfigError(f"--motion {cfg.motion.source} needs --images (image frames; "
                              "vo-rgbd also their depth)")
    if cfg.backend.priors not in PRIORS:
        raise ConfigError(f"backend priors must be one of {PRIORS}, got {cfg.backend.priors!r}")
    if cfg.backend.prior_shared == PRIOR_SHARED_TRAINING:
        if not cfg.input.images:
            raise ConfigError(f'prior_shared = "{PRIOR_SHARED_TRAINING}" is measured on a CNN '
                              "model's training part: it needs an image run (--images)")
        if cfg.backend.priors != "measurement":
            raise ConfigError(f'prior_shared = "{PRIOR_SHARED_TRAINING}" states the shared error '
                              f"of measurement priors; this run's priors are "
                              f"{cfg.backend.priors!r} (--motion {cfg.motion.source})")
    return cfg


def decide_cv_acc(cfg: RunConfig, stream: MeasurementStream) -> RunConfig:
    """``cfg`` with ``cv_acc_rot``/``cv_acc_trans`` measured from the stream's measurements
    when ``cv_acc_source`` is ``measurements`` (:func:`~hybridloc.backends.factors.
    measured_cv_acc`: the noise counted as motion) or ``motion`` (:func:`~hybridloc.backends.
    factors.motion_cv_acc`: the noise taken out over lags), else unchanged. A group the fit
    finds no motion in keeps its configured value."""
    b = cfg.backend
    if b.cv_acc_source not in CV_ACC_SOURCES:
        raise cfgmod.ConfigError(f"cv_acc_source must be one of {CV_ACC_SOURCES}, got "
                                 f"{b.cv_acc_source!r}")
    if b.cv_acc_source == "config":
        return cfg
    measure = measured_cv_acc if b.cv_acc_source == "measurements" else motion_cv_acc
    rot, trans = measure(stream.frames, stream.valid)
    rot, trans = rot if rot > 0 else b.cv_acc_rot, trans if trans > 0 else b.cv_acc_trans
    log.info("accelerations measured from the stream (%s): %.4g rad/s and %.4g m/s per "
             "sqrt(s)", b.cv_acc_source, rot, trans)
    return replace(cfg, backend=replace(b, cv_acc_rot=rot, cv_acc_trans=trans))


def motion_known_ahead(source: str, motion) -> bool:
    """Whether a motion source's inputs are known before the run, without the filter's
    history: oracle, an odometry file, metric visual odometry (computed over the stream's
    images first). Constant velocity and monocular odometry take their speed from the filter's
    own estimates."""
    if source == "oracle" or Path(source).is_file():
        return True
    return isinstance(motion, VisualOdometryMotion) and not any(
        r is not None and r.scale_free for r in motion.results)


def decide_prior_shared(cfg: RunConfig, stream: MeasurementStream) -> RunConfig:
    """``cfg`` with ``prior_shared = "training"`` replaced by the share the CNN measured on its
    training part (``stream.info["cnn_shared_calibration"]``, :mod:`hybridloc.app.sources`),
    or by :data:`~hybridloc.app.config.PRIOR_SHARED` with a warning where too few held-out
    stretches gave one. Otherwise unchanged."""
    b = cfg.backend
    if b.prior_shared != PRIOR_SHARED_TRAINING:
        return cfg
    cal = stream.info.get("cnn_shared_calibration")
    if cal is None:
        raise ConfigError('prior_shared = "training" is measured by the CNN frontend on its '
                          "training part: an image run (--images) with this setting")
    beta = cfgmod.measured_prior_shared(cal.get("beta"))
    log.info("prior_shared %.3f, measured on the training part (block shares %s)", beta,
             " ".join(f"{x:.3f}" for x in cal.get("block_shares", [])))
    return replace(cfg, backend=replace(b, prior_shared=beta))


def decide_prior_noise(cfg: RunConfig, stream: MeasurementStream) -> RunConfig:
    """``cfg`` with ``prior_calibration``/``prior_inflation`` measured from the stream against
    its motion chain (:func:`~hybridloc.backends.measurement_noise.estimate_measurement_noise`)
    when ``priors = "measurement"`` and ``prior_noise_source = "measurements"``; recorded as
    ``config`` so that a rerun (or a live localizer given the config) uses the same values.
    A stream with fewer than ``MIN_FRAMES`` measured frames, or metric odometry that is partly
    monocular, takes the filter's posteriors instead, and ``prior_shared`` 0 (it describes the
    measurements' shared error; a warning; config.toml records both).
    ``prior_shared = "training"`` becomes its measured value first (:func:`decide_prior_shared`).
    Otherwise unchanged."""
    cfg = decide_prior_shared(cfg, stream)
    b = cfg.backend
    if b.priors != "measurement" or b.prior_noise_source == "config":
        return cfg
    if int(np.sum(stream.valid)) < MIN_FRAMES:
        log.warning("measurement priors need at least %d measured frames to measure their "
                    "error model; this stream has %d: the graph takes the filter's posteriors "
                    "instead (prior_shared 0)", MIN_FRAMES, int(np.sum(stream.valid)))
        return replace(cfg, backend=replace(b, priors="posterior", prior_shared=0.0))
    motion = make_motion(cfg.motion, stream)
    known = motion_known_ahead(cfg.motion.source, motion)
    if not known and isinstance(motion, VisualOdometryMotion):
        # 'vo' on a folder where some frames have no depth ran monocular odometry on them
        log.warning("measurement priors need a motion known before the run; this stream's "
                    "odometry is partly scale-free (monocular): the graph takes the filter's "
                    "posteriors instead (prior_shared 0)")
        return replace(cfg, backend=replace(b, priors="posterior", prior_shared=0.0))
    if not known:
        raise ConfigError(f"measurement priors' noise is measured against a motion known before "
                          f"the run (oracle, an odometry file, metric visual odometry); --motion "
                          f"{cfg.motion.source} is not: give prior_noise_source = 'config' with "
                          "prior_calibration and prior_inflation (from an earlier run's "
                          "config.toml)")
    pf = make_frontend(cfg).config
    base = np.array([measurement_covariance(pf, None if stream.covs is None or
                                            not stream.valid[k] else stream.covs[k])
                     for k in range(len(stream))])
    est = estimate_measurement_noise(stream.frames, stream.valid, base,
                                     [motion.motion(k) for k in range(len(stream))])
    W, tau = est.priors.calibration, est.priors.inflation
    stream.info["prior_noise"] = {"inflation": tau, "window": est.window,
                                  "frames": est.n_frames}
    log.info("measurement priors: inflation %.1f (autocorrelation summed over %d frames), "
             "calibration sd %s", tau, est.window,
             " ".join(f"{x:.3g}" for x in np.sqrt(np.diag(W))))
    return replace(cfg, backend=replace(b, prior_noise_source="config",
                                        prior_calibration=[float(x) for x in W.ravel()],
                                        prior_inflation=float(tau)))


def _save_npy(array: np.ndarray, f) -> None:
    np.save(f, array)


def write_run(out: Path, k: int, r: PipelineResult) -> Path:
    d = out / f"run_{k:03d}"
    for name, s in r.streams.items():
        # the covariances of the poses written, in their order (a stream that leaves frames
        # out writes neither their poses nor their covariances)
        write_tum(d / f"{name}.txt", s.evaluated())
        covs = s.evaluated_covs()
        if covs is not None:
            atomic_write(d / f"{name}_cov.npy", partial(_save_npy, covs), binary=True)
    return d


def _mean_timings(results: Sequence[PipelineResult]) -> dict[str, float]:
    keys = {k for r in results for k in r.timings_ms_per_frame}
    return {k: float(np.mean([r.timings_ms_per_frame[k] for r in results
                              if k in r.timings_ms_per_frame])) for k in sorted(keys)}


def metrics_document(results: Sequence[PipelineResult], per_run: Sequence[dict], runs: int,
                     stream: MeasurementStream, extra_timings: dict[str, float] | None = None
                     ) -> dict[str, Any]:
    timings = _mean_timings(results)
    timings.update(extra_timings or {})
    has_gt = stream.groundtruth is not None
    return {"schema_version": SCHEMA_VERSION,
            "complete": len(results) == runs,
            "runs_planned": runs,
            "groundtruth": has_gt,
            "runs": [{"seed": r.seed, "streams": m} for r, m in zip(results, per_run)],
            "table1": table1_over_runs(results) if has_gt else {},
            "timings_ms_per_frame": timings,
            "latency_ms": results[0].latency_ms if results else {},
            "events": {str(r.seed): {k: {str(f): as_text(e) for f, e in v.items()}
                                     for k, v in r.events.items()} for r in results},
            "info": stream.info}


def report_markdown(doc: dict[str, Any], title: str, figures: Sequence[str]) -> str:
    lines = [f"# {title}", ""]
    if not doc["complete"]:
        lines += [f"**Interrupted: {len(doc['runs'])} of {doc['runs_planned']} runs finished; "
                  "the tables hold those runs.**", ""]
    lines += [f"Runs: {len(doc['runs'])} (seeds {', '.join(str(r['seed']) for r in doc['runs'])})."
              f" Frames: {doc['info'].get('frames', '?')}.", ""]
    if not doc.get("groundtruth", True):
        lines += ["No ground truth was given: the trajectories and their uncertainty are below; "
                  "`hybridloc evaluate --estimate run_000/<stream>.txt --groundtruth FILE` gives "
                  "the metrics later.", ""]
        lines += _latency_lines(doc) + ["", "## Figures", ""]
        lines += [f"![{f}]({f})" for f in figures]
        return "\n".join(lines) + "\n"
    lines += ["## Table 1 (the paper's layout)", "",
              "Translation error in metres (eq. 10), rotation as chordal distance (eq. 9); "
              "`_upper` / `_lower`: the largest / smallest value of each statistic over the runs "
              "(also `table1.csv`, `table1.tex`).", ""]
    lines += table1_table(doc).markdown()
    lines += ["", "## Per stream, mean over runs", "",
              "Δt in metres, ΔR chordal (and degrees); recall: frames within 5 cm and 5 deg; "
              "RPE/m: translation RPE over 1 m of path per metre (%); ANEES: the mean NEES of "
              "the stream's covariances (6 when consistent; its 95% bounds in metrics.json). "
              "Also `streams.csv`, `streams.tex`.", ""]
    lines += stream_table(doc).markdown()
    lines += ["", "## Timings (ms per frame)", "", "| stage | ms/frame |", "|---|---|"]
    lines += [f"| {k} | {v:.3f} |" for k, v in doc["timings_ms_per_frame"].items()]
    lines += [""] + _latency_lines(doc)
    lines += ["", "## Figures", ""]
    lines += [f"![{f}]({f})" for f in figures]
    return "\n".join(lines) + "\n"


def table1_table(doc: dict[str, Any]) -> Table:
    """The paper's Table 1 rows of a metrics document."""
    return Table(["row", "min", "max", "mean", "var"],
                 [[row, *(v[k] for k in ("min", "max", "mean", "var"))]
                  for row, v in doc["table1"].items()])


#: Columns of the per-stream table: header -> path into a stream's metrics.json block (and a
#: scale factor).
STREAM_COLUMNS: dict[str, Column] = {
    "mean Δt (m)": (("translation", "mean"), 1.0),
    "median Δt (m)": (("translation", "median"), 1.0),
    "max Δt (m)": (("translation", "max"), 1.0),
    "mean ΔR (chordal)": (("rotation", "mean"), 1.0),
    "median ΔR (deg)": (("rotation_deg", "median"), 1.0),
    "ATE RMSE (m)": (("ate", "translation", "rmse"), 1.0),
    "RPE RMSE (m)": (("rpe", "translation", "rmse"), 1.0),
    "RPE/m (%)": (("rpe_per_m", "translation_per_m", "mean"), 100.0),
    "recall 5cm/5°": (("recall", "5cm_5deg"), 1.0),
    "ANEES": (("nees", "anees"), 1.0),
}


def stream_table(doc: dict[str, Any]) -> Table:
    """Per estimate stream, each of :data:`STREAM_COLUMNS` averaged over the runs (nan where a
    stream lacks it: no covariances, a path shorter than 1 m)."""
    runs = doc["runs"]
    names = list(runs[0]["streams"]) if runs else []
    return metric_table("stream", {n: [r["streams"][n] for r in runs] for n in names},
                        STREAM_COLUMNS)


def write_tables(out: Path, doc: dict[str, Any]) -> None:
    """``table1.csv``/``.tex`` and ``streams.csv``/``.tex`` of a metrics document."""
    if not doc.get("groundtruth", True) or not doc["runs"]:
        return
    for name, table in (("table1", table1_table(doc)), ("streams", stream_table(doc))):
        write_text(out / f"{name}.csv", table.csv())
        write_text(out / f"{name}.tex", table.latex())


def _latency_lines(doc: dict[str, Any]) -> list[str]:
    """The per-frame latency table of the first run (ms: p50, p95, max per stage)."""
    lat = doc.get("latency_ms") or {}
    if not lat:
        return []
    lines = ["## Latency per frame (first run, ms)", "", "| stage | p50 | p95 | max |",
             "|---|---|---|---|"]
    lines += [f"| {k} | {v['p50']:.3f} | {v['p95']:.3f} | {v['max']:.3f} |"
              for k, v in lat.items()]
    return lines


def write_figures(out: Path, all_runs: Sequence[PipelineResult]) -> list[str]:
    """The figures of the first run, and the error distributions over ``all_runs`` (without
    ground truth: the trajectories and the per-frame uncertainty). Returns the file names."""
    r = all_runs[0]
    gt = r.groundtruth
    est = {n: s.trajectory for n, s in r.streams.items() if s.valid is None}
    raw = {n: s.evaluated() if gt is None else s.trajectory
           for n, s in r.streams.items() if s.valid is not None}
    primary = next((k for k in ("isam2_lagged", "batch", "pf") if k in est), None)
    oriented = [primary] if primary else []
    names = ["trajectory_3d.png", "trajectory_top.png"]
    plots.trajectories_3d(gt, {**raw, **est}, out / "trajectory_3d.png", oriented=oriented,
                          points_only=list(raw),
                          title=f"trajectories; orientation of {'groundtruth and ' if gt else ''}"
                                f"{primary} every fifth pose")
    plots.top_view(gt, {**raw, **est}, out / "trajectory_top.png", title="top view",
                   points_only=list(raw))
    with_cov = {n: (np.arange(len(s.trajectory)), s.covs) for n, s in r.streams.items()
                if s.covs is not None and s.valid is None}
    if with_cov:
        plots.uncertainty(with_cov, out / "uncertainty.png",
                          title=f"per-frame uncertainty (seed {r.seed})")
        names.append("uncertainty.png")
    if gt is None:
        return names
    errs = {name: frame_errors(s.evaluated(), s.reference(gt)) for name, s in r.streams.items()}
    frames = {name: np.arange(len(gt)) if s.valid is None else np.flatnonzero(s.valid)
              for name, s in r.streams.items()}
    n = len(gt)
    plots.errors_per_frame(errs, out / "errors_per_frame.png", frames,
                           title=f"errors per frame (seed {r.seed})")
    z0 = n // 3
    z1 = min(n, z0 + max(10, n // 10))
    plots.trajectories_3d(gt, {**raw, **est}, out / "trajectory_zoom.png", every=1,
                          zoom=slice(z0, z1), oriented=oriented, points_only=list(raw),
                          title=f"zoom: frames {z0}..{z1 - 1}")
    write_distributions(out, all_runs)
    names += ["trajectory_zoom.png", "error_distributions.png", "recall.png"]
    plots.recall_curves(errs, out / "recall.png", RECALL_THRESHOLDS,
                        title=f"relocalization recall (seed {r.seed})")
    per_frame_nees = {name: (frames[name], nees(s.evaluated(), s.reference(gt), c))
                      for name, s in r.streams.items()
                      if (c := s.evaluated_covs()) is not None}
    if per_frame_nees:
        plots.nees_over_time(per_frame_nees, out / "nees.png", chi2_interval(DOF), DOF,
                             title=f"NEES per frame (seed {r.seed}); dashed: chi-square 95% "
                                   "bounds of one frame")
        names.append("nees.png")
    return ["errors_per_frame.png"] + names


def write_distributions(out: Path, all_runs: Sequence[PipelineResult]) -> None:
    """The error distributions over all runs (``error_distributions.png``; needs ground
    truth): the one figure that changes when a run is added."""
    gt = all_runs[0].groundtruth
    assert gt is not None
    dist = {name: {k: np.concatenate([frame_errors(rr.streams[name].evaluated(),
                                                   rr.streams[name].reference(gt))[k]
                                      for rr in all_runs])
                   for k in ("translation", "rotation")} for name in all_runs[0].streams}
    plots.error_distributions(dist, out / "error_distributions.png",
                              title=f"error distributions over {len(all_runs)} run(s)")


def write_rerun(path: str | Path, r: PipelineResult, stream: MeasurementStream) -> Path:
    """A rerun recording of one run: every stream with its covariances and errors, and for
    image runs the query image beside its retrieved keyframe."""
    n = len(stream)
    streams = {name: (s.evaluated(), s.evaluated_covs(),
                      np.arange(n) if s.valid is None else np.flatnonzero(s.valid))
               for name, s in r.streams.items()}
    errors = None
    if r.groundtruth is not None:
        errors = {name: frame_errors(s.evaluated(), s.reference(r.groundtruth))
                  for name, s in r.streams.items()}
    images = None
    if stream.images is not None:
        from hybridloc.io.datasets import read_rgb
        images = [(read_rgb(q), read_rgb(k) if k else None) for q, k in stream.images]
    return recording.write_recording(path, r.groundtruth, streams, errors, images)


def run_experiment(cfg: RunConfig, stream: MeasurementStream, out: str | Path,
                   title: str = "hybridloc run", progress: bool = True,
                   extra_timings: dict[str, float] | None = None,
                   on_run: Callable[[int, PipelineResult], None] | None = None,
                   inputs: Sequence[str | Path] = (), overwrite: bool = False,
                   folder: OutputFolder | None = None,
                   rerun: str | Path | None = None) -> dict[str, Any]:
    """Run ``cfg.runs`` seeded repetitions (seeds ``cfg.seed + k``) on ``stream``, writing the
    output folder as runs finish (:class:`~hybridloc.io.files.OutputFolder`: ``out`` must hold
    none of ``inputs``; a non-empty earlier output is replaced only with ``overwrite``, and only
    once the first run is written; a run that fails before leaves nothing). Returns the metrics
    document. A KeyboardInterrupt leaves the finished runs' results (``complete: false``) and
    is raised again. ``folder``: an output folder already staged (the demo writes its generated
    inputs there first; ``out``, ``inputs`` and ``overwrite`` are then its own). ``rerun``: also
    write a rerun recording of the first run to this ``.rrd`` file
    (:mod:`hybridloc.evaluation.recording`)."""
    cfg = resolve_config(cfg)
    cfg = decide_cv_acc(cfg, stream)
    cfg = decide_prior_noise(cfg, stream)
    # every part is built before the folder is written: a bad configuration leaves nothing
    frontend = make_frontend(cfg)
    backends = make_backends(cfg)
    make_motion(cfg.motion, stream)
    folder = folder or OutputFolder(out, inputs, overwrite)
    try:
        return _run_into(folder, cfg, stream, frontend, backends, title, progress,
                         extra_timings, on_run, rerun)
    finally:
        folder.abort()                # nothing is left of a run that failed before committing


def _run_into(folder: OutputFolder, cfg: RunConfig, stream: MeasurementStream, frontend,
              backends: list, title: str, progress: bool,
              extra_timings: dict[str, float] | None,
              on_run: Callable[[int, PipelineResult], None] | None,
              rerun: str | Path | None = None) -> dict[str, Any]:
    out = folder.path
    write_text(out / "config.toml", cfgmod.dumps(cfg))
    if stream.groundtruth is not None:
        write_tum(out / "groundtruth.txt", stream.groundtruth)
    results: list[PipelineResult] = []
    per_run: list[dict] = []
    figures: list[str] = []
    it = range(cfg.runs)
    if progress and cfg.runs > 1:
        from tqdm import tqdm
        it = tqdm(it, desc="runs", unit="run")
    doc: dict[str, Any] = {}
    try:
        for k in it:
            seed = cfg.seed + k
            motion = make_motion(cfg.motion, stream)
            r = run_pipeline(stream, motion, frontend, backends, seed, progress=progress,
                             priors=cfg.backend.priors, prior_model=prior_model(cfg.backend))
            results.append(r)
            per_run.append(evaluate(r) if r.groundtruth is not None else {})
            write_run(out, k, r)
            if k == 0:
                figures = write_figures(out, results)
                if rerun:
                    write_rerun(rerun, r, stream)
            doc = metrics_document(results, per_run, cfg.runs, stream, extra_timings)
            write_json(out / "metrics.json", doc)
            write_tables(out, doc)
            write_text(out / "report.md", report_markdown(doc, title, figures))
            if k == 0:
                out = folder.commit()        # the first run is written: it replaces any earlier
            if "pf" in per_run[-1]:
                log.info("run %d (seed %d) done: pf mean translation error %.4f m", k, seed,
                         per_run[-1]["pf"]["translation"]["mean"])
            if on_run:
                on_run(k, r)
        if len(results) > 1 and results[0].groundtruth is not None:
            write_distributions(out, results)    # the first run's figures are written
    except KeyboardInterrupt:
        if results and folder.committed:
            doc = metrics_document(results, per_run, cfg.runs, stream, extra_timings)
            write_json(out / "metrics.json", doc)
            write_tables(out, doc)
            write_text(out / "report.md", report_markdown(doc, title, figures))
            if len(results) > 1 and results[0].groundtruth is not None:
                write_distributions(out, results)
        log.warning("interrupted: %d of %d runs finished and written to %s", len(results),
                    cfg.runs, folder.target)
        raise
    return doc
