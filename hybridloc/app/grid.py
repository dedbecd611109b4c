"""Experiment grids: a base run configuration and the axes to vary, expanded into cells.

A grid file (TOML)::

    [vars]                      # ${name} in any string below; `--var name=value` overrides
    data = "../shared/data"

    [base]                      # a run configuration, as `hybridloc run --config` reads it
    runs = 1
    [base.motion]
    source = "oracle"
    [base.backend]
    names = ["isam2"]

    [streams.chess_dsac_rgb]    # named inputs ([input] fields); the `stream` axis picks them
    measurements = "${data}/7scenes_relocalizer_estimates/estimates/chess_dsac_rgb.txt"
    groundtruth = "${data}/7scenes_relocalizer_estimates/groundtruth/chess_test.txt"

    [axes]                      # the product of these lists
    stream = ["chess_dsac_rgb"] # (default: every stream, in file order)
    seed = [0, 1, 2]
    "motion.source" = ["oracle", "constant-velocity"]

    [[zip]]                     # axes varied together (equal lengths), in product with the rest
    "backend.robust" = ["none", "huber"]
    "backend.motion_factors" = ["between", "constant-velocity"]

An axis is ``stream``, ``seed``, ``runs`` or ``SECTION.FIELD`` of the run configuration
(``filter.FIELD`` for any particle filter field, ``filter.preset`` too). Relative paths are
taken from the working directory, as ``hybridloc run`` takes them. Every cell is checked
(:func:`hybridloc.app.config.from_dict`) when the grid is read, before any work.
"""
from __future__ import annotations

import itertools
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from hybridloc.app import config as C
from hybridloc.errors import ConfigError
from hybridloc.io.files import check_regular_file

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

GRID_KEYS = {"vars", "base", "streams", "axes", "zip"}
SECTIONS = ("input", "motion", "filter", "backend")
_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}")


@dataclass(frozen=True)
class Cell:
    """One run of a grid: ``name`` (its folder under the sweep's ``cells/``), the values of the
    varied axes, and the full run configuration as a TOML-shaped dict."""

    name: str
    values: dict[str, Any]
    config: dict[str, Any]

    def run_config(self) -> C.RunConfig:
        return C.from_dict(self.config)


@dataclass
class Grid:
    """A parsed grid: the axes (name -> values, product and zipped groups in order) and the
    cells they expand to."""

    source: str
    axes: dict[str, list[Any]]
    cells: list[Cell] = field(default_factory=list)


def _substitute(obj: Any, variables: Mapping[str, str], where: str) -> Any:
    if isinstance(obj, str):
        def repl(m: re.Match) -> str:
            if m.group(1) not in variables:
                raise ConfigError(f"{where}: ${{{m.group(1)}}} is not defined in [vars] or "
                                  "--var")
            return str(variables[m.group(1)])
        return _VAR.sub(repl, obj)
    if isinstance(obj, list):
        return [_substitute(x, variables, where) for x in obj]
    if isinstance(obj, dict):
        return {k: _substitute(v, variables, where) for k, v in obj.items()}
    return obj


def _set_field(cfg: dict[str, Any], axis: str, value: Any, streams: Mapping[str, dict]
               ) -> None:
    if axis == "stream":
        inp = dict(cfg.get("input", {}))
        for k in ("measurements", "fused", "unfused", "images"):
            inp.pop(k, None)                   # a stream names all of its inputs
        inp.update(streams[value])
        cfg["input"] = inp
    elif axis in ("seed", "runs"):
        cfg[axis] = value
    else:
        section, name = axis.split(".", 1)
        cfg[section] = {**cfg.get(section, {}), name: value}


def _check_axis(axis: str, values: Any, streams: Mapping[str, dict], source: str) -> list:
    if not isinstance(values, list) or not values:
        raise ConfigError(f"{source}: axis {axis!r} must be a non-empty list")
    if axis == "stream":
        unknown = [v for v in values if v not in streams]
        if unknown:
            raise ConfigError(f"{source}: stream(s) {', '.join(map(repr, unknown))} not in "
                              f"[streams] (have: {', '.join(streams) or 'none'})")
    elif axis not in ("seed", "runs"):
        section, _, name = axis.partition(".")
        if section not in SECTIONS or not name:
            raise ConfigError(f"{source}: axis {axis!r}: expected stream, seed, runs or "
                              f"SECTION.FIELD with SECTION one of {', '.join(SECTIONS)}")
    if len({repr(v) for v in values}) != len(values):
        raise ConfigError(f"{source}: axis {axis!r} lists a value twice")
    return values


def _slug(value: Any) -> str:
    if isinstance(value, str) and ("/" in value or "\\" in value):
        value = Path(value).stem
    if isinstance(value, list):
        value = "+".join(map(str, value))
    text = re.sub(r"[^A-Za-z0-9.+_-]+", "-", str(value)).strip("-")
    return text[:40] or "x"


def cell_name(values: Mapping[str, Any]) -> str:
    """The folder name of a cell: ``axis=value`` pairs joined by ``__`` (``stream`` first)."""
    parts = [f"{k.split('.')[-1]}={_slug(v)}" for k, v in values.items()]
    return "__".join(parts) or "base"


def parse_grid(doc: dict[str, Any], source: str = "grid",
               variables: Mapping[str, str] | None = None) -> Grid:
    """Expand a grid document (see the module docstring) into its cells, each checked."""
    unknown = sorted(set(doc) - GRID_KEYS)
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {', '.join(map(repr, unknown))}; expected "
                          f"{', '.join(sorted(GRID_KEYS))}")
    vars_ = {str(k): str(v) for k, v in doc.get("vars", {}).items()}
    vars_.update(variables or {})
    doc = _substitute({k: v for k, v in doc.items() if k != "vars"}, vars_, source)
    base = doc.get("base", {})
    streams = doc.get("streams", {})
    if not isinstance(base, dict) or not isinstance(streams, dict):
        raise ConfigError(f"{source}: [base] and [streams] must be tables")
    for name, s in streams.items():
        if not isinstance(s, dict):
            raise ConfigError(f"{source}: [streams.{name}] must be a table of [input] fields")
    axes_doc = doc.get("axes", {})
    zips = doc.get("zip", [])
    if not isinstance(axes_doc, dict) or not isinstance(zips, list):
        raise ConfigError(f"{source}: [axes] must be a table and [[zip]] an array of tables")
    if streams and "stream" not in axes_doc and not any("stream" in z for z in zips):
        axes_doc = {"stream": list(streams), **axes_doc}
    groups: list[dict[str, list]] = [{k: _check_axis(k, v, streams, source)}
                                     for k, v in axes_doc.items()]
    for i, z in enumerate(zips):
        if not isinstance(z, dict) or not z:
            raise ConfigError(f"{source}: [[zip]] #{i + 1} must be a non-empty table")
        lens = {len(_check_axis(k, v, streams, source)) for k, v in z.items()}
        if len(lens) != 1:
            raise ConfigError(f"{source}: the axes of [[zip]] #{i + 1} "
                              f"({', '.join(z)}) must have equal lengths")
        groups.append(dict(z))
    names = [k for g in groups for k in g]
    dup = sorted({k for k in names if names.count(k) > 1})
    if dup:
        raise ConfigError(f"{source}: axis {', '.join(map(repr, dup))} given twice")
    axes = {k: v for g in groups for k, v in g.items()}
    grid = Grid(source, axes)
    choices = [list(zip(*g.values())) for g in groups]
    seen: dict[str, int] = {}
    for combo in itertools.product(*choices):
        values: dict[str, Any] = {}
        for g, picked in zip(groups, combo):
            values.update(zip(g, picked))
        cfg = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items()}
        for axis, value in values.items():
            _set_field(cfg, axis, value, streams)
        name = cell_name(values)
        if name in seen:                       # two values with the same slug
            seen[name] += 1
            name = f"{name}__{seen[name]}"
        else:
            seen[name] = 0
        try:
            C.from_dict(cfg)
        except ConfigError as e:
            raise ConfigError(f"{source}: cell {name}: {e}") from None
        grid.cells.append(Cell(name, values, cfg))
    return grid


def load_grid(path: str | Path, variables: Mapping[str, str] | None = None) -> Grid:
    """Read and expand a grid file."""
    path = Path(path)
    try:
        check_regular_file(path)
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: grid file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML ({e})") from None
    return parse_grid(doc, str(path), variables)


def parse_var(text: str) -> tuple[str, str]:
    """``--var NAME=VALUE``."""
    key, sep, value = text.partition("=")
    if not sep or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", key.strip()):
        raise ConfigError(f"--var {text!r}: expected NAME=VALUE")
    return key.strip(), value
