"""The authors' training recipes as named presets: ``hbds`` (HB{d}-FN) and ``floppynet`` (FloppyNet).

Values and where they come from (``HB-DS/`` = repository ``bferrarini/Half-Binary-Depthwise-Separable-Module``,
``FloppyNet_TRO/`` = ``bferrarini/FloppyNet_TRO``; docs/training.md lists the lines):

- ``hbds``: Adam lr 2e-4, batch 32, 200 epochs (``HB-DS/experiment_presets.py``, every HBd-FN preset);
  ``ReduceLROnPlateau(monitor='val_loss', factor=0.5, patience=5, min_delta=5e-4, min_lr=1e-5)``
  (factor/patience/min_lr from the presets, ``min_delta`` and the monitor from
  ``HB-DS/models/Lce_SeparableInputKernels.py``).
- ``floppynet``: Adam lr 5e-4, batch 24, 150 epochs (``FloppyNet_TRO/experiment_presets.py``), no
  learning-rate schedule (``FloppyNet_TRO/models/Lce_HybridShallow.py`` adds no callback). Turning the
  plateau on (``--plateau``) uses Keras' ``ReduceLROnPlateau`` defaults (0.1, 10, 1e-4, 0).

Shared by both (the :class:`~hbvpr.train.config.TrainConfig` defaults): Keras Adam ``epsilon=1e-7``, the
authors' full-precision 256-unit head, the six ``ImageDataGenerator`` augmentation settings.

``patience`` keeps Keras' meaning (reduce after ``patience`` epochs without an improvement larger than
``min_delta``); PyTorch's ``ReduceLROnPlateau`` reduces after ``patience + 1`` such epochs, so the
scheduler is built with ``patience - 1`` (:func:`make_plateau`).
"""

from __future__ import annotations

import dataclasses

from ..errors import HbvprError
from .config import DEFAULT_MODEL, TrainConfig, augment_settings, head_spec

RECIPE_FIELDS = ("lr", "batch_size", "epochs", "plateau", "plateau_factor", "plateau_patience",
                 "plateau_min_delta", "min_lr")
RECIPES: dict[str, dict] = {
    "hbds": {"lr": 2e-4, "batch_size": 32, "epochs": 200, "plateau": True, "plateau_factor": 0.5,
             "plateau_patience": 5, "plateau_min_delta": 5e-4, "min_lr": 1e-5},
    "floppynet": {"lr": 5e-4, "batch_size": 24, "epochs": 150, "plateau": False, "plateau_factor": 0.1,
                  "plateau_patience": 10, "plateau_min_delta": 1e-4, "min_lr": 0.0},
}


def default_recipe(model: str) -> str:
    """Return the recipe the authors used for ``model``: ``floppynet`` for FloppyNet, else ``hbds``."""
    return "floppynet" if model == "FloppyNet" else "hbds"


def resolve(config: TrainConfig, model: str | None = None) -> TrainConfig:
    """Return ``config`` with ``recipe`` named and every unset (``None``) recipe field filled from it.

    ``model``: the architecture when ``config.model`` is empty (e.g. from ``--init``); default HB12-FN.
    """
    model = config.model or model or DEFAULT_MODEL
    recipe = config.recipe or default_recipe(model)
    if recipe not in RECIPES:
        raise HbvprError(f"unknown recipe {recipe!r} (known: {', '.join(RECIPES)})")
    values = RECIPES[recipe]
    filled = {name: values[name] for name in RECIPE_FIELDS if getattr(config, name) is None}
    return dataclasses.replace(config, recipe=recipe, **filled)


def make_plateau(optimizer, config: TrainConfig):
    """Return the PyTorch scheduler equal to Keras' ``ReduceLROnPlateau`` of ``config``, or None if off.

    ``ReduceLROnPlateau(mode='min', factor, patience=max(patience - 1, 0), threshold=min_delta,
    threshold_mode='abs', min_lr)``: Keras compares ``loss < best - min_delta`` (absolute) and reduces
    when ``wait >= patience``; PyTorch when ``bad_epochs > patience``.
    """
    import torch

    if not config.plateau:
        return None
    return torch.optim.lr_scheduler.ReduceLROnPlateau(
        optimizer, mode="min", factor=config.plateau_factor, patience=max(config.plateau_patience - 1, 0),
        threshold=config.plateau_min_delta, threshold_mode="abs", min_lr=config.min_lr)


def show_config(config: TrainConfig) -> dict:
    """Return the resolved settings as a JSON-able dict (the recipe's values grouped, then every field)."""
    from ..models.floppynet import PLACES365_CLASSES

    aug = augment_settings(config)
    plateau = None
    if config.plateau:
        plateau = {"monitor": "val_loss", "factor": config.plateau_factor, "patience": config.plateau_patience,
                   "min_delta": config.plateau_min_delta, "min_lr": config.min_lr}
    return {
        "model": config.model or DEFAULT_MODEL, "recipe": config.recipe,
        "lr": config.lr, "batch_size": config.batch_size, "epochs": config.epochs,
        "optimizer": {"name": "adam", "beta1": 0.9, "beta2": 0.999, "eps": config.adam_eps,
                      "weight_decay": config.weight_decay},
        "plateau": plateau,
        "augment": None if aug is None else dataclasses.asdict(aug),
        "head": head_spec(config).describe(config.num_classes or PLACES365_CLASSES),
        "loss": "cross-entropy on the logits (softmax in the loss)",
        "settings": config.to_dict(),
    }
