"""Frames per second of the renderer (ray casting + texture lookup) and of ``hybridloc synth``
end to end (rendering, image effects and PNG writing), at 320x240 unless told otherwise.

    python benchmarks/synth_speed.py [--size 320x240] [--frames 100]
"""
from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

from hybridloc.cli.synth import parse_size
from hybridloc.io.camera import FREIBURG1
from hybridloc.simulation.render import Renderer, make_room
from hybridloc.simulation.synth import SynthConfig, paths, synthesize


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--frames", type=int, default=100)
    a = ap.parse_args()
    w, h = parse_size(a.size)
    cfg = SynthConfig(frames=a.frames, width=w, height=h)
    room = make_room(0)
    r = Renderer(room, FREIBURG1.scaled(w, h))
    q = paths(room, cfg)["query"]
    r.render(q.R[0], q.t[0])
    t0 = time.perf_counter()
    for k in range(len(q)):
        r.render(q.R[k], q.t[k])
    dt = time.perf_counter() - t0
    print(f"render only, {w}x{h}: {len(q) / dt:.1f} frames/s ({dt / len(q) * 1e3:.1f} ms/frame)")
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        synthesize(d, cfg, progress=False)
        dt = time.perf_counter() - t0
    n = 3 * a.frames
    print(f"hybridloc synth end to end ({n} frames incl. room textures, effects, PNG): "
          f"{n / dt:.1f} frames/s")


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
