"""``hybridloc run``: configuration from TOML and flags, then the experiment."""
from __future__ import annotations

from pathlib import Path

from hybridloc.app import config as C
from hybridloc.errors import ConfigError, InputError


def parse_cv_acc(text: str) -> dict:
    """``--cv-acc``: ``measured`` or ``ROT,TRANS`` (rad/s and m/s per sqrt(s), both > 0)."""
    if text.strip() == "measured":
        return {"cv_acc_source": "measurements"}
    parts = text.split(",")
    try:
        rot, trans = (float(x) for x in parts)
    except ValueError:
        raise ConfigError(f"--cv-acc {text!r}: expected 'measured' or ROT,TRANS (two numbers)"
                          ) from None
    if not (rot > 0 and trans > 0):
        raise ConfigError(f"--cv-acc {text!r}: both accelerations must be > 0")
    return {"cv_acc_source": "config", "cv_acc_rot": rot, "cv_acc_trans": trans}


def config_from_args(args) -> C.RunConfig:
    cfg = C.load(args.config) if args.config else C.RunConfig()
    inp = {k: getattr(args, k) for k in ("measurements", "fused", "unfused", "feed",
                                          "groundtruth", "measurement_covs", "format",
                                          "groundtruth_format",
                                          "images", "model", "cnn_candidates", "cnn_select")
           if getattr(args, k, None) is not None}
    if inp.get("measurements"):
        inp.setdefault("fused", None)
        inp.setdefault("unfused", None)
    motion = {"source": args.motion} if args.motion else {}
    if args.motion_rot_std is not None:
        motion["rot_std"] = args.motion_rot_std
    if args.motion_trans_std is not None:
        motion["trans_std"] = args.motion_trans_std
    if args.oracle_factor_std is not None:
        motion["oracle_factor_std"] = args.oracle_factor_std
    filt = dict(cfg.filter.overrides)
    # CNN streams come with sharp per-frame covariances: without a preset named on the command
    # line or in a config file, --images runs take the 'cnn' preset (the 'default' preset's
    # 1000 particles collapse under them)
    preset = args.preset or (cfg.filter.preset if args.config or not args.images else "cnn")
    if args.particles is not None:
        filt["n_particles"] = args.particles
    if args.pf_backend is not None:
        filt["backend"] = args.pf_backend
    if args.pf_device is not None or args.pf_dtype is not None:
        filt["backend"] = args.pf_backend or "torch"
        filt["device"] = args.pf_device or filt.get("device", "cpu")
        filt["dtype"] = args.pf_dtype or filt.get("dtype", "float64")
    backend = {}
    if args.backend is not None:
        backend["names"] = [b.strip() for b in args.backend.split(",") if b.strip()]
    if args.lag is not None:
        backend["lag_frames"] = args.lag
    if args.robust is not None:
        backend["robust"] = args.robust
    if args.priors is not None:
        backend["priors"] = args.priors
    if args.motion_factors is not None:
        backend["motion_factors"] = args.motion_factors
    if args.cv_acc is not None:
        backend.update(parse_cv_acc(args.cv_acc))
    from dataclasses import replace
    cfg = replace(cfg, input=replace(cfg.input, **inp), motion=replace(cfg.motion, **motion),
                  filter=C.FilterConfig(preset, filt), backend=replace(cfg.backend, **backend),
                  runs=args.runs if args.runs is not None else cfg.runs,
                  seed=args.seed if args.seed is not None else cfg.seed)
    if cfg.runs < 1:
        raise ConfigError(f"--runs must be >= 1, got {cfg.runs}")
    # fail early, before any work, on names that do not exist
    from hybridloc.app.experiment import resolve_config
    from hybridloc.app.registry import make_backends, make_frontend
    cfg = resolve_config(cfg)
    make_frontend(cfg)
    make_backends(cfg)
    from hybridloc.app.pipeline import PRIORS
    if cfg.backend.priors not in PRIORS:
        raise ConfigError(f"backend priors must be one of {PRIORS}, got {cfg.backend.priors!r}")
    return cfg


def cnn_stream(cfg: C.RunConfig, device: str = "cpu", train_data: str | None = None,
               progress: bool = True):
    """The CNN measurement stream of ``--images`` (training the model first when asked)."""
    from hybridloc.frontends.cnn.source import CNNConfig, CNNMeasurements
    if not cfg.input.model:
        raise ConfigError("--images needs --model (a folder of 'hybridloc train')")
    if not Path(cfg.input.images).is_dir():
        raise InputError("folder not found", cfg.input.images)
    if train_data and not (Path(cfg.input.model) / "model.json").exists():
        from hybridloc.frontends.cnn.training import TrainConfig, train
        train(train_data, cfg.input.model, cfg=TrainConfig(device=device), progress=progress)
    feed = cfg.input.feed if cfg.input.feed in ("fused", "unfused") else "fused"
    cnn = CNNConfig(feed=feed, candidates=cfg.input.cnn_candidates, select=cfg.input.cnn_select)
    return CNNMeasurements(cfg.input.images, cfg.input.model, cnn, device, progress).load()


def command(args) -> int:
    from hybridloc.app.experiment import run_experiment
    from hybridloc.app.sources import FileMeasurements
    cfg = config_from_args(args)
    for p in (cfg.input.measurements, cfg.input.fused, cfg.input.unfused, cfg.input.groundtruth,
              cfg.input.measurement_covs):
        if p and not Path(p).exists():
            raise InputError("file not found", p)
    extra = None
    if cfg.input.images:
        stream = cnn_stream(cfg, args.device, args.train_data, not args.quiet)
        extra = {f"cnn_{k}": v for k, v in stream.info["cnn_ms_per_frame"].items()}
    else:
        stream = FileMeasurements(cfg.input).load()
    doc = run_experiment(cfg, stream, args.out, title=f"hybridloc run: {Path(args.out).name}",
                         progress=not args.quiet, extra_timings=extra)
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
