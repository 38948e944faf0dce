"""The method registry: method name -> describer factory, one table (``METHODS``).

Each entry names its factory as ``"module:function"``; the module is imported with importlib only when
the method is created, so ``import hbvpr.vpr`` loads neither the engine (numba) nor torch. The CNN
references (VGG16, AlexNet, CALC) need torch and live in :mod:`hbvpr.models.reference_describers`;
``vpr`` never imports torch, not even lazily in a function: the registry reaches them by module name only
(the one upward reference in the layering, by design, so a user without torch can still run everything
else). A ``.tflite``/``.hbvpr`` path is a method too (the engine describer of that file).

``factory(arg, **options)``: ``arg`` is the entry's variant/architecture/model name; ``options`` are the
``get_describer`` keywords the entry lists (``weights``, ``allow_random_weights``, ``threads``).
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import import_module
from pathlib import Path

from ...errors import HbvprError, did_you_mean
from ...catalog import MODEL_SUFFIXES, paper_model_names

__all__ = ["METHODS", "MethodSpec", "get_describer", "list_methods", "method_kind"]


@dataclass(frozen=True)
class MethodSpec:
    """A built-in method: its kind, factory ``"module:function"``, first argument and accepted options."""

    kind: str
    factory: str
    arg: str
    options: tuple[str, ...] = ()


_ENGINE = "hbvpr.vpr.describers.engine:create"
_HOG = "hbvpr.vpr.describers.hog:create"
_COHOG = "hbvpr.vpr.describers.cohog:create"
_SEQSLAM = "hbvpr.vpr.describers.seqslam:create"
_REFS = "hbvpr.models.reference_describers:create_describer"  # torch: by name only (module docstring)
_BNN = tuple(paper_model_names())
_ENGINE_OPTIONS = ("weights", "threads")
_CNN_OPTIONS = ("weights", "allow_random_weights")

METHODS: dict[str, MethodSpec] = {
    **{name: MethodSpec("BNN", _ENGINE, name, _ENGINE_OPTIONS) for name in _BNN},
    "HOG": MethodSpec("trainless", _HOG, "paper"),
    "HOG-vprbench": MethodSpec("trainless", _HOG, "vprbench"),
    "CoHOG": MethodSpec("trainless", _COHOG, "authors"),
    "CoHOG-vprbench": MethodSpec("trainless", _COHOG, "vprbench"),
    "SeqSLAM": MethodSpec("trainless", _SEQSLAM, "original", ("seqslam_size",)),
    "VGG16": MethodSpec("CNN", _REFS, "VGG16", _CNN_OPTIONS),
    "AlexNet": MethodSpec("CNN", _REFS, "AlexNet", _CNN_OPTIONS),
    "CALC": MethodSpec("CNN", _REFS, "CALC", _CNN_OPTIONS),
}


def list_methods() -> list[str]:
    """Return the built-in method names (a ``.tflite``/``.hbvpr`` path is accepted too)."""
    return list(METHODS)


def _is_model_path(name) -> bool:
    return Path(str(name)).suffix.lower() in MODEL_SUFFIXES


CHECKPOINT_SUFFIXES = (".pt", ".pth", ".ckpt")


def _lookup(name: str) -> tuple[str, MethodSpec]:
    """Return (canonical name, spec) of a method name (case-insensitive), or raise HbvprError."""
    if Path(str(name)).suffix.lower() in CHECKPOINT_SUFFIXES:
        raise HbvprError(f"{name} is a training checkpoint, not a model file: export it first with "
                         f"`hbvpr export {name} -o {Path(str(name)).with_suffix('.hbvpr').name}`, then evaluate "
                         "that file (--method FILE.hbvpr)")
    if name in METHODS:
        return name, METHODS[name]
    key = {k.lower(): k for k in METHODS}.get(name.lower())
    if key is None:
        raise HbvprError(f"unknown method '{name}'{did_you_mean(name, METHODS)} (built-in: {', '.join(METHODS)}; "
                         "or a .tflite/.hbvpr path)")
    return key, METHODS[key]


def _factory(key: str, spec: MethodSpec):
    module_name, func_name = spec.factory.split(":")
    try:
        return getattr(import_module(module_name), func_name)
    except (ImportError, AttributeError) as exc:
        raise HbvprError(f"method {key} is not available ({exc})") from None


def get_describer(name: str, *, weights=None, allow_random_weights: bool = False, threads: int | None = None,
                  seqslam_size=None):
    """Return the describer for a method name or a ``.tflite``/``.hbvpr`` path.

    ``weights``: a model file for a BNN name, or the weights of a CNN reference; ``threads`` the engine's
    thread count (BNNs only); ``seqslam_size``: SeqSLAM's thumbnail "WxH" (ignored by other methods, so one
    run can list SeqSLAM next to them).
    """
    if _is_model_path(name):  # a missing file: HbvprError from catalog.resolve_model_file
        # labelled by file name with extension: hb12.hbvpr and hb12.tflite are two results, never merged
        return _factory(str(name), METHODS[_BNN[0]])(Path(name).name, weights=str(name), threads=threads)
    key, spec = _lookup(str(name))
    if weights is not None and "weights" not in spec.options:
        raise HbvprError(f"method {key} has no weights (weights apply to BNN and CNN methods)")
    given = {"weights": weights, "allow_random_weights": allow_random_weights, "threads": threads,
             "seqslam_size": seqslam_size}
    return _factory(key, spec)(spec.arg, **{option: given[option] for option in spec.options})


def method_kind(name: str) -> str:
    """Return the kind ("BNN" | "CNN" | "trainless") of a method name or model path."""
    if _is_model_path(name):
        return "BNN"
    return _lookup(str(name))[1].kind
