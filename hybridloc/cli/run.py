"""``hybridloc run``: configuration from TOML and flags, then the experiment."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from hybridloc.app import config as C
from hybridloc.app.experiment import prepare_config, run_experiment
from hybridloc.app.sources import load_stream, run_inputs
from hybridloc.errors import ConfigError, InputError
from hybridloc.io.datasets import read_tum_rgbd
from hybridloc.io.files import OutputFolder


def parse_cv_acc(text: str) -> dict:
    """``--cv-acc``: ``measured``, ``motion`` or ``ROT,TRANS`` (rad/s and m/s per sqrt(s),
    both > 0)."""
    if text.strip() == "measured":
        return {"cv_acc_source": "measurements"}
    if text.strip() == "motion":
        return {"cv_acc_source": "motion"}
    parts = text.split(",")
    try:
        rot, trans = (float(x) for x in parts)
    except ValueError:
        raise ConfigError(f"--cv-acc {text!r}: expected 'measured', 'motion' or ROT,TRANS "
                          "(two numbers)") from None
    if not (rot > 0 and trans > 0):
        raise ConfigError(f"--cv-acc {text!r}: both accelerations must be > 0")
    return {"cv_acc_source": "config", "cv_acc_rot": rot, "cv_acc_trans": trans}


#: Every ``hybridloc run`` flag that sets one configuration field: flag (argparse dest) ->
#: (section, field); section None for the top level. A flag left out keeps the config file's
#: value (or the default).
FLAG_FIELDS: dict[str, tuple[str | None, str]] = {
    "measurements": ("input", "measurements"), "fused": ("input", "fused"),
    "unfused": ("input", "unfused"), "feed": ("input", "feed"),
    "groundtruth": ("input", "groundtruth"), "measurement_covs": ("input", "measurement_covs"),
    "format": ("input", "format"), "groundtruth_format": ("input", "groundtruth_format"),
    "images": ("input", "images"), "model": ("input", "model"),
    "max_unmatched": ("input", "max_unmatched"), "times": ("input", "times"),
    "rate": ("input", "rate"),
    "cnn_candidates": ("input", "cnn_candidates"), "cnn_select": ("input", "cnn_select"),
    "cnn_feature_width": ("input", "cnn_feature_width"), "cnn_refine": ("input", "cnn_refine"),
    "cnn_cov_calibration": ("input", "cnn_cov_calibration"),
    "motion": ("motion", "source"), "motion_rot_std": ("motion", "rot_std"),
    "motion_trans_std": ("motion", "trans_std"),
    "oracle_factor_std": ("motion", "oracle_factor_std"),
    "odometry_scale": ("motion", "odometry_scale"), "vo_tracker": ("motion", "vo_tracker"),
    "particles": ("filter", "n_particles"), "pf_engine": ("filter", "engine"),
    "pf_device": ("filter", "device"), "pf_dtype": ("filter", "dtype"),
    "lag": ("backend", "lag_frames"), "robust": ("backend", "robust"),
    "priors": ("backend", "priors"), "motion_factors": ("backend", "motion_factors"),
    "runs": (None, "runs"), "seed": (None, "seed"),
}
#: Flags whose text is parsed into several fields: flag -> parser returning {field: value}.
PARSED_FLAGS = {
    "backend": ("backend", lambda text: {"names": [b.strip() for b in text.split(",")
                                                   if b.strip()]}),
    "cv_acc": ("backend", parse_cv_acc),
    "vo_dense_first": ("motion", lambda text: {"vo_dense_first": parse_counts(text)}),
}


def parse_counts(text: str) -> list[int]:
    """``--vo-dense-first``: comma-separated iteration counts, or ``none`` (``[]``)."""
    if text.strip().lower() == "none":
        return []
    try:
        return [int(v) for v in text.split(",")]
    except ValueError:
        raise ConfigError(f"--vo-dense-first {text!r}: expected comma-separated integers "
                          "(one per pyramid level, the finest first) or none") from None


def image_motion(folder: str, source: str | None = None) -> str:
    """The motion source of an ``--images`` run on a TUM RGB-D folder. None (not given):
    ``vo`` when every frame has a depth image, else ``constant-velocity``. ``vo`` on a folder
    where no frame has depth is monocular odometry: ``vo-mono``, so that config.toml records
    what ran (and its graph is the monocular one). Any other source is kept, and so is every
    source where the folder cannot be read (the run itself reports what is wrong with it)."""
    if source not in (None, "vo"):
        return source
    try:
        ds = read_tum_rgbd(folder)
    except InputError:
        return source or "constant-velocity"
    depth = [f.depth is not None for f in ds.frames]
    if source is None:
        return "vo" if all(depth) else "constant-velocity"
    return "vo-mono" if not any(depth) else source


def config_from_args(args) -> C.RunConfig:
    """The run configuration: ``--config`` (or the defaults), then every flag given, through
    :data:`FLAG_FIELDS` and :data:`PARSED_FLAGS`; resolved and checked once, before any work."""
    if getattr(args, "pf_backend", None) is not None:
        raise ConfigError("--pf-backend is now --pf-engine (the particle filter's array engine; "
                          "'backend' names the graph smoothers)")
    cfg = C.load(args.config) if args.config else C.RunConfig()
    named = C.named_keys(args.config) if args.config else set()
    sections: dict[str | None, dict] = {"input": {}, "motion": {}, "filter": {}, "backend": {},
                                        None: {}}
    for flag, (section, name) in FLAG_FIELDS.items():
        value = getattr(args, flag, None)
        if value is not None:
            sections[section][name] = value
    for flag, (section, parse) in PARSED_FLAGS.items():
        value = getattr(args, flag, None)
        if value is not None:
            sections[section].update(parse(value))
    inp, filt = sections["input"], dict(cfg.filter.overrides)
    if inp.get("measurements"):
        inp.setdefault("fused", None)
        inp.setdefault("unfused", None)
    filt.update(sections["filter"])
    given = sections["filter"]
    if ("device" in given or "dtype" in given) and "engine" not in given:
        filt["engine"] = "torch"                    # a device or dtype implies torch
    # CNN streams come with sharp per-frame covariances: without a preset named on the command
    # line or in a config file, --images runs take the 'cnn' preset (the 'default' preset's
    # 1000 particles collapse under them)
    images = args.images or ("input", "images") in named
    preset = args.preset or (cfg.filter.preset if ("filter", "preset") in named or not images
                             else "cnn")
    if args.images and ("motion", "source") not in named and "source" not in sections["motion"]:
        # image runs measure their own motion: RGB-D odometry where every frame has depth (it
        # measured better than constant velocity, docs/RESULTS.md section 6), else constant
        # velocity; never the oracle by default (it reads ground truth)
        sections["motion"]["source"] = image_motion(args.images)
    elif args.images and sections["motion"].get("source") == "vo":
        sections["motion"]["source"] = image_motion(args.images, "vo")
    if images and ("input", "feed") not in named and "feed" not in inp:
        # the filter gets the locator's own poses: the fused ones hold the fusion's
        # constant-velocity prediction from earlier frames, which the filter's motion model
        # counts again (measured: docs/RESULTS.md section 4, twenty-eighth session)
        inp["feed"] = C.IMAGE_FEED
    cfg = replace(cfg, input=replace(cfg.input, **inp),
                  motion=replace(cfg.motion, **sections["motion"]),
                  filter=C.FilterConfig(preset, filt),
                  backend=replace(cfg.backend, **sections["backend"]), **sections[None])
    return prepare_config(cfg)


def cnn_stream(cfg: C.RunConfig, device: str = "cpu", train_data: str | None = None,
               progress: bool = True):
    """The CNN measurement stream of ``--images`` (training the model first when asked)."""
    if train_data and cfg.input.model and not (Path(cfg.input.model) / "model.json").exists():
        from hybridloc.frontends.cnn.training import TrainConfig, train
        train(train_data, cfg.input.model, cfg=TrainConfig(device=device), progress=progress)
    return load_stream(cfg, device, progress)


def check_rerun(path: str, inputs: list[str]) -> None:
    """``--rerun FILE.rrd``: the SDK is installed, the file is not an input or a folder."""
    from hybridloc.evaluation.recording import require_rerun
    require_rerun()
    p = Path(path)
    if p.is_dir():
        raise InputError("--rerun names a folder; give a .rrd file name", path)
    if any(p.resolve() == Path(i).resolve() for i in inputs):
        raise InputError("--rerun names an input of the run", path)


def command(args) -> int:
    cfg = config_from_args(args)
    for p in (cfg.input.measurements, cfg.input.fused, cfg.input.unfused, cfg.input.groundtruth,
              cfg.input.measurement_covs):
        if p and not Path(p).exists():
            raise InputError("file not found", p)
    inputs = run_inputs(cfg, [args.train_data, args.config])
    OutputFolder.check(args.out, inputs, args.overwrite)      # before any work
    if args.rerun:
        check_rerun(args.rerun, inputs)
    stream, extra = cnn_stream(cfg, args.device, args.train_data, not args.quiet)
    doc = run_experiment(cfg, stream, args.out, title=f"hybridloc run: {Path(args.out).name}",
                         progress=not args.quiet, extra_timings=extra, inputs=inputs,
                         overwrite=args.overwrite, rerun=args.rerun)
    if not args.quiet:
        print(summary(doc, args.out))
    return 0


def summary(doc, out) -> str:
    if not doc.get("groundtruth", True):
        lat = doc.get("latency_ms", {}).get("total")
        return (f"wrote {out}/ (trajectories, covariances, config.toml, report.md, figures) for "
                f"{len(doc['runs'])} run(s); no ground truth, so no metrics (hybridloc evaluate "
                "gives them later)" + (f"; latency per frame p50 {lat['p50']:.2f} ms, p95 "
                                       f"{lat['p95']:.2f} ms" if lat else ""))
    lines = [f"wrote {out}/ (metrics.json, report.md, figures); mean over "
             f"{len(doc['runs'])} run(s):",
             f"  {'stream':<16}{'mean dt (m)':>12}{'median dt':>11}{'max dt':>9}{'mean dR':>9}"]
    for n in doc["runs"][0]["streams"]:
        ss = [r["streams"][n] for r in doc["runs"]]
        m = lambda a, b: sum(s[a][b] for s in ss) / len(ss)  # noqa: E731
        lines.append(f"  {n:<16}{m('translation', 'mean'):>12.4f}"
                     f"{m('translation', 'median'):>11.4f}{m('translation', 'max'):>9.3f}"
                     f"{m('rotation', 'mean'):>9.4f}")
    return "\n".join(lines)
