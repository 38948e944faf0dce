"""Model registry: ``create_model(name)`` and ``list_models()``.

Built in: ``"HB{d}-FN"`` for any depth multiplier d >= 1 (the paper's d = 1, 4, 8, 12, 24, 48 are
listed) and ``"FloppyNet"``. Other modules add networks with ``register_model(name, factory)``
(the CNN references in :mod:`hbvpr.models.references` do so when imported; the registry imports
that module on first use).

Contract for a registered model (tests loop over ``list_models()`` and check it):
``factory()`` takes no arguments and returns an ``nn.Module`` with attributes
``input_shape`` (per-sample ``(C, H, W)``) and ``output_shape`` (per-sample descriptor shape),
whose ``forward`` maps float ``[N, *input_shape]`` to ``[N, *output_shape]``.
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import Callable

from torch import nn

from ..catalog import bnn_structure, is_bnn_family, paper_model_names
from ..errors import HbvprError
from .floppynet import PLACES365_CLASSES, FloppyNet
from .hbdfn import HBdFN
from .heads import HeadSpec

Factory = Callable[[], nn.Module]

_REGISTERED: dict[str, Factory] = {}
_PLUGINS = ("hbvpr.models.references",)
_plugins_loaded = False


def register_model(name: str, factory: Factory) -> None:
    """Register ``factory() -> nn.Module`` under ``name`` (see the module docstring's contract)."""
    if not isinstance(name, str) or not name:
        raise HbvprError(f"model name must be a non-empty string, got {name!r}")
    if is_bnn_family(name):
        raise HbvprError(f"model name {name!r} is reserved for the HB-DS/FloppyNet family")
    if not callable(factory):
        raise HbvprError(f"factory for model {name!r} is not callable")
    existing = _REGISTERED.get(name)
    if existing is not None and existing is not factory:
        raise HbvprError(f"model {name!r} is already registered")
    _REGISTERED[name] = factory


def _load_plugins() -> None:
    global _plugins_loaded
    if _plugins_loaded:
        return
    _plugins_loaded = True
    for module in _PLUGINS:
        if importlib.util.find_spec(module) is not None:
            importlib.import_module(module)


def list_models() -> list[str]:
    """Return the registered model names: the paper's seven BNNs first, then registered others."""
    _load_plugins()
    return paper_model_names() + sorted(_REGISTERED)


def create_model(name: str, num_classes: int | None = PLACES365_CLASSES,
                 head: HeadSpec | None = None) -> nn.Module:
    """Build the PyTorch network registered as ``name`` (random initialisation, train mode).

    ``"HB{d}-FN"`` / ``"FloppyNet"``: ``model(x)`` maps ``[N, 3, 227, 227]`` in [0, 1] to
    ``pool5`` ``[N, 256, 6, 6]``; ``model.classify(x)`` gives ``[N, num_classes]`` logits
    (``num_classes=None``: no head). ``head`` (:class:`~hbvpr.models.heads.HeadSpec`, default the authors'
    full-precision 256-unit head) and ``num_classes`` apply to that family only.
    """
    if not isinstance(name, str):
        raise HbvprError(f"model name must be a string, got {name!r}")
    structure = bnn_structure(name)
    if structure is not None and structure[1] is None:
        return FloppyNet(num_classes=num_classes, head=head)
    if structure is not None:
        return HBdFN(structure[1], num_classes=num_classes, head=head)
    _load_plugins()
    factory = _REGISTERED.get(name)
    if factory is None:
        raise HbvprError(f"unknown model {name!r}; available: {', '.join(list_models())} "
                         "(or any HB{d}-FN)")
    if num_classes != PLACES365_CLASSES or head is not None:
        raise HbvprError(f"num_classes and head apply to the HB{{d}}-FN/FloppyNet family, not {name!r}")
    return factory()
