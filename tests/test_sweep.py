"""``hybridloc sweep``: grid expansion, engines that agree with each other and with a cell rerun
alone, resuming, failing cells, the summary."""
from __future__ import annotations

import csv
import importlib.util
import json
import os
from pathlib import Path

import pytest
from conftest import IN_CI, shared

from hybridloc.app.grid import load_grid, parse_grid
from hybridloc.cli.main import main
from hybridloc.errors import ConfigError


def floor_grid(tmp_path, extra: str = "", axes: str = 'seed = [0, 1]\n"filter.n_particles" = '
               '[100, 200]') -> str:
    d = shared("floor_cnn_estimates")
    text = f"""
[vars]
data = "{d}"
[base]
runs = 1
[base.motion]
source = "oracle"
[base.filter]
preset = "default"
[base.backend]
names = ["isam2"]
lag_frames = 5
[streams.floor]
fused = "${{data}}/fused.npy"
unfused = "${{data}}/unfused.npy"
groundtruth = "${{data}}/groundtruth.npy"
{extra}
[axes]
{axes}
"""
    p = tmp_path / "grid.toml"
    p.write_text(text)
    return str(p)


def rows(folder) -> list[dict]:
    with open(folder / "summary.csv") as f:
        return sorted(csv.DictReader(f), key=lambda r: (r["cell"], r["estimate"]))


# ------------------------------------------------------------------------ grid expansion

def test_product_zip_and_streams():
    doc = {"base": {"runs": 1, "motion": {"source": "oracle"}},
           "streams": {"a": {"measurements": "a.txt"}, "b": {"measurements": "b.txt",
                                                             "groundtruth": "g.txt"}},
           "axes": {"seed": [0, 1, 2]},
           "zip": [{"backend.robust": ["none", "huber"],
                    "backend.motion_factors": ["between", "constant-velocity"]}]}
    g = parse_grid(doc)
    assert len(g.cells) == 2 * 3 * 2                  # streams x seeds x one zipped pair
    assert list(g.axes) == ["stream", "seed", "backend.robust", "backend.motion_factors"]
    pairs = {(c.config["backend"]["robust"], c.config["backend"]["motion_factors"])
             for c in g.cells}
    assert pairs == {("none", "between"), ("huber", "constant-velocity")}
    b = [c for c in g.cells if c.values["stream"] == "b"][0]
    assert b.config["input"] == {"measurements": "b.txt", "groundtruth": "g.txt"}
    assert b.config["motion"] == {"source": "oracle"}            # base kept
    assert len({c.name for c in g.cells}) == len(g.cells)


@pytest.mark.parametrize("doc, message", [
    ({"axes": {"seed": []}}, "non-empty list"),
    ({"axes": {"nosuch.field": [1]}}, "SECTION.FIELD"),
    ({"axes": {"stream": ["x"]}}, "not in [streams]"),
    ({"axes": {"filter.no_such_field": [1]}}, "cell"),
    ({"axes": {"backend.lag_frames": ["ten"]}}, "lag_frames"),
    ({"zip": [{"seed": [0, 1], "runs": [1]}]}, "equal lengths"),
    ({"axes": {"seed": [0]}, "zip": [{"seed": [1]}]}, "given twice"),
    ({"axes": {"seed": [0, 0]}}, "twice"),
    ({"base": {"input": {"measurements": "${nope}/x.txt"}}}, "${nope}"),
    ({"axis": {}}, "unknown key"),
])
def test_bad_grids_are_refused_before_any_work(doc, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("$", r"\$")):
        parse_grid(doc)


def test_variables_and_cli_override(tmp_path):
    g = load_grid(floor_grid(tmp_path), {"data": "/elsewhere"})
    assert all(c.config["input"]["fused"] == "/elsewhere/fused.npy" for c in g.cells)


# ------------------------------------------------------------------------------ running

def test_local_engine_worker_counts_agree_and_match_a_cell_rerun_alone(tmp_path, capsys):
    grid = floor_grid(tmp_path)
    one, two = tmp_path / "one", tmp_path / "two"
    assert main(["sweep", grid, "--out", str(one), "--workers", "1", "--quiet"]) == 0
    assert main(["sweep", grid, "--out", str(two), "--workers", "2", "--quiet"]) == 0
    r1, r2 = rows(one), rows(two)
    assert len(r1) == 4 * 6                    # 4 cells x (unfused, fused, pf, 3 isam2 streams)
    assert r1 == r2
    # a cell's config.toml reruns it alone with the same numbers
    cell = sorted((one / "cells").iterdir())[0]
    alone = tmp_path / "alone"
    assert main(["run", "--config", str(cell / "config.toml"), "--out", str(alone),
                 "--quiet"]) == 0
    a = json.loads((alone / "metrics.json").read_text())["runs"][0]["streams"]
    c = json.loads((cell / "metrics.json").read_text())["runs"][0]["streams"]
    assert a["isam2_causal"]["translation"] == c["isam2_causal"]["translation"]
    # the summary is the cell's metrics, and the ratio is to the fed stream (fused)
    row = next(r for r in r1 if r["cell"] == cell.name and r["estimate"] == "pf")
    assert float(row["translation_mean"]) == pytest.approx(c["pf"]["translation"]["mean"],
                                                           rel=1e-5)
    assert float(row["translation_mean_ratio"]) == pytest.approx(
        c["pf"]["translation"]["mean"] / c["fused"]["translation"]["mean"], rel=1e-5)
    assert float(row["anees"]) == pytest.approx(c["pf"]["nees"]["anees"], rel=1e-5)
    md = (one / "summary.md").read_text()
    assert "## isam2_causal" in md and "![sweep_seed.png](sweep_seed.png)" in md
    for axis in ("seed", "filter_n_particles"):
        assert (one / f"sweep_{axis}.png").stat().st_size > 10_000


def test_resume_skips_complete_cells_and_reruns_unfinished(tmp_path, capsys):
    grid = floor_grid(tmp_path, axes="seed = [0, 1, 2]")
    out = tmp_path / "sw"
    assert main(["sweep", grid, "--out", str(out), "--workers", "2", "--quiet"]) == 0
    cells = sorted((out / "cells").iterdir())
    stamp = {c.name: (c / "metrics.json").stat().st_mtime_ns for c in cells}
    before = rows(out)
    (cells[1] / "sweep_cell.json").unlink()            # as if interrupted before its end
    capsys.readouterr()
    assert main(["sweep", grid, "--out", str(out), "--workers", "1"]) == 0
    assert "1 cells run, 2 already complete, 0 failed" in capsys.readouterr().out
    after = {c.name: (c / "metrics.json").stat().st_mtime_ns for c in cells}
    assert after[cells[0].name] == stamp[cells[0].name]
    assert after[cells[2].name] == stamp[cells[2].name]
    assert after[cells[1].name] != stamp[cells[1].name]
    assert rows(out) == before                         # the same seed, the same numbers
    # a changed grid does not silently replace a cell of another configuration
    with open(grid) as f:
        changed = f.read().replace("lag_frames = 5", "lag_frames = 6")
    with open(grid, "w") as f:
        f.write(changed)
    assert main(["sweep", grid, "--out", str(out), "--workers", "1", "--quiet"]) == 1
    fails = json.loads((out / "failures.json").read_text())
    assert len(fails) == 3 and all("--overwrite" in e for e in fails.values())
    assert main(["sweep", grid, "--out", str(out), "--workers", "1", "--quiet",
                 "--overwrite"]) == 0
    assert not (out / "failures.json").exists()


def test_a_failing_cell_is_reported_and_does_not_stop_the_others(tmp_path, capsys):
    extra = """[streams.broken]
measurements = "${data}/no_such_file.txt"
groundtruth = "${data}/groundtruth.npy"
"""
    grid = floor_grid(tmp_path, extra, axes='stream = ["floor", "broken"]\nseed = [0]')
    out = tmp_path / "sw"
    assert main(["sweep", grid, "--out", str(out), "--workers", "2"]) == 1
    text = capsys.readouterr().out
    assert "1 cells run, 0 already complete, 1 failed" in text
    fails = json.loads((out / "failures.json").read_text())
    (name, err), = fails.items()
    assert name.startswith("stream=broken") and "no_such_file.txt" in err
    assert not (out / "cells" / name).exists()         # nothing half written
    assert {r["stream"] for r in rows(out)} == {"floor"}
    assert "## Failed cells" in (out / "summary.md").read_text()


def test_bad_engine_options_are_one_line_errors(tmp_path, capsys):
    grid = floor_grid(tmp_path)
    assert main(["sweep", grid, "--out", str(tmp_path / "x"), "--workers", "0"]) == 2
    assert main(["sweep", grid, "--out", str(tmp_path / "x"), "--address", "a:1"]) == 2
    assert main(["sweep", str(tmp_path / "none.toml"), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "--workers must be >= 1" in err and "--engine ray" in err and "none.toml" in err
    assert not (tmp_path / "x").exists()


HAS_RAY = importlib.util.find_spec("ray") is not None


@pytest.mark.skipif(not HAS_RAY and not IN_CI, reason="ray not installed (pip install "
                    "-e '.[ray]'); required under CI")
def test_ray_engine_gives_the_local_numbers(tmp_path, capsys):
    # two cells, one per Ray worker: Ray's own processes make this the suite's longest test
    grid = floor_grid(tmp_path, axes="seed = [0, 1]")
    local, ray_out = tmp_path / "local", tmp_path / "ray"
    assert main(["sweep", grid, "--out", str(local), "--workers", "2", "--quiet"]) == 0
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    assert main(["sweep", grid, "--out", str(ray_out), "--engine", "ray", "--workers", "2",
                 "--quiet"]) == 0
    assert len(rows(local)) == 2 * 6 and rows(local) == rows(ray_out)


def crash_or_answer(config, record, out, overwrite, cwd=None, log_level=0):
    """A worker function that kills its process for the cell named 'crash'."""
    if record["name"] == "crash":
        os._exit(3)
    return {"status": "done", "error": "", "seconds": 0.0}


def slow_or_crash(config, record, out, overwrite, cwd=None, log_level=0):
    """Crashes for 'crash' after the others have started; the others take a moment."""
    import time
    time.sleep(0.5 if record["name"] != "crash" else 0.2)
    if record["name"] == "crash":
        os._exit(3)
    return {"status": "done", "error": "", "seconds": 0.5}


def test_cells_in_flight_when_a_worker_dies_finish_on_their_retry(tmp_path):
    """The crash breaks the pool while other cells run: each is retried alone, so the crashing
    cell cannot take them down a second time (a shared retry pool did, now and then)."""
    from hybridloc.app.grid import Cell
    from hybridloc.app.sweep import _pool_rounds
    names = ["crash"] + [f"c{i}" for i in range(5)]
    tasks = [(Cell(n, {}, {}), {"config": {}, "record": {"name": n},
                                "out": str(tmp_path / n), "overwrite": False}) for n in names]
    got = dict((c.name, r) for c, r in _pool_rounds(tasks, 2, slow_or_crash))
    assert set(got) == set(names) and got["crash"]["status"] == "failed"
    assert all(got[n]["status"] == "done" for n in names[1:]), got


def test_a_dead_worker_fails_its_cell_and_the_others_finish(tmp_path):
    from hybridloc.app.grid import Cell
    from hybridloc.app.sweep import _pool_rounds
    cells = [Cell(n, {}, {}) for n in ("a", "crash", "b", "c")]
    tasks = [(c, {"config": {}, "record": {"name": c.name}, "out": str(tmp_path / c.name),
                  "overwrite": False}) for c in cells]
    got = dict((c.name, r) for c, r in _pool_rounds(tasks, 2, crash_or_answer))
    assert set(got) == {"a", "crash", "b", "c"}
    assert got["crash"]["status"] == "failed" and "died" in got["crash"]["error"]
    assert all(got[n]["status"] == "done" for n in "abc")


def sleep_long(config, record, out, overwrite, cwd=None, log_level=0):
    import time
    time.sleep(120)
    return {"status": "done", "seconds": 120.0}


def test_workers_end_when_their_sweep_is_killed(tmp_path):
    """SIGKILL of the sweep (no handler can run) must not leave its pool workers running their
    cells for minutes: each worker watches the process that started it."""
    import signal
    import subprocess
    import sys
    import time

    import psutil
    script = f"""
import sys
sys.path.insert(0, {str(Path(__file__).parent)!r})
from test_sweep import sleep_long
from hybridloc.app.grid import Cell
from hybridloc.app.sweep import _pool_rounds
tasks = [(Cell(n, {{}}, {{}}), {{"config": {{}}, "record": {{}}, "out": n, "overwrite": False}})
         for n in ("a", "b")]
for _ in _pool_rounds(tasks, 2, sleep_long):
    pass
"""
    p = subprocess.Popen([sys.executable, "-c", script], cwd=tmp_path)
    try:
        proc = psutil.Process(p.pid)
        deadline = time.time() + 60
        workers: list = []
        while time.time() < deadline and len(workers) < 2:
            workers = [c for c in proc.children(recursive=True)
                       if "spawn_main" in " ".join(c.cmdline())]
            time.sleep(0.2)
        assert len(workers) >= 2, "the pool did not start"
        time.sleep(1.0)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
        gone, alive = psutil.wait_procs(workers, timeout=15)
        assert not alive, f"workers still running after their sweep died: {alive}"
    finally:
        if p.poll() is None:
            p.kill()


@pytest.mark.parametrize("grid", sorted((Path(__file__).resolve().parents[1] / "examples"
                                         / "grids").glob("*.toml")), ids=lambda p: p.stem)
def test_every_shipped_grid_expands_and_names_files_that_exist(grid):
    """The grid files the README and docs/RESULTS.md name parse, expand to valid run
    configurations, and point at files that exist in the shared data (their ${data})."""
    data = shared("floor_cnn_estimates").parent
    g = load_grid(grid, {"data": str(data)})
    assert g.cells
    checked = 0
    for cell in g.cells:
        for value in cell.config.get("input", {}).values():
            if isinstance(value, str) and str(data) in value:
                assert Path(value).exists(), f"{grid.name}: cell {cell.name}: {value} missing"
                checked += 1
    assert checked >= len(g.cells)                  # every cell reads shared files
