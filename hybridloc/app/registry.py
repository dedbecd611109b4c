"""Frontends and backends by name, and the parts a run configuration names.

:data:`FRONTENDS` and :data:`BACKENDS` are the two tables a new frontend or backend is added
to (its class and one entry); :func:`make_frontend`, :func:`make_backends` and
:func:`make_filter_config` build what a :class:`~hybridloc.app.config.RunConfig` asks for, its
``auto`` fields already decided (:func:`~hybridloc.app.config.resolve`, once per run).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from hybridloc.app.config import RunConfig, is_resolved
from hybridloc.backends.batch import BatchSmoother
from hybridloc.backends.isam2 import SlidingWindowISAM2
from hybridloc.errors import ConfigError
from hybridloc.frontends.pf.filter import ParticleFilterFrontend, PFConfig, preset

#: Filter frontends by name.
FRONTENDS: dict[str, type] = {"pf": ParticleFilterFrontend}
#: Backends by name: streaming (``isam2``: ``start``/``add``/``finish``, see
#: :class:`~hybridloc.app.localizer.StreamingBackend`) or offline (``batch``: ``run`` over the
#: whole stream at the end, :class:`~hybridloc.app.localizer.OfflineBackend`).
BACKENDS: dict[str, type] = {"isam2": SlidingWindowISAM2, "batch": BatchSmoother}


def available_frontends() -> dict[str, type]:
    """Filter frontends by name (``pf``)."""
    return dict(FRONTENDS)


def available_backends() -> dict[str, type]:
    """Backends by name (``isam2``, ``batch``)."""
    return dict(BACKENDS)


def make_backend(name: str, options: dict[str, Any]):
    """A backend by name, configured from ``options`` (keys its config class does not have are
    ignored, so that one ``[backend]`` table serves every backend)."""
    if name not in BACKENDS:
        raise ConfigError(f"unknown backend {name!r}; one of none, {', '.join(sorted(BACKENDS))}")
    cls: Any = BACKENDS[name]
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


def make_backends(cfg: RunConfig) -> list:
    """The backends a configuration names, each configured from its ``[backend]`` table."""
    _require_resolved(cfg)
    opts = {k: v for k, v in vars(cfg.backend).items() if k not in ("names", "priors")}
    return [make_backend(n, opts) for n in cfg.backends()]
