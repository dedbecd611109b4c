"""``hybridloc train``: the CNN descriptor on a posed TUM RGB-D folder, with checkpoints."""
from __future__ import annotations

import re

from hybridloc.errors import ConfigError
from hybridloc.extras import require_extra


def command(args) -> int:
    require_extra("cnn", "training the CNN descriptor")
    from hybridloc.frontends.cnn.descriptor import NetConfig
    from hybridloc.frontends.cnn.training import TrainConfig, train
    m = re.fullmatch(r"(\d+)[xX](\d+)", args.input_size.strip())
    if not m:
        raise ConfigError(f"--input-size must be HxW, got {args.input_size!r}")
    if args.epochs < 1 or args.batch < 1 or args.pairs < args.batch or not args.width > 0:
        raise ConfigError("--epochs >= 1, --batch >= 1, --pairs >= --batch and --width > 0 "
                          f"are needed (got {args.epochs}, {args.batch}, {args.pairs}, "
                          f"{args.width})")
    net = NetConfig(input_size=(int(m.group(1)), int(m.group(2))), width=args.width)
    cfg = TrainConfig(epochs=args.epochs, pairs_per_epoch=args.pairs, batch=args.batch,
                      lr=args.lr, seed=args.seed, device=args.device).validate()
    res = train(args.data, args.out, net, cfg, resume=not args.no_resume,
                progress=not args.quiet)
    if not args.quiet:
        h = res["history"][-1] if res["history"] else {}
        print(f"trained on {res['frames']} frames: final loss {h.get('loss', float('nan')):.4f}, "
              f"validation recall@1 {h.get('val_recall_at_1', float('nan')):.3f}, "
              f"{h.get('pairs_per_second', float('nan')):.0f} pairs/s; wrote {args.out}/")
    return 0
