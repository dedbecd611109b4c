"""``hybridloc synth``: rendered training and query sequences in the TUM RGB-D layout."""
from __future__ import annotations

import re
import time

from hybridloc.errors import ConfigError
from hybridloc.extras import require


def parse_size(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)[xX](\d+)", text.strip())
    if not m or int(m.group(1)) < 16 or int(m.group(2)) < 16:
        raise ConfigError(f"--size must be WxH with W, H >= 16, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def command(args) -> int:
    require("cv2", "rendering a room")
    from hybridloc.simulation.synth import SynthConfig, synthesize
    w, h = parse_size(args.size)
    if args.frames < 10:
        raise ConfigError(f"--frames must be >= 10, got {args.frames}")
    cfg = SynthConfig(seed=args.seed, frames=args.frames, width=w, height=h, noise=args.noise,
                      motion_blur=not args.no_blur).validate()
    t0 = time.perf_counter()
    out = synthesize(args.out, cfg, progress=not args.quiet)
    n = 3 * args.frames
    if not args.quiet:
        dt = time.perf_counter() - t0
        print(f"wrote {out['train']} ({2 * args.frames} frames) and {out['query']} "
              f"({args.frames} frames) in {dt:.1f} s ({n / dt:.1f} frames/s)")
    return 0
