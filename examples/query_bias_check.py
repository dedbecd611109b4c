"""Whether the CNN's shared error on the query frames could be learned on the training part: the
mean translation error (world frame) of the covariance calibration's held-out training frames
against that of the query frames of a run, and the share of the mean in each (docs/RESULTS.md
section 8, TUM).

    python examples/cnn_real_tum.py ../shared/data/tum_fr1_rpy_10hz --out out/tum_0
    python examples/query_bias_check.py out/tum_0/model out/tum_0/vo-rgbd

The held-out frames are those :func:`~hybridloc.frontends.cnn.calibration.calibrate_locator`
learns the floor on (evenly spaced training frames, each localized without its neighbours
within ``--window`` s); the query errors are the run's ``cnn_unfused`` stream (its first run)
against its ``groundtruth.txt``. Share: the squared norm of the mean error over the mean squared
error (1/N for N independent errors), in the world frame and in the camera's (body) frame.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from hybridloc.frontends.cnn.calibration import held_out_frames
from hybridloc.frontends.cnn.source import CNNConfig, CNNLocalizer
from hybridloc.io.trajectory import associate, read_tum
from hybridloc.lie.geometry import local_coordinates


def mean_share(e: np.ndarray) -> float:
    """``|mean(e)|^2 / mean(|e|^2)`` over the rows of ``e`` (N, 3): every frame counts, gross
    failures too (``segment_mean_share``, which ``prior_noise_check.py`` prints, takes the
    robust inliers' mean and covariance instead)."""
    return float((e.mean(0) ** 2).sum() / (e ** 2).sum(1).mean())


def report(name: str, world: np.ndarray, body: np.ndarray) -> None:
    m = world.mean(0) * 1e3
    mean = f"({m[0]:+.0f}, {m[1]:+.0f}, {m[2]:+.0f}) mm"
    print(f"{name:<10}{len(world):>7}   {mean:<27}"
          f"{np.median(np.linalg.norm(world, axis=1)) * 1e3:>15.1f}"
          f"{mean_share(world):>13.3f}{mean_share(body):>12.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", type=Path, help="the model folder the run used")
    ap.add_argument("run", type=Path, help="a run's output folder (run_000/cnn_unfused.txt, "
                    "groundtruth.txt)")
    ap.add_argument("--frames", type=int, default=CNNConfig().cov_calibration_frames)
    ap.add_argument("--window", type=float, default=CNNConfig().cov_calibration_window_s)
    a = ap.parse_args()
    loc = CNNLocalizer(a.model, CNNConfig(cov_calibration="none"))
    loc.begin()
    train = loc.train
    ts = np.array([f.timestamp for f in train.frames])
    seg = np.array([f.segment for f in train.frames])
    gt = loc.model.database.poses
    world, body = [], []
    for j, mask in held_out_frames(ts, seg, a.frames, a.window):
        r = loc.locate_raw(train.image(j), exclude=mask)
        if r.ok:
            world.append(r.t - gt.t[j])
            body.append(local_coordinates(gt.R[j], gt.t[j], r.R, r.t)[3:])
    q = read_tum(a.run / "run_000" / "cnn_unfused.txt")
    g = read_tum(a.run / "groundtruth.txt")
    iq, ig = associate(q.timestamps, g.timestamps)
    qw = q.t[iq] - g.t[ig]
    qb = local_coordinates(g.R[ig], g.t[ig], q.R[iq], q.t[iq])[:, 3:]
    print(f"{'frames':<10}{'count':>7}   {'mean error (world x, y, z)':<27}{'median |e|, mm':>15}"
          f"{'share world':>13}{'share body':>12}")
    if len(world) >= 2:
        report("held-out", np.array(world), np.array(body))
    else:
        print(f"held-out: {len(world)} of the training frames localized")
    report("query", qw, qb)


if __name__ == "__main__":
    main()
