"""Frontends and backends by name, and the parts a run configuration names.

:data:`FRONTENDS` and :data:`BACKENDS` are the two built-in tables a new frontend or backend is
added to (its class and one entry). Other packages register theirs as entry points in the
groups ``hybridloc.frontends`` and ``hybridloc.backends`` (name -> class, e.g.
``mysmoother = "mypackage.smoother:MySmoother"``); a plugin whose import fails is left out with
a warning in the log that names it and the error, and a plugin never replaces a built-in name.
:func:`make_frontend`, :func:`make_backends` and
:func:`make_filter_config` build what a :class:`~hybridloc.app.config.RunConfig` asks for, its
``auto`` fields already decided (:func:`~hybridloc.app.config.resolve`, once per run).
"""
from __future__ import annotations

import logging
from importlib.metadata import entry_points
from typing import Any

import numpy as np

from hybridloc.app.config import BackendConfig, RunConfig, is_resolved
from hybridloc.backends.batch import BatchSmoother
from hybridloc.backends.isam2 import SlidingWindowISAM2
from hybridloc.backends.measurement_noise import MeasurementPriors
from hybridloc.errors import ConfigError
from hybridloc.frontends.pf.filter import ParticleFilterFrontend, PFConfig, preset

#: Filter frontends by name.
FRONTENDS: dict[str, type] = {"pf": ParticleFilterFrontend}
#: Backends by name: streaming (``isam2``: ``start``/``add``/``finish``, see
#: :class:`~hybridloc.app.localizer.StreamingBackend`) or offline (``batch``: ``run`` over the
#: whole stream at the end, :class:`~hybridloc.app.localizer.OfflineBackend`).
BACKENDS: dict[str, type] = {"isam2": SlidingWindowISAM2, "batch": BatchSmoother}


log = logging.getLogger("hybridloc")

#: Entry point groups of plugins.
FRONTEND_GROUP = "hybridloc.frontends"
BACKEND_GROUP = "hybridloc.backends"


def plugins(group: str, builtin: dict[str, type]) -> dict[str, type]:
    """The classes other packages register under an entry point ``group``; one whose import
    fails, or that names a built-in, is left out and the log says so."""
    out: dict[str, type] = {}
    for ep in entry_points(group=group):
        dist = getattr(ep, "dist", None)
        where = f"{ep.value}" + (f" (package {dist.name})" if dist is not None else "")
        if ep.name in builtin:
            log.warning("%s plugin %r from %s is ignored: the name is built in", group,
                        ep.name, where)
            continue
        try:
            out[ep.name] = ep.load()
        except ImportError as e:
            log.warning("%s plugin %r is hidden: importing %s failed (%s: %s)", group, ep.name,
                        where, type(e).__name__, e)
    return out


def available_frontends() -> dict[str, type]:
    """Filter frontends by name: the built-in ``pf`` and the plugins of
    :data:`FRONTEND_GROUP`."""
    return {**plugins(FRONTEND_GROUP, FRONTENDS), **FRONTENDS}


def available_backends() -> dict[str, type]:
    """Backends by name: the built-in ``isam2`` and ``batch`` and the plugins of
    :data:`BACKEND_GROUP`."""
    return {**plugins(BACKEND_GROUP, BACKENDS), **BACKENDS}


def make_backend(name: str, options: dict[str, Any]):
    """A backend by name, configured from ``options`` (keys its config class does not have are
    ignored, so that one ``[backend]`` table serves every backend)."""
    backends = BACKENDS if name in BACKENDS else available_backends()
    if name not in backends:
        raise ConfigError(f"unknown backend {name!r}; one of none, {', '.join(sorted(backends))}")
    cls: Any = backends[name]
    cfg_cls = cls.config_class
    names = set(cfg_cls.__dataclass_fields__)
    return cls(cfg_cls(**{k: v for k, v in options.items() if k in names}))


def make_filter_config(cfg: RunConfig) -> PFConfig:
    """The particle filter configuration of a run (preset plus overrides), validated."""
    ov = dict(cfg.filter.overrides)
    if "measurement_cov" in ov and ov["measurement_cov"] is not None:
        ov["measurement_cov"] = tuple(float(x) for x in np.ravel(ov["measurement_cov"]))
    return preset(cfg.filter.preset, **ov)


def _require_resolved(cfg: RunConfig) -> None:
    if not is_resolved(cfg):
        raise ConfigError("the run configuration still has 'auto' fields: resolve it first "
                          "(hybridloc.app.config.resolve)")


def make_frontend(cfg: RunConfig) -> ParticleFilterFrontend:
    """The particle filter frontend of a configuration; it reports its updates when the
    backend's priors are ``update``."""
    _require_resolved(cfg)
    return ParticleFilterFrontend(make_filter_config(cfg),
                                  report_updates=cfg.backend.priors == "update")


def prior_model(backend: BackendConfig) -> MeasurementPriors:
    """The measurement priors' error model of a ``[backend]`` table (``prior_calibration``,
    ``prior_inflation``; used when ``priors = "measurement"``), of a resolved configuration
    (``prior_shared`` a number)."""
    if backend.prior_shared == "auto":
        raise ConfigError("prior_shared is still 'auto': resolve the configuration first "
                          "(hybridloc.app.config.resolve)")
    if isinstance(backend.prior_shared, str):
        raise ConfigError(f"prior_shared is still {backend.prior_shared!r}: it is measured on "
                          "the CNN's training part when the stream is loaded "
                          "(hybridloc.app.experiment.decide_prior_noise); give the number an "
                          "earlier run's config.toml recorded")
    return MeasurementPriors.from_config(backend.prior_calibration, backend.prior_inflation,
                                         backend.prior_gate, backend.prior_consensus,
                                         backend.prior_shared, backend.prior_readmit)


def make_backends(cfg: RunConfig) -> list:
    """The backends a configuration names, each configured from its ``[backend]`` table."""
    _require_resolved(cfg)
    opts = {k: v for k, v in vars(cfg.backend).items() if k not in ("names", "priors")}
    return [make_backend(n, opts) for n in cfg.backends()]
