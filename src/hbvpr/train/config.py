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

from ..errors import HbvprError

try:  # Python >= 3.11
    import tomllib
except ImportError:  # pragma: no cover - Python 3.10: TOML configs need the 'tomli' package
    try:
        import tomli as tomllib
    except ImportError:
        tomllib = None


@dataclass
class TrainConfig:
    """Every training hyper-parameter; ``None`` = the recipe's value (see :mod:`hbvpr.train.recipes`)."""

    model: str = ""  # "" = the --init file's architecture, else HB12-FN (the paper's headline model)
    data: str = ""  # dataset root (Places365 layout) or a train file list
    val_data: str = ""  # optional: separate validation root or file list (default: DATA's "val" split)
    out: str = "runs/train"  # output folder: last.pt, best.pt, epoch_NNN.pt, log.csv
    num_classes: int = 0  # 0: number of classes found in the training data
    recipe: str = ""  # "" = the model's own: "hbds" for HB{d}-FN, "floppynet" for FloppyNet
    epochs: int | None = None
    batch_size: int | None = None  # global batch size (split across DDP processes)
    lr: float | None = None  # Adam learning rate
    adam_eps: float = 1e-7  # Keras' Adam epsilon (beta 0.9 / 0.999 as Keras and PyTorch)
    weight_decay: float = 0.0
    plateau: bool | None = None  # reduce the lr on a plateau of the validation loss
    plateau_factor: float | None = None
    plateau_patience: int | None = None  # Keras semantics: epochs without improvement before a reduction
    plateau_min_delta: float | None = None  # absolute (Keras min_delta; PyTorch threshold_mode='abs')
    min_lr: float | None = None
    head: str = "authors"  # "authors" (full precision, ReLU) | "binary"
    head_units: int = 256
    clip_latent: bool = True  # clip binary layers' latent weights to [-1, 1] after each step
    augment: bool = True  # Keras ImageDataGenerator-equivalent augmentation for training
    aug_flip: bool = True  # horizontal_flip
    aug_zoom: float = 0.2  # zoom_range: zx, zy ~ U(1 - z, 1 + z)
    aug_shear: float = 0.2  # shear_range, degrees (Keras' unit)
    aug_width_shift: float = 0.3  # width_shift_range, fraction of the width
    aug_height_shift: float = 0.3  # height_shift_range, fraction of the height
    aug_rotation: float = 35.0  # rotation_range, degrees
    num_workers: int = 4
    seed: int = 0
    amp: bool = True  # mixed precision (torch.autocast float16 + GradScaler); CUDA only, ignored on CPU
    sync_bn: bool = True  # batch-norm statistics over the global batch under DDP
    device: str = "auto"  # "auto" | "cpu" | "cuda" | "cuda:N"
    init: str = ""  # .tflite / .hbvpr / checkpoint to start from (fine-tuning; the head is new)
    skip_bad_images: bool = False
    keep_every: int = 0  # also keep epoch_NNN.pt every N epochs (0: only last.pt and best.pt)
    max_train_batches: int = 0  # limit batches per epoch (0: all); for smoke runs
    tensorboard: bool = False  # also log to TensorBoard if it is installed
    progress: bool = True  # tqdm progress bars
    deterministic: bool = False  # torch.use_deterministic_algorithms (slower on CUDA)

    def to_dict(self) -> dict:
        """Return the settings as a JSON-able dict."""
        return dataclasses.asdict(self)


FIELDS = {f.name: f for f in dataclasses.fields(TrainConfig)}
FIELD_TYPES: dict[str, type] = {}
for _name, _hint in typing.get_type_hints(TrainConfig).items():
    _args = [a for a in typing.get_args(_hint) if a is not type(None)]
    FIELD_TYPES[_name] = _args[0] if _args else _hint


def _coerce(name: str, value, source: str):
    kind = FIELD_TYPES[name]
    if value is None and FIELDS[name].default is None:
        return None
    if kind is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise HbvprError(f"{source}: option '{name}' must be true/false, got {value!r}")
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, (int, str)):
            raise HbvprError(f"{source}: option '{name}' must be an integer, got {value!r}")
        try:
            return int(value)
        except ValueError:
            raise HbvprError(f"{source}: option '{name}' must be an integer, got {value!r}") from None
    if kind is float:
        if isinstance(value, bool):
            raise HbvprError(f"{source}: option '{name}' must be a number, got {value!r}")
        try:
            return float(value)
        except (TypeError, ValueError):
            raise HbvprError(f"{source}: option '{name}' must be a number, got {value!r}") from None
    if not isinstance(value, str):
        raise HbvprError(f"{source}: option '{name}' must be a string, got {value!r}")
    return value


def apply_overrides(config: TrainConfig, values: dict, source: str) -> TrainConfig:
    """Return ``config`` with ``values`` (name -> value) applied; unknown names are an error."""
    changes = {}
    for name, value in values.items():
        key = name.replace("-", "_")
        if key not in FIELDS:
            raise HbvprError(f"{source}: unknown training option '{name}' (known: {', '.join(FIELDS)})")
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
    """Raise ``HbvprError`` for settings of a resolved config that cannot work (naming the option)."""
    unset = [name for name in FIELDS if getattr(config, name) is None]
    if unset:
        raise HbvprError(f"training options not resolved from the recipe: {', '.join(unset)}")
    finite = all(math.isfinite(getattr(config, n)) for n, t in FIELD_TYPES.items() if t is float)
    checks = [
        (finite, "every numeric option must be finite"),
        (config.epochs >= 1, "epochs must be >= 1"),
        (config.batch_size >= 1, "batch_size must be >= 1"),
        (config.lr > 0, "lr must be > 0"),
        (config.adam_eps > 0, "adam_eps must be > 0"),
        (config.weight_decay >= 0, "weight_decay must be >= 0"),
        (config.num_workers >= 0, "num_workers must be >= 0"),
        (0 < config.plateau_factor < 1, "plateau_factor must be in (0, 1)"),
        (config.plateau_patience >= 0, "plateau_patience must be >= 0"),
        (config.plateau_min_delta >= 0, "plateau_min_delta must be >= 0"),
        (config.min_lr >= 0, "min_lr must be >= 0"),
        (config.num_classes >= 0, "num_classes must be >= 0"),
        (config.keep_every >= 0, "keep_every must be >= 0"),
        (config.max_train_batches >= 0, "max_train_batches must be >= 0"),
        (bool(config.data), "data (the training dataset) is required"),
    ]
    for ok, message in checks:
        if not ok:
            raise HbvprError(f"training option: {message}")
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
