"""``hybridloc sweep``: every cell of a grid file as an ordinary run, on a local process pool or
Ray, resumable, with a summary over the grid."""
from __future__ import annotations

import logging
from pathlib import Path

from hybridloc.app.grid import load_grid, parse_var
from hybridloc.app.sweep import make_runner, run_sweep
from hybridloc.errors import ConfigError


def command(args) -> int:
    variables = dict(parse_var(v) for v in args.var)
    grid = load_grid(args.grid, variables)
    if not grid.cells:
        raise ConfigError(f"{args.grid}: the grid has no cells")
    if args.list:
        for c in grid.cells:
            print(c.name)
        return 0
    runner = make_runner(args.engine, args.workers, args.address)
    level = logging.DEBUG if args.log_level == "debug" else logging.WARNING
    res = run_sweep(grid, args.out, runner, args.overwrite, progress=not args.quiet,
                    log_level=level, grid_text=Path(args.grid).read_text(encoding="utf-8"))
    n = {s: sum(o.status == s for o in res.outcomes) for s in ("done", "skipped", "failed")}
    if not args.quiet:
        print(f"wrote {args.out}/ (summary.csv, summary.md, figures, cells/): {n['done']} cells "
              f"run, {n['skipped']} already complete, {n['failed']} failed")
        for o in res.failed:
            print(f"  failed {o.name}: {o.error}")
    return 1 if res.failed else 0
