"""Run the cells of a grid (:mod:`hybridloc.app.grid`) on an engine, resumably, and summarize.

Sweep folder::

    grid.toml                   the grid as given (variables substituted in the cells)
    cells/<cell>/               an ordinary ``hybridloc run`` output folder per cell (its
                                config.toml reruns it alone) plus sweep_cell.json (the cell's
                                axis values and grid configuration; written last: a cell
                                holding it and a complete metrics.json is finished)
    summary.csv                 one row per cell and estimate stream (see SUMMARY_FIELDS)
    summary.md                  the same as tables, the failed cells, the figures
    sweep_<axis>.png            error against each varied setting, per stream
    failures.json               the error of every failed cell (absent when none failed)

Engines: ``local`` (a process pool, one cell per process at a time) and ``ray`` (one Ray task
per cell, on a local Ray or the cluster at ``address``). A cell is a pure function of its
configuration and seed, so the numbers do not depend on the engine or the worker count.
"""
from __future__ import annotations

import csv
import io
import json
import logging
import os
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from hybridloc.app import config as C
from hybridloc.app.experiment import prepare_config, run_experiment
from hybridloc.app.grid import Cell, Grid
from hybridloc.app.sources import load_stream, run_inputs
from hybridloc.errors import ConfigError, HybridlocError
from hybridloc.evaluation import plots
from hybridloc.io.files import write_json, write_text

log = logging.getLogger("hybridloc")

ENGINES = ("local", "ray")
CELL_FILE = "sweep_cell.json"
#: Metric columns of summary.csv: each the mean over the cell's runs of the per-run value
#: (translation in m, rotation chordal and in degrees); ``*_ratio``: over the fed raw stream's;
#: ``anees``: the stream's ANEES (6 when its covariances are right; empty without covariances).
METRIC_FIELDS = ("translation_mean", "translation_median", "translation_max", "rotation_mean",
                 "rotation_deg_mean", "ate_rmse", "translation_mean_ratio",
                 "translation_max_ratio", "anees")
#: Environment variables that bound the threads of numerical libraries in a worker.
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


@dataclass
class CellOutcome:
    """What became of one cell: ``status`` is ``done``, ``skipped`` (already complete) or
    ``failed`` (``error`` says why); ``seconds``: its wall time in the worker."""

    name: str
    status: str
    error: str = ""
    seconds: float = 0.0


@dataclass
class SweepResult:
    """The outcome of every cell and the summary rows (:data:`METRIC_FIELDS` per stream)."""

    outcomes: list[CellOutcome]
    rows: list[dict[str, Any]] = field(default_factory=list)

    @property
    def failed(self) -> list[CellOutcome]:
        return [o for o in self.outcomes if o.status == "failed"]


def cell_folder(out: Path, cell: Cell) -> Path:
    return out / "cells" / cell.name


def _cell_record(cell: Cell) -> dict[str, Any]:
    return json.loads(json.dumps({"name": cell.name, "values": cell.values,
                                  "config": cell.config}))


def cell_state(folder: Path, cell: Cell) -> str:
    """``missing``, ``complete`` (its record matches and metrics.json says complete),
    ``other`` (it records another configuration) or ``unfinished``."""
    if not folder.exists():
        return "missing"
    rec_path = folder / CELL_FILE
    if not rec_path.is_file():
        return "unfinished"
    try:
        rec = json.loads(rec_path.read_text())
        doc = json.loads((folder / "metrics.json").read_text())
    except (OSError, ValueError):
        return "unfinished"
    if rec.get("config") != _cell_record(cell)["config"]:
        return "other"
    return "complete" if doc.get("complete") else "unfinished"


def run_cell(config: dict[str, Any], record: dict[str, Any], out: str, overwrite: bool,
             cwd: str | None = None, log_level: int = logging.WARNING) -> dict[str, Any]:
    """Run one cell into ``out`` (an ordinary run output folder, then its record): the worker
    function of both engines. Returns ``{"status", "error", "seconds"}``; an error of the cell
    is returned, not raised, so that it does not stop the others."""
    t0 = time.perf_counter()
    logging.getLogger("hybridloc").setLevel(log_level)
    if cwd and Path(cwd).is_dir():
        os.chdir(cwd)                 # relative input paths, as the sweep's caller gave them
    try:
        cfg = prepare_config(C.from_dict(config))
        stream, extra = load_stream(cfg, progress=False)
        run_experiment(cfg, stream, out, title=f"sweep cell {record['name']}", progress=False,
                       extra_timings=extra, inputs=run_inputs(cfg), overwrite=overwrite)
        write_json(Path(out) / CELL_FILE, record)
        return {"status": "done", "error": "", "seconds": time.perf_counter() - t0}
    except HybridlocError as e:
        err = str(e)
    except Exception as e:                          # noqa: BLE001 - reported per cell
        tb = traceback.extract_tb(e.__traceback__)
        where = f" at {Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else ""
        err = f"{type(e).__name__}: {e}{where}"
    return {"status": "failed", "error": err, "seconds": time.perf_counter() - t0}


Task = tuple[Cell, dict[str, Any]]
Runner = Callable[[Sequence[Task]], Iterator[tuple[Cell, dict[str, Any]]]]


def _thread_env(workers: int) -> dict[str, str]:
    n = max(1, (os.cpu_count() or 1) // max(1, workers))
    return {k: os.environ.get(k, str(n)) for k in THREAD_VARS}


def _local_runner(workers: int) -> Runner:
    def run(tasks: Sequence[Task]) -> Iterator[tuple[Cell, dict[str, Any]]]:
        env = _thread_env(workers)
        saved = {k: os.environ.get(k) for k in env}
        os.environ.update(env)                      # the spawned workers inherit it
        try:
            yield from _pool_rounds(tasks, workers)
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
    return run


def _pool_rounds(tasks: Sequence[Task], workers: int, fn: Callable[..., dict] = run_cell
                 ) -> Iterator[tuple[Cell, dict[str, Any]]]:
    """Run tasks on a spawned process pool. A worker that dies (a crash in native code, the
    out-of-memory killer) breaks the pool and every cell it had not finished; those are run
    once more, each alone in a one-worker pool (so that a crashing cell takes down only itself,
    and one that ran out of memory beside others gets the machine), and a cell that breaks its
    own pool is reported failed."""
    retry: list[Task] = []
    yield from _pool_round(tasks, workers, fn, retry.append)
    for task in retry:
        yield from _pool_round([task], 1, fn, lambda t: None, failed_twice=True)


#: How often (s) a pool worker checks that the sweep that started it is still alive.
PARENT_POLL = 1.0


def _exit_with_parent(parent: int) -> None:
    """A pool worker's initializer: a daemon thread ends the worker once its sweep process is
    gone (killed by a signal it could not handle, SIGKILL included), instead of leaving it to
    run its cell to the end and write into a sweep folder nobody reads."""
    import threading

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="hybridloc-parent-watch").start()


def _pool_round(tasks: Sequence[Task], workers: int, fn: Callable[..., dict],
                broken: Callable[[Task], None], failed_twice: bool = False
                ) -> Iterator[tuple[Cell, dict[str, Any]]]:
    """One pool over ``tasks``: each finished cell's result; a cell of a broken pool goes to
    ``broken``, or is reported failed when ``failed_twice``."""
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                             initializer=_exit_with_parent, initargs=(os.getpid(),)) as ex:
        futures = {ex.submit(fn, **kw): (cell, kw) for cell, kw in tasks}
        try:
            for f in as_completed(futures):
                cell, kw = futures[f]
                try:
                    yield cell, f.result()
                except BrokenProcessPool:
                    if failed_twice:
                        yield cell, {"status": "failed", "error": "its worker process died "
                                     "twice (a crash or out of memory)", "seconds": 0.0}
                    else:
                        broken((cell, kw))
        except BaseException:
            for f in futures:
                f.cancel()
            raise


def _ray_runner(workers: int | None, address: str | None) -> Runner:
    try:
        import ray
    except ImportError:
        raise ConfigError("--engine ray needs Ray: pip install -e '.[ray]'") from None

    def run(tasks: Sequence[Task]) -> Iterator[tuple[Cell, dict[str, Any]]]:
        started = not ray.is_initialized()
        if started:
            env = _thread_env(workers or os.cpu_count() or 1)
            kw: dict[str, Any] = {"runtime_env": {"env_vars": env}, "log_to_driver": False,
                                  "include_dashboard": False}
            if address:
                kw["address"] = address
            else:
                kw["num_cpus"] = workers or os.cpu_count()
            ray.init(**kw)
        try:
            remote = ray.remote(num_cpus=1, max_retries=0)(run_cell)
            refs = {remote.remote(**kw): cell for cell, kw in tasks}
            pending = list(refs)
            try:
                while pending:
                    done, pending = ray.wait(pending, num_returns=1)
                    for ref in done:
                        try:
                            res = ray.get(ref)
                        except Exception as e:              # noqa: BLE001 - a lost worker
                            res = {"status": "failed", "error": f"ray: {e}", "seconds": 0.0}
                        yield refs[ref], res
            except BaseException:
                for ref in pending:
                    ray.cancel(ref, force=True)
                raise
        finally:
            if started:
                ray.shutdown()
    return run


def make_runner(engine: str, workers: int | None = None, address: str | None = None) -> Runner:
    """The cell runner of an engine (``local``: ``workers`` processes, default the core count;
    ``ray``: Ray tasks, on the cluster at ``address`` or a local Ray of ``workers`` CPUs)."""
    if engine not in ENGINES:
        raise ConfigError(f"--engine {engine!r}: expected one of {', '.join(ENGINES)}")
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    if address and engine != "ray":
        raise ConfigError("--address joins a Ray cluster: it needs --engine ray")
    if engine == "local":
        return _local_runner(workers or os.cpu_count() or 1)
    return _ray_runner(workers, address)


def cell_cost(cell: Cell) -> float:
    """A guess of a cell's run time for scheduling (longest first): the bytes of its input
    pose files, or the image count of an image folder, times its runs."""
    inp = cell.config.get("input", {})
    size = 0.0
    for k in ("measurements", "fused", "unfused"):
        p = inp.get(k)
        if p and Path(p).is_file():
            size += Path(p).stat().st_size
    if inp.get("images") and Path(inp["images"]).is_dir():
        size += 1e4 * sum(1 for _ in Path(inp["images"]).rglob("*.png"))
    return size * float(cell.config.get("runs", 1))


def run_sweep(grid: Grid, out: str | Path, runner: Runner, overwrite: bool = False,
              progress: bool = True, log_level: int = logging.WARNING,
              grid_text: str | None = None) -> SweepResult:
    """Run every cell of ``grid`` not yet complete in ``out`` (see the module docstring),
    rewriting the summary as cells finish; interrupted, it keeps the finished cells. A cell
    folder that records another configuration is replaced only with ``overwrite`` (else that
    cell fails, saying so)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out}: --out is a file; give a folder")
    (out / "cells").mkdir(parents=True, exist_ok=True)
    if grid_text is not None:
        write_text(out / "grid.toml", grid_text)
    outcomes: dict[str, CellOutcome] = {}
    rows: dict[str, list[dict[str, Any]]] = {}        # of the finished cells, read once each
    tasks: list[Task] = []
    for cell in grid.cells:
        folder = cell_folder(out, cell)
        state = cell_state(folder, cell)
        if state == "complete":
            outcomes[cell.name] = CellOutcome(cell.name, "skipped")
            rows[cell.name] = read_cell_rows(cell, folder)
            continue
        if state == "other" and not overwrite:
            outcomes[cell.name] = CellOutcome(
                cell.name, "failed", f"{folder} holds a run of another configuration "
                "(--overwrite replaces it)")
            continue
        tasks.append((cell, {"config": cell.config, "record": _cell_record(cell),
                             "out": str(folder), "overwrite": state != "missing",
                             "cwd": os.getcwd(), "log_level": log_level}))
    tasks.sort(key=lambda task: -cell_cost(task[0]))     # longest first: a short tail
    if outcomes:
        log.info("%d of %d cells already complete or refused; running %d",
                 len(outcomes), len(grid.cells), len(tasks))
    bar = None
    if progress and tasks:
        from tqdm import tqdm
        bar = tqdm(total=len(tasks), desc="cells", unit="cell")
    try:
        for cell, res in runner(tasks) if tasks else iter(()):
            outcomes[cell.name] = CellOutcome(cell.name, res["status"], res["error"],
                                              res["seconds"])
            if res["status"] == "failed":
                log.warning("cell %s failed: %s", cell.name, res["error"])
            else:
                rows[cell.name] = read_cell_rows(cell, cell_folder(out, cell))
            write_summary(grid, out, outcomes, rows)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(failed=sum(o.status == "failed" for o in outcomes.values()))
    finally:
        if bar is not None:
            bar.close()
        result = write_summary(grid, out, outcomes, rows, figures=True)
    return result


# --------------------------------------------------------------------------------- summary

def _raw_stream(doc: dict[str, Any]) -> str | None:
    streams = doc["runs"][0]["streams"]
    feed = doc.get("info", {}).get("feed")
    for name in (feed, f"cnn_{feed}", "measurements", "cnn_unfused", "fused"):
        if name in streams:
            return name
    return None


def cell_rows(cell: Cell, doc: dict[str, Any]) -> list[dict[str, Any]]:
    """The summary rows of one finished cell: one per estimate stream, each metric the mean
    over the cell's runs."""
    if not doc.get("groundtruth", True) or not doc.get("runs"):
        return []
    raw = _raw_stream(doc)
    runs = doc["runs"]

    def mean(stream: str, get: Callable[[dict], float]) -> float:
        return float(np.mean([get(r["streams"][stream]) for r in runs]))

    rows = []
    for s in runs[0]["streams"]:
        row: dict[str, Any] = {"cell": cell.name, **cell.values, "estimate": s,
                               "runs": len(runs)}
        row["translation_mean"] = mean(s, lambda m: m["translation"]["mean"])
        row["translation_median"] = mean(s, lambda m: m["translation"]["median"])
        row["translation_max"] = mean(s, lambda m: m["translation"]["max"])
        row["rotation_mean"] = mean(s, lambda m: m["rotation"]["mean"])
        row["rotation_deg_mean"] = mean(s, lambda m: m["rotation_deg"]["mean"])
        row["ate_rmse"] = mean(s, lambda m: m["ate"]["translation"]["rmse"])
        if all("anees" in r["streams"][s].get("nees", {}) for r in runs):
            row["anees"] = mean(s, lambda m: m["nees"]["anees"])
        if raw is not None:
            r_mean = mean(raw, lambda m: m["translation"]["mean"])
            r_max = mean(raw, lambda m: m["translation"]["max"])
            row["translation_mean_ratio"] = row["translation_mean"] / r_mean if r_mean else \
                float("nan")
            row["translation_max_ratio"] = row["translation_max"] / r_max if r_max else \
                float("nan")
        rows.append(row)
    return rows


def read_cell_rows(cell: Cell, folder: Path) -> list[dict[str, Any]]:
    """The summary rows of a finished cell folder."""
    return cell_rows(cell, json.loads((folder / "metrics.json").read_text()))


def _csv_text(rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (json.dumps(v) if isinstance(v, list) else
                        f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue()


def _cell_text(v: Any) -> str:
    return f"{v:.4f}" if isinstance(v, float) else str(v)


def summary_markdown(grid: Grid, rows: Sequence[dict[str, Any]],
                     outcomes: dict[str, CellOutcome], figures: Sequence[str]) -> str:
    axes = list(grid.axes)
    done = sum(o.status in ("done", "skipped") for o in outcomes.values())
    lines = [f"# hybridloc sweep: {Path(grid.source).name}", "",
             f"{len(grid.cells)} cells over {', '.join(axes) or 'no axes'}; {done} finished, "
             f"{sum(o.status == 'failed' for o in outcomes.values())} failed, "
             f"{len(grid.cells) - len(outcomes)} not run. Translation in m, rotation chordal; "
             "each value the mean over a cell's runs; ratio: over the fed raw stream's.", ""]
    for est in dict.fromkeys(r["estimate"] for r in rows):
        sub = [r for r in rows if r["estimate"] == est]
        cols = axes + ["runs", "translation_mean", "translation_median", "translation_max",
                       "rotation_mean", "translation_mean_ratio", "translation_max_ratio"]
        lines += [f"## {est}", "", "| " + " | ".join(cols) + " |",
                  "|" + "---|" * len(cols)]
        lines += ["| " + " | ".join(_cell_text(r.get(c, "")) for c in cols) + " |" for r in sub]
        lines.append("")
    failed = [o for o in outcomes.values() if o.status == "failed"]
    if failed:
        lines += ["## Failed cells", ""] + [f"- `{o.name}`: {o.error}" for o in failed] + [""]
    lines += [f"![{f}]({f})" for f in figures]
    return "\n".join(lines) + "\n"


def _label(v: Any) -> str:
    return Path(v).stem if isinstance(v, str) and "/" in v else str(v)


def axis_figures(grid: Grid, rows: Sequence[dict[str, Any]], out: Path) -> list[str]:
    """One figure per varied axis (with more than one value): mean translation error of each
    estimate stream against the axis value, one panel per input stream (when ``stream`` is an
    axis), each point the mean over the other axes with their min-max range."""
    names = []
    estimates = list(dict.fromkeys(r["estimate"] for r in rows))
    inputs = grid.axes.get("stream", [None])
    for axis, values in grid.axes.items():
        if len(values) < 2 or not rows:
            continue
        panel_keys = [None] if axis == "stream" else inputs
        panels = {}
        for p in panel_keys:
            sub = [r for r in rows if p is None or r.get("stream") == p]
            panels[p or ""] = {est: [[r["translation_mean"] for r in sub
                                      if r["estimate"] == est and r.get(axis) == v]
                                     for v in values] for est in estimates}
        name = f"sweep_{axis.replace('.', '_')}.png"
        plots.sweep_axis(panels, [_label(v) for v in values], out / name, xlabel=axis,
                         ylabel="mean translation error (m)", title=f"error against {axis}")
        names.append(name)
    return names


def write_summary(grid: Grid, out: Path, outcomes: dict[str, CellOutcome],
                  cell_rows_by_name: dict[str, list[dict[str, Any]]],
                  figures: bool = False) -> SweepResult:
    """Rewrite summary.csv, summary.md (and with ``figures`` the axis figures) from the rows of
    the finished cells, in the grid's order."""
    rows = [r for c in grid.cells for r in cell_rows_by_name.get(c.name, [])]
    columns = ["cell", *grid.axes, "estimate", "runs", *METRIC_FIELDS]
    write_text(out / "summary.csv", _csv_text(rows, columns))
    names = axis_figures(grid, rows, out) if figures else \
        sorted(p.name for p in out.glob("sweep_*.png"))
    write_text(out / "summary.md", summary_markdown(grid, rows, outcomes, names))
    failed = {o.name: o.error for o in outcomes.values() if o.status == "failed"}
    if failed:
        write_json(out / "failures.json", failed)
    elif (out / "failures.json").exists():
        (out / "failures.json").unlink()
    return SweepResult([outcomes[c.name] for c in grid.cells if c.name in outcomes], rows)
