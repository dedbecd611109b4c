"""The CNN frontend of an earlier commit against today's, alternated in one process on the same
query frames: wall ms per frame of ``CNNLocalizer.measure`` (images in memory, the default
config, one localizer of each, both prepared before the first frame), the ratio of the means
today / earlier per repetition, and whether every frame's unfused pose and covariance are equal
between the two (where not, the largest difference). This machine's speed drifts between runs,
so only a ratio within one run is a measurement.

    python benchmarks/cnn_ab.py FOLDER --model MODEL [--ref 1c3d5d4] [--frames 80] [--reps 4]
    python benchmarks/cnn_ab.py --tum ../shared/data/tum_fr1_rpy_10hz --model MODEL ...

FOLDER: a query folder (TUM RGB-D layout, a ``hybridloc synth`` output's ``query``); ``--tum``:
the shared TUM sequence, its last 40% localized (the model of ``examples/cnn_real_tum.py``,
trained on the first part). The earlier ``frontends/cnn/source.py`` and
``frontends/cnn/training.py`` are read with ``git show REF:...`` and loaded as modules of their
own (the earlier source importing the earlier training module); everything else is today's.
Not smoke-tested in CI (it needs the repository's history).
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from git_ref import load_at

from hybridloc.frontends.cnn.source import CNNConfig, CNNLocalizer
from hybridloc.frontends.cnn.training import frame_range
from hybridloc.io.datasets import read_tum_rgbd


def _difference(a, b) -> float:
    """The largest difference of two locator results' poses and covariances (0: equal; inf:
    one localized and the other not)."""
    if a.ok != b.ok:
        return float("inf")
    if not a.ok:
        return 0.0
    return float(max(np.abs(a.R - b.R).max(), np.abs(a.t - b.t).max(),
                     np.abs(a.cov - b.cov).max() / max(np.abs(b.cov).max(), 1e-300)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", nargs="?", help="query folder (TUM RGB-D layout)")
    ap.add_argument("--tum", help="the shared TUM folder: its last 40%% is the query")
    ap.add_argument("--model", required=True)
    ap.add_argument("--ref", default="1c3d5d4", help="the earlier commit")
    ap.add_argument("--frames", type=int, default=80)
    ap.add_argument("--reps", type=int, default=4)
    a = ap.parse_args()
    if (a.folder is None) == (a.tum is None):
        ap.error("give a query FOLDER or --tum")
    if a.tum:
        q = read_tum_rgbd(a.tum)
        q = q.subset(frame_range(len(q), (0.6, 1.0)))
        train_data = a.tum
    else:
        q, train_data = read_tum_rgbd(a.folder), None
    with tempfile.TemporaryDirectory() as tmp:
        training = load_at(a.ref, "frontends/cnn/training.py", "cnn_training_ref", Path(tmp))
        source = load_at(a.ref, "frontends/cnn/source.py", "cnn_source_ref", Path(tmp),
                         lambda s: s.replace("from hybridloc.frontends.cnn.training import",
                                             "from cnn_training_ref import"))
        assert training is not None
        locs = {a.ref: source.CNNLocalizer(a.model, source.CNNConfig(), train_data=train_data),
                "today": CNNLocalizer(a.model, CNNConfig(), train_data=train_data)}
        images = [q.image(k) for k in range(min(a.frames, len(q)))]
        results: dict[str, list] = {}
        print(f"{len(images)} frames of {a.tum or a.folder}, {images[0].shape[1]}x"
              f"{images[0].shape[0]}; wall ms per frame")
        print(f"| rep | {a.ref} p50 / p95 / mean | today p50 / p95 / mean | mean today / "
              f"{a.ref} |")
        print("|---|---|---|---|")
        for rep in range(a.reps):
            order = list(locs) if rep % 2 == 0 else list(locs)[::-1]
            row = {}
            for name in order:
                loc = locs[name]
                loc.begin()       # a fresh fusion: every repetition sees the same stream
                ms, out = [], []
                for im in images:
                    t0 = time.perf_counter()
                    f = loc.measure(im)
                    ms.append((time.perf_counter() - t0) * 1e3)
                    out.append(f.unfused)
                results[name] = out
                row[name] = (np.median(ms), np.percentile(ms, 95), np.mean(ms))
            ref, now = row[a.ref], row["today"]
            print(f"| {rep} | {ref[0]:.1f} / {ref[1]:.1f} / {ref[2]:.1f} | {now[0]:.1f} / "
                  f"{now[1]:.1f} / {now[2]:.1f} | {now[2] / ref[2]:.3f} |")
        diff = max(_difference(x, y) for x, y in zip(results["today"], results[a.ref]))
        print("unfused poses and covariances: " +
              ("equal" if diff == 0 else f"largest difference {diff:.3g}"))


if __name__ == "__main__":
    main()
