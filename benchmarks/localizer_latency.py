"""Per-frame latency of the streaming localizer (``hybridloc.Localizer``): each stage's p50, p95
and max in ms (filter, iSAM2, total) on a real relocalizer stream, stepped one frame at a time
as a live system would, for the filter presets and engines a user picks. No ground truth is
read: the motion is constant velocity.

    python benchmarks/localizer_latency.py [--data ../shared/data/7scenes_relocalizer_estimates]
        [--stream heads_dsac_rgb] [--frames 1000] [--lag 30]
"""
from __future__ import annotations

import argparse
from pathlib import Path

from hybridloc import Frame, Localizer
from hybridloc.app.config import BackendConfig, FilterConfig, MotionConfig, RunConfig
from hybridloc.app.localizer import latency_summary
from hybridloc.io.trajectory import read_trajectory

#: (preset, filter overrides). The paper preset runs with posterior priors: its filter's updates
#: as priors make the constant-velocity graph indeterminate at the third frame (its motion
#: noise is 5% of a near-zero input; a known limitation, the same before the streaming core).
CONFIGS = {
    "paper, 200 particles": ("paper", {}),
    "default, 1000 particles": ("default", {}),
    "default, 1000, numba": ("default", {"engine": "numba"}),
    "default, 10^4 particles": ("default", {"n_particles": 10_000}),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path,
                    default=Path("../shared/data/7scenes_relocalizer_estimates"))
    ap.add_argument("--stream", default="heads_dsac_rgb")
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--lag", type=int, default=30)
    a = ap.parse_args()
    z = read_trajectory(a.data / "estimates" / f"{a.stream}.txt")
    n = min(a.frames, len(z))
    print(f"{a.stream}: {n} frames, constant velocity, iSAM2 window {a.lag} frames")
    print(f"{'configuration':<26}{'stage':<8}{'p50 ms':>9}{'p95 ms':>9}{'max ms':>9}")
    for name, (preset, overrides) in CONFIGS.items():
        if overrides.get("engine") == "numba":
            try:
                import numba  # noqa: F401
            except ImportError:
                print(f"{name:<26}(numba not installed)")
                continue
        priors = "posterior" if preset == "paper" else "auto"
        cfg = RunConfig(motion=MotionConfig("constant-velocity"),
                        filter=FilterConfig(preset, overrides),
                        backend=BackendConfig(["isam2"], lag_frames=a.lag, priors=priors))
        loc = Localizer.from_config(cfg, frame_interval=1 / 30)
        for k in range(n):
            loc.step(Frame(float(z.timestamps[k]), pose=(z.R[k], z.t[k]),
                           segment=int(z.segments[k])))
        loc.finish()
        lat = latency_summary(loc.latency[1:])        # the first step compiles / warms up
        for stage, v in lat.items():
            print(f"{name:<26}{stage:<8}{v['p50']:>9.2f}{v['p95']:>9.2f}{v['max']:>9.2f}")


if __name__ == "__main__":
    main()
