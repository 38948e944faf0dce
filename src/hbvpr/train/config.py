"""Training configuration: the authors' recipes as named presets, overridable by a JSON/TOML file and CLI flags.

Precedence (lowest first): :class:`TrainConfig` defaults and the recipe (``recipe``: ``hbds`` for HB{d}-FN,
``floppynet`` for FloppyNet, see :mod:`hbvpr.train.recipes`) → ``--config FILE`` (``.json`` or ``.toml``;
flat keys named as the fields below) → command-line flags. A recipe field left unset (``None``) takes the
recipe's value when the run starts (:func:`resolve`); unknown keys are an error naming the key.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from dataclasses import dataclass
from pathlib import Path

from ..errors import ConfigError, HbvprError, did_you_mean
from ..settings import option

try:  # Python >= 3.11
    import tomllib
except ImportError:  # pragma: no cover - Python 3.10: TOML configs need the 'tomli' package
    try:
        import tomli as tomllib
    except ImportError:
        tomllib = None


DEFAULT_MODEL = "HB12-FN"  # the model a run trains when neither model nor init names one (the paper's headline)
_RECIPE = "from the recipe; see --show-config"  # the help's default of a field the recipe fills (None)
_ONOFF = {"action": "boolean_optional"}  # --flag / --no-flag


def _recipe(help: str, kind: type, **meta):  # noqa: A002 - the argparse name
    """Return a field whose default (None) is the recipe's value, resolved when the run starts."""
    return option(None, help, type=kind, default_text=_RECIPE, **meta)


@dataclass
class TrainConfig:
    """Every training hyper-parameter; ``None`` = the recipe's value (see :mod:`hbvpr.train.recipes`).

    Each field is declared once with its default and help (``hbvpr.settings.option``); ``hbvpr train``'s
    options are generated from them (``hbvpr.cli._options``), and errors name the field (``ConfigError``).
    """

    model: str = option("", "network: HB{d}-FN or FloppyNet", default_text=DEFAULT_MODEL + ", or the {init} model's")
    data: str = option("", "dataset root (train/<class>/..., or Places365 file lists) or a train file list")
    val_data: str = option("", "validation root/file list", default_text="the val split of {data}")
    out: str = option("runs/train", "output folder for checkpoints (last.pt, best.pt, epoch_NNN.pt) and log.csv")
    num_classes: int = option(0, "number of classes (0: as many as found in the training data)")
    recipe: str = option("", "hbds | floppynet: the authors' preset",
                         default_text="hbds for HB{d}-FN, floppynet for FloppyNet")
    epochs: int | None = _recipe("epochs", int)
    batch_size: int | None = _recipe("global batch size, split across DDP processes", int)
    lr: float | None = _recipe("Adam learning rate", float)
    adam_eps: float = option(1e-7, "Adam epsilon (Keras'; betas 0.9 / 0.999 as Keras and PyTorch)")
    weight_decay: float = option(0.0, "Adam weight decay")
    plateau: bool | None = _recipe("reduce the lr on a plateau of the validation loss", bool, **_ONOFF)
    plateau_factor: float | None = _recipe("plateau: lr factor", float)
    plateau_patience: int | None = _recipe("plateau: epochs without improvement before a reduction (Keras')", int)
    plateau_min_delta: float | None = _recipe(
        "plateau: absolute improvement that counts (Keras min_delta; PyTorch threshold_mode='abs')", float)
    min_lr: float | None = _recipe("plateau: lowest learning rate", float)
    head: str = option("authors", "classification head: authors (full precision, ReLU) | binary")
    head_units: int = option(256, "hidden width of the head")
    clip_latent: bool = option(True, "clip binary latent weights to [-1, 1] after each step", **_ONOFF)
    augment: bool = option(True, "Keras ImageDataGenerator-equivalent augmentation for training", **_ONOFF)
    aug_flip: bool = option(True, "augmentation: random horizontal flip (horizontal_flip)", **_ONOFF)
    aug_zoom: float = option(0.2, "augmentation: zoom_range, zx, zy ~ U(1-Z, 1+Z)")
    aug_shear: float = option(0.2, "augmentation: shear_range in degrees (Keras' unit)")
    aug_width_shift: float = option(0.3, "augmentation: width_shift_range, fraction of the width")
    aug_height_shift: float = option(0.3, "augmentation: height_shift_range, fraction of the height")
    aug_rotation: float = option(35.0, "augmentation: rotation_range in degrees")
    num_workers: int = option(4, "DataLoader decoding processes")
    seed: int = option(0, "random seed")
    amp: bool = option(True, "mixed precision on CUDA (torch.autocast float16 + GradScaler; never on CPU)",
                       **_ONOFF)
    sync_bn: bool = option(True, "batch-norm statistics over the global batch under DDP", **_ONOFF)
    device: str = option("auto", "auto | cpu | cuda | cuda:N")
    init: str = option("", "start from these weights (.tflite / .hbvpr / checkpoint); the head is trained afresh")
    skip_bad_images: bool = option(False, "skip (with a warning) files that are not decodable images", **_ONOFF)
    keep_every: int = option(0, "also keep epoch_NNN.pt every N epochs (0: last.pt and best.pt only)")
    max_train_batches: int = option(0, "at most N batches per epoch (0: all; for smoke runs)")
    tensorboard: bool = option(False, "also log to TensorBoard (if installed)", **_ONOFF)
    progress: bool = option(True, "tqdm progress bars", **_ONOFF)
    deterministic: bool = option(False, "torch.use_deterministic_algorithms(True) (slower on CUDA)", **_ONOFF)

    def to_dict(self) -> dict:
        """Return the settings as a JSON-able dict."""
        return dataclasses.asdict(self)


EXPORT_FORMATS = {"engine": ".hbvpr", "tflite": ".tflite"}  # output format -> its file suffix


@dataclass(frozen=True)
class ExportConfig:
    """What ``hbvpr export`` writes: ``source`` as ``output`` in ``output_format`` (default: from the suffix)."""

    source: str = option("", "training checkpoint (.pt), or a .tflite / .hbvpr model to convert", positional=True,
                         metavar="CHECKPOINT")
    output: str = option("", "file to write", short="-o", required=True, metavar="FILE")
    output_format: str | None = option(None, "output format", flag="--format", choices=tuple(EXPORT_FORMATS),
                                       default_text="from the {output} suffix, .hbvpr or .tflite")

    def resolved_format(self) -> str:
        """Return the output format (``output_format``, else the suffix of ``output``); ConfigError naming the field."""
        fmt = self.output_format
        if fmt is None:
            fmt = {v: k for k, v in EXPORT_FORMATS.items()}.get(Path(self.output).suffix.lower())
            if fmt is None:
                raise ConfigError(f"cannot tell the format from {Path(self.output).name}: set output_format "
                                  f"({' or '.join(EXPORT_FORMATS)})", "output_format")
        if fmt not in EXPORT_FORMATS:
            raise ConfigError(f"unknown output_format {fmt!r} (use {' or '.join(EXPORT_FORMATS)})", "output_format")
        return fmt


FIELDS = {f.name: f for f in dataclasses.fields(TrainConfig)}
FIELD_TYPES: dict[str, type] = {}
for _name, _hint in typing.get_type_hints(TrainConfig).items():
    _args = [a for a in typing.get_args(_hint) if a is not type(None)]
    FIELD_TYPES[_name] = _args[0] if _args else _hint


def _coerce(name: str, value, source: str):
    """Return ``value`` as field ``name``'s type; ConfigError naming ``source`` and the key (as written there)."""
    kind = FIELD_TYPES[name]
    if value is None and FIELDS[name].default is None:
        return None
    if kind is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{source}: option '{name}' must be true/false, got {value!r}")
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, (int, str)):
            raise ConfigError(f"{source}: option '{name}' must be an integer, got {value!r}")
        try:
            return int(value)
        except ValueError:
            raise ConfigError(f"{source}: option '{name}' must be an integer, got {value!r}") from None
    if kind is float:
        if isinstance(value, bool):
            raise ConfigError(f"{source}: option '{name}' must be a number, got {value!r}")
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{source}: option '{name}' must be a number, got {value!r}") from None
    if not isinstance(value, str):
        raise ConfigError(f"{source}: option '{name}' must be a string, got {value!r}")
    return value


def apply_overrides(config: TrainConfig, values: dict, source: str) -> TrainConfig:
    """Return ``config`` with ``values`` (name -> value) applied; unknown names are an error."""
    changes = {}
    for name, value in values.items():
        key = name.replace("-", "_")
        if key not in FIELDS:
            raise ConfigError(f"{source}: unknown training option '{name}'{did_you_mean(key, FIELDS)} "
                              f"(known: {', '.join(FIELDS)})")
        changes[key] = _coerce(key, value, source)
    return dataclasses.replace(config, **changes)


def load_config_file(path: Path, base: TrainConfig | None = None) -> TrainConfig:
    """Return ``base`` (default: the paper preset) updated from a ``.json`` or ``.toml`` file."""
    path = Path(path)
    if not path.is_file():
        raise HbvprError(f"config file not found: {path}")
    try:
        if path.suffix.lower() == ".toml":
            if tomllib is None:
                raise HbvprError(f"config file {path}: TOML needs Python >= 3.11 or 'pip install tomli'")
            values = tomllib.loads(path.read_text(encoding="utf-8"))
        elif path.suffix.lower() == ".json":
            values = json.loads(path.read_text(encoding="utf-8"))
        else:
            raise HbvprError(f"config file {path}: expected a .json or .toml file")
    except (json.JSONDecodeError, UnicodeDecodeError, ValueError) as exc:  # TOMLDecodeError is a ValueError
        raise HbvprError(f"config file {path} is not valid: {exc}") from None
    if not isinstance(values, dict):
        raise HbvprError(f"config file {path}: expected a table/object of options")
    return apply_overrides(base or TrainConfig(), values, f"config file {path}")


def validate(config: TrainConfig) -> None:
    """Raise ``ConfigError`` (naming the field) for settings of a resolved config that cannot work."""
    unset = [name for name in FIELDS if getattr(config, name) is None]
    if unset:
        raise ConfigError(f"training options not resolved from the recipe: {', '.join(unset)}", *unset)
    floats = [n for n, t in FIELD_TYPES.items() if t is float and not math.isfinite(getattr(config, n))]
    if floats:
        raise ConfigError(f"training option: {floats[0]} must be finite, got {getattr(config, floats[0])}", floats[0])
    c = config
    checks = [
        (c.epochs >= 1, "epochs", ">= 1"), (c.batch_size >= 1, "batch_size", ">= 1"), (c.lr > 0, "lr", "> 0"),
        (c.adam_eps > 0, "adam_eps", "> 0"), (c.weight_decay >= 0, "weight_decay", ">= 0"),
        (c.num_workers >= 0, "num_workers", ">= 0"), (0 < c.plateau_factor < 1, "plateau_factor", "in (0, 1)"),
        (c.plateau_patience >= 0, "plateau_patience", ">= 0"),
        (c.plateau_min_delta >= 0, "plateau_min_delta", ">= 0"), (c.min_lr >= 0, "min_lr", ">= 0"),
        (c.num_classes >= 0, "num_classes", ">= 0"), (c.keep_every >= 0, "keep_every", ">= 0"),
        (c.max_train_batches >= 0, "max_train_batches", ">= 0"),
    ]
    for ok, name, rule in checks:
        if not ok:
            raise ConfigError(f"training option: {name} must be {rule}, got {getattr(c, name)}", name)
    if not c.data:
        raise ConfigError("training option: data (the training dataset) is required", "data")
    head_spec(config)
    augment_settings(config)


def head_spec(config: TrainConfig | dict):
    """Return the :class:`~hbvpr.models.heads.HeadSpec` of a config (or of a checkpoint's config dict).

    A stored config without ``head`` comes from before the authors' head was the default: its head was
    the binary one with 512 units.
    """
    from ..models.heads import HeadSpec

    values = config if isinstance(config, dict) else config.to_dict()
    if "head" not in values:
        return HeadSpec("binary", 512)
    return HeadSpec(str(values["head"]), values.get("head_units", 256))


def augment_settings(config: TrainConfig):
    """Return the :class:`~hbvpr.train.augment.AugmentSettings` of ``config``, or None if ``augment`` is off."""
    from .augment import AugmentSettings

    if not config.augment:
        return None
    return AugmentSettings(horizontal_flip=config.aug_flip, zoom_range=config.aug_zoom,
                           shear_range_deg=config.aug_shear, width_shift_range=config.aug_width_shift,
                           height_shift_range=config.aug_height_shift, rotation_range_deg=config.aug_rotation)
