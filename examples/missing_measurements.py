"""A relocalizer that fails on some frames: 7-Scenes streams with only some of their
measurements kept, run with constant-velocity motion (no ground truth in the motion), so the
filter predicts across the frames without one.

Each stream keeps one measurement in ``--every`` (regular, e.g. a relocalizer run at 10 Hz
on a 30 Hz camera), or each measurement with probability ``--fraction`` (seeded), and runs
``hybridloc run --motion constant-velocity --backend isam2`` once per seed; the frames are
the ground truth's, so every frame is estimated and scored. Prints, per stream, keep and
seed, the mean translation error of the kept measurements and of each estimated stream.

    python examples/missing_measurements.py ../shared/data --out out/missing --every 3
    python examples/missing_measurements.py ../shared/data --out out/missing --fraction 0.5 \\
        --streams chess_hloc office_r2d2_rgb --seeds 0 1 2

The thinned estimate files are written under ``--out`` (the data folder is only read).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hybridloc.cli.main import main as hybridloc
from hybridloc.io.files import write_text

STREAMS = ("chess_hloc", "fire_dsac_rgb", "heads_as", "office_r2d2_rgb")
ESTIMATES = "7scenes_relocalizer_estimates"


def thinned(lines: list[str], every: int | None, fraction: float | None, seed: int
            ) -> list[str]:
    """The lines kept (in file order): one in ``every``, or each with probability ``fraction``
    (the first always, so that the stream starts with a measurement)."""
    if every is not None:
        return lines[::every]
    keep = np.random.default_rng(seed).random(len(lines)) < fraction
    keep[0] = True
    return [line for line, k in zip(lines, keep) if k]


def cell_name(stream: str, keep: str, frames: int | None) -> str:
    return f"{stream}_{keep}" + (f"_{frames}" if frames else "")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", type=Path, help="the shared data folder")
    ap.add_argument("--out", type=Path, required=True)
    how = ap.add_mutually_exclusive_group(required=True)
    how.add_argument("--every", type=int, help="keep one measurement in N")
    how.add_argument("--fraction", type=float, help="keep each measurement with this chance")
    ap.add_argument("--streams", nargs="+", default=list(STREAMS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--config", type=Path, help="a run configuration (TOML) for every run, "
                    "e.g. a [filter] table with recover_after = 3")
    ap.add_argument("--frames", type=int, help="only the first N ground-truth frames (a quick "
                    "look; default all)")
    a = ap.parse_args()
    if a.every is not None and a.every < 1:
        ap.error("--every must be >= 1")
    if a.fraction is not None and not 0 < a.fraction <= 1:
        ap.error("--fraction must be in (0, 1]")
    root = a.data / ESTIMATES
    keep = f"every{a.every}" if a.every is not None else f"fraction{a.fraction:g}"
    rows = []
    cells = [(s, seed) for s in a.streams for seed in a.seeds]
    for stream, seed in tqdm(cells, desc="runs", unit="run"):
        src = root / "estimates" / f"{stream}.txt"
        if not src.exists():
            ap.error(f"{src}: no such estimate file")
        scene = stream.split("_")[0]
        gt = root / "groundtruth" / f"{scene}_test.txt"
        gt_lines = sorted(ln for ln in gt.read_text().splitlines() if ln.strip())  # by name
        if a.frames:
            gt_lines = gt_lines[:a.frames]
            gt = write_text(a.out / "groundtruth" / f"{scene}_{a.frames}.txt",
                            "\n".join(gt_lines) + "\n")
        names = {ln.split()[0] for ln in gt_lines}
        # the random thinning takes the run's seed; the regular one is the same for every seed
        name = cell_name(stream, keep, a.frames)
        f = a.out / "estimates" / f"{name}_{seed if a.fraction else 0}.txt"
        lines = [ln for ln in src.read_text().splitlines()
                 if ln.strip() and ln.split()[0] in names]
        write_text(f, "\n".join(thinned(lines, a.every, a.fraction, seed)) + "\n")
        cell = a.out / f"{name}_s{seed}"
        if not (cell / "metrics.json").exists():
            rc = hybridloc(["run", "--measurements", str(f), "--groundtruth", str(gt),
                            "--motion", "constant-velocity", "--backend", "isam2", "--runs", "1",
                            "--seed", str(seed), "--out", str(cell), "--overwrite", "--quiet",
                            *(["--config", str(a.config)] if a.config else [])])
            if rc:
                raise SystemExit(f"{cell}: hybridloc run failed ({rc})")
        s = json.loads((cell / "metrics.json").read_text())["runs"][0]["streams"]
        rows.append((stream, seed, *(s[k]["translation"]["mean"] for k in
                                     ("measurements", "pf", "isam2_causal", "isam2_lagged"))))
    print(f"\n{keep}: mean translation error (m); measurements: the kept ones\n")
    print("| stream | seed | measurements | pf | isam2_causal | isam2_lagged | pf / measurements |")
    print("|---|---|---|---|---|---|---|")
    for stream, seed, z, pf, causal, lagged in rows:
        print(f"| {stream} | {seed} | {z:.4f} | {pf:.4f} | {causal:.4f} | {lagged:.4f} | "
              f"{pf / z:.2f} |")


if __name__ == "__main__":
    main()
