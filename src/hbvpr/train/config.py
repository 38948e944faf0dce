"""Training configuration: the paper's recipe as defaults, overridable by a JSON/TOML file and CLI flags.

Precedence (lowest first): :class:`TrainConfig` defaults → ``--config FILE`` (``.json`` or ``.toml``; flat
keys named as the fields below) → command-line flags. Unknown keys are an error naming the key.

Paper recipe (Ferrarini et al., IROS 2022, Sec. IV): Places365 (365 classes), Adam with learning rate
5e-4, batch size 24, 150 epochs, learning rate reduced on plateau of the validation loss, latent
weights of the binary layers clipped to [-1, 1] after each step, cross-entropy loss. The plateau
factor/patience are Keras' ``ReduceLROnPlateau`` defaults (0.1 / 10), the framework the authors used.
"""

from __future__ import annotations

import dataclasses
import json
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
    """Every training hyper-parameter; the defaults are the paper's recipe."""

    model: str = ""  # "" = the --init file's architecture, else HB12-FN (the paper's headline model)
    data: str = ""  # dataset root (Places365 layout) or a train file list
    val_data: str = ""  # optional: separate validation root or file list (default: DATA's "val" split)
    out: str = "runs/train"  # output folder: last.pt, best.pt, epoch_NNN.pt, log.csv
    num_classes: int = 0  # 0: number of classes found in the training data
    epochs: int = 150
    batch_size: int = 24  # global batch size (split across DDP processes)
    lr: float = 5e-4
    weight_decay: float = 0.0
    plateau_factor: float = 0.1
    plateau_patience: int = 10
    min_lr: float = 0.0
    clip_latent: bool = True  # clip binary layers' latent weights to [-1, 1] after each step
    augment: bool = True  # random crop (from 227+crop_margin) and horizontal flip for training
    crop_margin: int = 13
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


def _coerce(name: str, value, source: str):
    kind = type(getattr(TrainConfig(), name))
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
    """Raise ``HbvprError`` for settings that cannot work (naming the option)."""
    checks = [
        (config.epochs >= 1, "epochs must be >= 1"),
        (config.batch_size >= 1, "batch_size must be >= 1"),
        (config.lr > 0, "lr must be > 0"),
        (config.num_workers >= 0, "num_workers must be >= 0"),
        (0 < config.plateau_factor < 1, "plateau_factor must be in (0, 1)"),
        (config.plateau_patience >= 0, "plateau_patience must be >= 0"),
        (config.crop_margin >= 0, "crop_margin must be >= 0"),
        (config.num_classes >= 0, "num_classes must be >= 0"),
        (config.keep_every >= 0, "keep_every must be >= 0"),
        (config.max_train_batches >= 0, "max_train_batches must be >= 0"),
        (bool(config.data), "data (the training dataset) is required"),
    ]
    for ok, message in checks:
        if not ok:
            raise HbvprError(f"training option: {message}")
