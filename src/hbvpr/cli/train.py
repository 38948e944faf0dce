"""`hbvpr train`: train (or fine-tune with ``--init``) an HB{d}-FN / FloppyNet network on Places365-style data.

Settings: the authors' recipe for the model (``--recipe hbds|floppynet``, :mod:`hbvpr.train.recipes`), then
``--config FILE`` (.json/.toml), then flags; ``--show-config`` prints the resolved settings as JSON.
With ``--resume CKPT`` the checkpoint's own settings are the base instead of the defaults, so
``hbvpr train --resume runs/x/last.pt`` continues the same run (add ``--epochs N`` to extend it).
Multi-process/GPU: launch with ``torchrun`` (see :mod:`hbvpr.train.ddp`).
"""

from __future__ import annotations

import argparse

from ..errors import HbvprError

# help per TrainConfig field; "(default X)" is added from the field's default by help_text (one place for
# the values); a field whose default is None takes the recipe's value; texts that explain a sentinel
# default ("" or 0 meaning "found in the data", ...) say so themselves
_FROM_RECIPE = " (default: from the recipe; see --show-config)"
_HELP = {
    "model": "network: HB{d}-FN or FloppyNet (default HB12-FN, or the --init model's)",
    "data": "dataset root (train/<class>/..., or Places365 file lists) or a train file list",
    "val_data": "validation root/file list (default: DATA's val split)",
    "out": "output folder for checkpoints and log.csv",
    "num_classes": "number of classes (default: as found in the data)",
    "recipe": "hbds | floppynet: the authors' preset (default: hbds for HB{d}-FN, floppynet for FloppyNet)",
    "epochs": "epochs",
    "batch_size": "global batch size, split across DDP processes",
    "lr": "Adam learning rate",
    "adam_eps": "Adam epsilon (Keras')",
    "weight_decay": "Adam weight decay",
    "plateau": "reduce the lr on a plateau of the validation loss",
    "plateau_factor": "plateau: lr factor",
    "plateau_patience": "plateau: epochs without improvement before a reduction (Keras')",
    "plateau_min_delta": "plateau: absolute improvement that counts",
    "min_lr": "plateau: lowest learning rate",
    "head": "classification head: authors (full precision, ReLU) | binary",
    "head_units": "hidden width of the head",
    "clip_latent": "clip binary latent weights to [-1, 1] after each step",
    "augment": "Keras ImageDataGenerator-equivalent augmentation for training",
    "aug_flip": "augmentation: random horizontal flip",
    "aug_zoom": "augmentation: zoom_range, zx, zy ~ U(1-Z, 1+Z)",
    "aug_shear": "augmentation: shear_range in degrees",
    "aug_width_shift": "augmentation: width_shift_range, fraction of the width",
    "aug_height_shift": "augmentation: height_shift_range, fraction of the height",
    "aug_rotation": "augmentation: rotation_range in degrees",
    "num_workers": "DataLoader decoding processes",
    "seed": "random seed",
    "amp": "mixed precision on CUDA (never on CPU)",
    "sync_bn": "batch-norm statistics over the global batch under DDP",
    "device": "auto | cpu | cuda | cuda:N",
    "init": "start from these weights (.tflite / .hbvpr / checkpoint); the head is trained afresh",
    "skip_bad_images": "skip (with a warning) files that are not decodable images",
    "keep_every": "also keep epoch_NNN.pt every N epochs (default 0: last.pt and best.pt only)",
    "max_train_batches": "at most N batches per epoch (smoke runs; default 0 = all)",
    "tensorboard": "also log to TensorBoard (if installed)",
    "progress": "tqdm progress bars",
    "deterministic": "torch.use_deterministic_algorithms(True)",
}


def help_text(name: str, default) -> str:
    """Return the help of TrainConfig field ``name``: its text, then ``(default X)`` from the field default.

    ``None`` (the recipe's value) shows where it comes from; texts that already explain their default
    (a sentinel such as "" or 0) are kept as they are.
    """
    text = _HELP.get(name, name)
    if "(default" in text or default == "":
        return text
    if default is None:
        return text + _FROM_RECIPE
    if isinstance(default, bool):
        return f"{text} (default {'on' if default else 'off'})"
    return f"{text} (default {default:g})" if isinstance(default, float) else f"{text} (default {default})"


def add_parser(sub):
    from ..train.config import FIELD_TYPES, FIELDS

    p = sub.add_parser("train", help="train or fine-tune an HB-DS network (Places365 recipe)",
                       description="Train (or fine-tune with --init) an HB{d}-FN / FloppyNet network on "
                                   "Places365-style data; multi-GPU via torchrun.")
    p.add_argument("--config", metavar="FILE", help="JSON or TOML file of settings (keys as the flags)")
    p.add_argument("--resume", metavar="CKPT", help="continue from this checkpoint (or output folder)")
    p.add_argument("--show-config", action="store_true",
                   help="print the resolved settings (recipe, plateau, augmentation, head) as JSON and exit")
    for name in FIELDS:
        flag = "--" + name.replace("_", "-")
        kind = FIELD_TYPES[name]
        text = help_text(name, FIELDS[name].default)
        if kind is bool:
            p.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction, default=None, help=text)
        else:
            p.add_argument(flag, dest=name, type=kind, default=None, help=text,
                           metavar=name.upper())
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
        raise HbvprError("--data is required (a Places365-style dataset root or file list)")
    result = train(config, resume=args.resume)
    if result.last_checkpoint is not None:
        print(f"checkpoints: {result.last_checkpoint}" + (f", {result.best_checkpoint}"
                                                          if result.best_checkpoint else ""))
    return 0
