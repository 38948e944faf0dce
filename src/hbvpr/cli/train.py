"""`hbvpr train`: train (or fine-tune with ``--init``) an HB{d}-FN / FloppyNet network on Places365-style data.

Settings: the authors' recipe for the model (``--recipe hbds|floppynet``, :mod:`hbvpr.train.recipes`), then
``--config FILE`` (.json/.toml), then flags; ``--show-config`` prints the resolved settings as JSON.
With ``--resume CKPT`` the checkpoint's own settings are the base instead of the defaults, so
``hbvpr train --resume runs/x/last.pt`` continues the same run (add ``--epochs N`` to extend it).
Multi-process/GPU: launch with ``torchrun`` (see :mod:`hbvpr.train.ddp`). The options are generated from
:class:`hbvpr.train.config.TrainConfig` (``hbvpr.cli._options``): help and defaults live there only.
"""

from __future__ import annotations

from ..errors import ConfigError
from ._options import add_config_options


def add_parser(sub):
    from ..train.config import TrainConfig

    p = sub.add_parser("train", help="train or fine-tune an HB-DS network (Places365 recipe)",
                       description="Train (or fine-tune with --init) an HB{d}-FN / FloppyNet network on "
                                   "Places365-style data; multi-GPU via torchrun.")
    p.add_argument("--config", metavar="FILE", help="JSON or TOML file of settings (keys as the flags)")
    p.add_argument("--resume", metavar="CKPT", help="continue from this checkpoint (or output folder)")
    p.add_argument("--show-config", action="store_true",
                   help="print the resolved settings (recipe, plateau, augmentation, head) as JSON and exit")
    add_config_options(p, TrainConfig)  # one option per field: help and default declared in train/config.py
    p.set_defaults(func=run)
    return p


def build_config(args):
    """Return the TrainConfig from defaults / checkpoint, ``--config`` and explicit flags (in that order)."""
    from ..train.checkpoint import load_checkpoint
    from ..train.config import FIELDS, TrainConfig, apply_overrides, load_config_file

    config = TrainConfig()
    if args.resume:
        stored = load_checkpoint(args.resume).get("config", {})
        config = apply_overrides(config, {k: v for k, v in stored.items() if k in FIELDS},
                                 f"checkpoint {args.resume}")
    if args.config:
        config = load_config_file(args.config, config)
    flags = {name: getattr(args, name) for name in FIELDS if getattr(args, name, None) is not None}
    return apply_overrides(config, flags, "command line")


def run(args) -> int:
    from ..train.loop import train

    config = build_config(args)
    if args.show_config:
        import dataclasses
        import json

        from ..train.loop import init_architecture
        from ..train.recipes import resolve, show_config

        if not config.model and config.init:
            config = dataclasses.replace(config, model=init_architecture(config.init))
        print(json.dumps(show_config(resolve(config)), indent=2))
        return 0
    if not config.data:
        raise ConfigError("data is required (a Places365-style dataset root or file list)", "data")
    result = train(config, resume=args.resume)
    if result.last_checkpoint is not None:
        print(f"checkpoints: {result.last_checkpoint}" + (f", {result.best_checkpoint}"
                                                          if result.best_checkpoint else ""))
    return 0
