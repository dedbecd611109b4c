"""Wall time of ``hybridloc sweep`` by engine and worker count, each configuration in a fresh
folder, all in one run (ratios on the same machine state):

1. the 10-seed oracle comparison (``examples/grids/compare_pf_vs_smoothed.toml``, oracle motion:
   floor + 4 scenes x 10 seeds = 50 cells) with ``--workers 1`` and ``--workers 2``: the speed-up,
   and that both summaries are equal;
2. the Ray engine's overhead per cell: ``--cells`` small cells (the floor stream, 50 frames, 100
   particles) on the local pool and on a local Ray with the same worker count; the Ray start
   (``ray.init``) is timed apart.

    python benchmarks/sweep_speed.py [--data ../shared/data] [--seeds 10] [--skip-ray] [--keep DIR]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from hybridloc.app.grid import parse_grid
from hybridloc.app.sweep import make_runner, run_sweep

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

GRID = Path(__file__).resolve().parents[1] / "examples" / "grids" / "compare_pf_vs_smoothed.toml"


def timed(grid, out: Path, engine: str, workers: int) -> float:
    t0 = time.perf_counter()
    res = run_sweep(grid, out, make_runner(engine, workers), progress=False)
    dt = time.perf_counter() - t0
    if res.failed:
        raise SystemExit(f"{len(res.failed)} cells failed in {out}: {res.failed[0].error}")
    return dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--scenes", nargs="+", default=["chess", "fire", "heads", "office"])
    ap.add_argument("--cells", type=int, default=20, help="small cells for the Ray overhead")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--skip-ray", action="store_true")
    ap.add_argument("--keep", type=Path, help="keep the sweep folders here (default: a "
                    "temporary folder, removed)")
    a = ap.parse_args()
    if a.keep and a.keep.exists() and any(a.keep.iterdir()):
        raise SystemExit(f"--keep {a.keep}: give a new or empty folder (complete cells would be "
                         "skipped, and not timed)")
    doc = tomllib.loads(GRID.read_text())
    doc["streams"] = {k: v for k, v in doc["streams"].items()
                      if k == "floor" or k.split("_")[0] in a.scenes}
    doc["axes"] = {"motion.source": ["oracle"], "seed": list(range(a.seeds))}
    grid = parse_grid(doc, str(GRID), {"data": a.data})
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = a.keep or Path(tmp)
        t1 = timed(grid, tmp_path / "w1", "local", 1)
        tw = timed(grid, tmp_path / "wn", "local", a.workers)
        same = (tmp_path / "w1" / "summary.csv").read_text() == \
            (tmp_path / "wn" / "summary.csv").read_text()
        print(f"oracle comparison: {len(grid.cells)} cells ({len(doc['streams'])} streams x "
              f"{a.seeds} seeds)")
        print(f"  local, 1 worker   {t1:8.1f} s")
        print(f"  local, {a.workers} workers  {tw:8.1f} s   speed-up {t1 / tw:.2f}x   "
              f"summaries equal: {same}")
        if a.skip_ray:
            return
        import ray
        small = {"base": {"runs": 1, "motion": {"source": "oracle"},
                          "filter": {"preset": "default", "n_particles": 100},
                          "backend": {"names": ["none"]}},
                 "streams": {"floor": doc["streams"]["floor"]},
                 "axes": {"seed": list(range(a.cells))}}
        sgrid = parse_grid(small, "small", {"data": a.data})
        tl = timed(sgrid, tmp_path / "sl", "local", a.workers)
        t0 = time.perf_counter()
        ray.init(num_cpus=a.workers, include_dashboard=False, log_to_driver=False)
        t_init = time.perf_counter() - t0
        tr = timed(sgrid, tmp_path / "sr", "ray", a.workers)
        ray.shutdown()
        same = (tmp_path / "sl" / "summary.csv").read_text() == \
            (tmp_path / "sr" / "summary.csv").read_text()
        print(f"Ray overhead: {a.cells} small cells, {a.workers} workers")
        print(f"  local pool {tl:7.2f} s ({1e3 * tl / a.cells:.0f} ms per cell)")
        print(f"  ray        {tr:7.2f} s ({1e3 * tr / a.cells:.0f} ms per cell; ray.init "
              f"{t_init:.1f} s apart)   overhead per cell {1e3 * (tr - tl) / a.cells:+.0f} ms"
              f"   summaries equal: {same}")


if __name__ == "__main__":
    main()
