"""The method registry: method name -> describer factory, one table (``METHODS``).

Each entry names its factory as ``"module:function"``; the module is imported with importlib only when
the method is created, so ``import hbvpr.vpr`` loads neither the engine (numba) nor torch. The CNN
references (VGG16, AlexNet, CALC) need torch and live in :mod:`hbvpr.models.reference_describers`;
``vpr`` never imports torch, not even lazily in a function: the registry reaches them by module name only
(the one upward reference in the layering, by design, so a user without torch can still run everything
else). A ``.tflite``/``.hbvpr`` path is a method too (the engine describer of that file).

``factory(arg, **options)``: ``arg`` is the entry's variant/architecture/model name; ``options`` are the
``get_describer`` keywords the entry lists (``weights``, ``allow_random_weights``, ``threads``,
``seqslam_size``). Everything else that lists methods (the benchmark's baselines and help, the demo's
methods) is derived from ``METHODS``: adding a method is one describer module plus one row here.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import import_module
from pathlib import Path

from ...errors import HbvprError, did_you_mean
from ...catalog import MODEL_SUFFIXES, paper_model_names

__all__ = ["METHODS", "MethodSpec", "OPTIONS", "applicable_options", "baselines", "demo_methods",
           "get_describer", "list_methods", "method_kind", "methods_help"]

# every keyword get_describer knows; a MethodSpec's options are a subset
OPTIONS = ("weights", "allow_random_weights", "threads", "seqslam_size")


@dataclass(frozen=True)
class MethodSpec:
    """A built-in method: its kind, factory ``"module:function"``, first argument and accepted options.

    ``demo``: whether ``hbvpr demo`` evaluates it by default (a quick method with its weights at hand).
    """

    kind: str
    factory: str
    arg: str
    options: tuple[str, ...] = ()
    demo: bool = False


_ENGINE = "hbvpr.vpr.describers.engine:create"
_HOG = "hbvpr.vpr.describers.hog:create"
_COHOG = "hbvpr.vpr.describers.cohog:create"
_SEQSLAM = "hbvpr.vpr.describers.seqslam:create"
_REFS = "hbvpr.models.reference_describers:create_describer"  # torch: by name only (module docstring)
_BNN = tuple(paper_model_names())
_ENGINE_OPTIONS = ("weights", "threads")
_CNN_OPTIONS = ("weights", "allow_random_weights")

METHODS: dict[str, MethodSpec] = {
    **{name: MethodSpec("BNN", _ENGINE, name, _ENGINE_OPTIONS, demo=name in ("HB12-FN", "FloppyNet"))
       for name in _BNN},
    "HOG": MethodSpec("trainless", _HOG, "paper", demo=True),
    "HOG-vprbench": MethodSpec("trainless", _HOG, "vprbench", demo=True),
    "CoHOG": MethodSpec("trainless", _COHOG, "authors", demo=True),
    "CoHOG-vprbench": MethodSpec("trainless", _COHOG, "vprbench", demo=True),
    "SeqSLAM": MethodSpec("trainless", _SEQSLAM, "original", ("seqslam_size",)),
    "VGG16": MethodSpec("CNN", _REFS, "VGG16", _CNN_OPTIONS),
    "AlexNet": MethodSpec("CNN", _REFS, "AlexNet", _CNN_OPTIONS),
    "CALC": MethodSpec("CNN", _REFS, "CALC", _CNN_OPTIONS),
}
_PATH_SPEC = MethodSpec("BNN", _ENGINE, "", ("threads",))  # a .tflite/.hbvpr path: the file is the weights
assert all(set(spec.options) <= set(OPTIONS) for spec in METHODS.values())


def list_methods() -> list[str]:
    """Return the built-in method names (a ``.tflite``/``.hbvpr`` path is accepted too)."""
    return list(METHODS)


def baselines() -> tuple[str, ...]:
    """Return the methods that are not BNNs (the benchmark times them through their ``describe``)."""
    return tuple(name for name, spec in METHODS.items() if spec.kind != "BNN")


def demo_methods() -> tuple[list[str], list[str]]:
    """Return (the methods ``hbvpr demo`` evaluates by default, the CNN references it leaves out)."""
    return ([name for name, spec in METHODS.items() if spec.demo],
            [name for name, spec in METHODS.items() if spec.kind == "CNN"])


def methods_help() -> str:
    """Return the method names for a help text: "HB1-FN, ..., CALC or a .tflite/.hbvpr path"."""
    return f"{', '.join(METHODS)} or a .tflite/.hbvpr path"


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


def _spec_of(name) -> tuple[str, MethodSpec]:
    """Return (label, spec) of a method name or model path; a path is labelled by its file name."""
    if _is_model_path(name):  # a missing file: HbvprError from catalog.resolve_model_file
        # labelled by file name with extension: hb12.hbvpr and hb12.tflite are two results, never merged
        return Path(str(name)).name, _PATH_SPEC
    return _lookup(str(name))


def get_describer(name: str, *, run_wide: bool = False, **options):
    """Return the describer for a method name or a ``.tflite``/``.hbvpr`` path.

    ``options`` are checked against the method's spec (``MethodSpec.options``); a value of None means
    "not given". ``weights``: a model file for a BNN name, or the weights of a CNN reference;
    ``allow_random_weights`` (CNNs); ``threads``: the engine's thread count (BNNs); ``seqslam_size``:
    SeqSLAM's thumbnail "WxH". An option the method does not take raises HbvprError naming it, unless
    ``run_wide``: then ``options`` are one run's settings for several methods and this method gets
    :func:`applicable_options` of them (``weights`` is never dropped).
    """
    unknown = [k for k in options if k not in OPTIONS]
    if unknown:
        raise HbvprError(f"unknown describer option {unknown[0]!r}{did_you_mean(unknown[0], OPTIONS)} "
                         f"(known: {', '.join(OPTIONS)})")
    label, spec = _spec_of(name)
    given = applicable_options(name, **options) if run_wide else {k: v for k, v in options.items() if v is not None}
    refused = [k for k in given if k not in spec.options]
    if refused == ["weights"] and spec is not _PATH_SPEC:
        raise HbvprError(f"method {label} has no weights (weights apply to BNN and CNN methods)")
    if refused:
        takes = ", ".join(spec.options) or "no options"
        raise HbvprError(f"method {label} does not take {', '.join(refused)} (it takes: {takes})")
    if spec is _PATH_SPEC:
        return _factory(label, spec)(label, weights=str(name), **given)
    return _factory(label, spec)(spec.arg, **given)


def applicable_options(name: str, **options) -> dict:
    """Return the run-wide ``options`` that method ``name`` takes (None values dropped).

    One run can list several methods with one set of settings (``threads`` for the BNNs, ``seqslam_size``
    for SeqSLAM): the settings a method does not take are left out for it, except ``weights``, which
    names one method's file and is never dropped silently (``get_describer`` refuses it).
    """
    spec = _spec_of(name)[1]
    return {k: v for k, v in options.items()
            if v is not None and (k in spec.options or (k == "weights" and spec is not _PATH_SPEC))}


def method_kind(name: str) -> str:
    """Return the kind ("BNN" | "CNN" | "trainless") of a method name or model path."""
    if _is_model_path(name):
        return "BNN"
    return _lookup(str(name))[1].kind
