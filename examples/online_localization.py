"""A live camera, replayed: frames of a TUM RGB-D folder arrive at their own timestamps and
go one at a time through :class:`hybridloc.Localizer` (CNN, RGB-D odometry where the folder
has depth, particle filter, iSAM2). Where the
localizer is still busy when the next frame has arrived, the waiting frame is dropped, as a
live system would; prints the latency table, the achieved rate, the dropped count and, where
the folder has ground truth, the causal stream's error on the frames it localized.

    python examples/online_localization.py ../shared/data/tum_fr1_rpy_10hz --out out/online

Without ``--model`` (or with a folder that holds none) a small model is trained first on the
first ``--train-fraction`` of the frames; the rest is the camera feed. ``--speed 2`` replays
twice as fast as recorded; ``--no-drop`` steps every frame (offline timing).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from hybridloc import Frame, Localizer
from hybridloc.app.config import (
    IMAGE_FEED,
    BackendConfig,
    FilterConfig,
    InputConfig,
    MotionConfig,
    RunConfig,
)
from hybridloc.app.localizer import latency_summary
from hybridloc.cli.run import parse_counts
from hybridloc.evaluation.metrics import frame_errors
from hybridloc.frontends.cnn.descriptor import NetConfig
from hybridloc.frontends.cnn.training import TrainConfig, frame_range, train
from hybridloc.frontends.vo.rgbd import RGBDOdometry
from hybridloc.io.datasets import read_tum_rgbd
from hybridloc.io.files import write_json
from hybridloc.io.trajectory import Trajectory


def replay(loc: Localizer, ds, speed: float = 1.0, drop: bool = True) -> dict:
    """Feed the frames of ``ds`` at their timestamps (divided by ``speed``); returns the
    processed frame indices, their causal poses, the dropped count, the wall time."""
    ts = np.array([f.timestamp for f in ds.frames])
    start = time.perf_counter()
    done, poses, dropped = [], [], 0
    for i in range(len(ds)):
        now = time.perf_counter() - start
        arrival = (ts[i] - ts[0]) / speed
        if drop and i + 1 < len(ds) and now > (ts[i + 1] - ts[0]) / speed:
            dropped += 1                      # the next frame is already here: skip this one
            continue
        if now < arrival:
            time.sleep(arrival - now)
        # RGB-D odometry reads the frame's depth; monocular odometry and none do not
        depth = ds.depth(i) if isinstance(loc.odometry, RGBDOdometry) else None
        r = loc.step(Frame(float(ts[i]), image=ds.image(i), depth=depth, name=ds.frames[i].name))
        if r.pose is not None:
            done.append(i)
            poses.append((r.pose.R, r.pose.t))
    loc.finish()
    return {"frames": done, "poses": poses, "dropped": dropped,
            "wall_s": time.perf_counter() - start}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path, help="TUM RGB-D folder (rgb.txt, rgb/, groundtruth.txt)")
    ap.add_argument("--model", type=Path, help="model folder of 'hybridloc train'")
    ap.add_argument("--out", type=Path, default=Path("out/online"))
    ap.add_argument("--train-fraction", type=float, default=0.6)
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--speed", type=float, default=1.0)
    ap.add_argument("--no-drop", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--vo-tracker", default=MotionConfig().vo_tracker, choices=["klt", "sift"],
                    help="the RGB-D odometry's points ([motion] vo_tracker)")
    ap.add_argument("--vo-dense-first", default=None, metavar="N,N,...|none",
                    help="the odometry's cheaper dense search first ([motion] vo_dense_first; "
                         "default 2,3,5,10, none: one search)")
    ap.add_argument("--motion", default=None, help="vo (RGB-D odometry; the default where the "
                    "folder has depth) or constant-velocity")
    a = ap.parse_args()
    model = a.model or a.out / "model"
    if not (model / "model.json").exists():
        train(a.data, model, NetConfig(), TrainConfig(epochs=a.epochs), resume=False,
              fraction=(0.0, a.train_fraction))
    ds = read_tum_rgbd(a.data)
    ds = ds.subset(frame_range(len(ds), (a.train_fraction, 1.0)))
    ts = np.array([f.timestamp for f in ds.frames])
    motion = a.motion or ("vo" if all(f.depth is not None for f in ds.frames) else
                          "constant-velocity")
    cfg = RunConfig(InputConfig(model=str(model), feed=IMAGE_FEED),
                    MotionConfig(motion, rot_std=0.3, trans_std=0.2, vo_tracker=a.vo_tracker,
                                 **({} if a.vo_dense_first is None else
                                    {"vo_dense_first": parse_counts(a.vo_dense_first)})),
                    FilterConfig("cnn", {}), BackendConfig(["isam2"], lag_frames=10), 1, a.seed)
    loc = Localizer.from_config(cfg, frame_interval=float(np.median(np.diff(ts))))
    res = replay(loc, ds, a.speed, not a.no_drop)
    lat = latency_summary(loc.latency)
    n_in, n_done = len(ds), len(res["frames"])
    rate_in = (n_in - 1) / max(1e-9, (ts[-1] - ts[0]) / a.speed)
    print(f"\n{motion} motion: {n_in} frames offered at {rate_in:.1f} Hz; {n_done} localized, "
          f"{res['dropped']} dropped; achieved {n_done / res['wall_s']:.2f} frames/s")
    print(f"{'stage':<10}{'p50 ms':>10}{'p95 ms':>10}{'max ms':>10}")
    for k, v in lat.items():
        print(f"{k:<10}{v['p50']:>10.1f}{v['p95']:>10.1f}{v['max']:>10.1f}")
    summary = {"motion": motion, "frames_offered": n_in, "frames_localized": n_done,
               "dropped": res["dropped"],
               "rate_offered_hz": rate_in, "rate_achieved_hz": n_done / res["wall_s"],
               "latency_ms": lat, "speed": a.speed, "drop": not a.no_drop}
    has = ds.has_pose()
    keep = [j for j, i in enumerate(res["frames"]) if has[i]]
    if keep:
        gt = ds.subset([res["frames"][j] for j in keep]).poses()
        est = Trajectory(gt.timestamps, np.array([res["poses"][j][0] for j in keep]),
                         np.array([res["poses"][j][1] for j in keep]))
        e = frame_errors(est, gt)
        summary["causal_median_m"] = float(np.median(e["translation"]))
        summary["causal_median_deg"] = float(np.median(e["rotation_deg"]))
        print(f"causal stream ({loc.primary}) on the localized frames: median "
              f"{summary['causal_median_m']:.4f} m, {summary['causal_median_deg']:.2f} deg")
    write_json(a.out / "online_summary.json", summary)
    print(f"wrote {a.out / 'online_summary.json'}")


if __name__ == "__main__":
    main()
