"""The describer protocol: what ``hbvpr.vpr`` (extraction, matching, evaluation) and ``hbvpr.bench`` call.

A describer turns images into one float vector each::

    name: str                 # "HB12-FN", "HOG", ...
    kind: str                 # "BNN" | "CNN" | "trainless" | "custom"
    hooks: frozenset[str]     # the optional hooks it implements (a subset of HOOKS), declared
    cache_key() -> dict       # JSON-able: method, weights hash, preprocessing parameters
    prepare(image_rgb)        # uint8 [H, W, 3] RGB -> model input (untimed; runs in decode threads)
    describe(batch)           # stacked prepare() outputs [N, ...] -> float32 [N, D] (timed)

Optional shape attributes, for callers that preallocate (maps, loop closure); None (or absent) when not
fixed, read through :func:`input_shape` and :func:`descriptor_dim`:

    input_shape: tuple[int, ...] | None   # the shape of one prepare() output, e.g. (227, 227, 3)
    descriptor_dim: int | None            # D, the length of one descriptor (= the sign bits of a map code)

Optional hooks, used only when named in ``hooks`` (never looked up with ``getattr``):

- ``prepare_into(image_rgb, out)``: write ``prepare(image_rgb)`` into a preallocated batch row ``out``;
- ``replicas(n)``: n describers with the same weights that may run concurrently, one per extraction worker;
- ``warm_up()``: load/compile ahead of time (run in a background thread; errors there are ignored);
- ``similarity(query, ref)``: its own matcher, [n_q, D], [n_r, D] -> [n_q, n_r], higher = more similar
  (CoHOG); a describer without it is matched by cosine (or Hamming on sign bits);
- ``default_sequence()``: the ``hbvpr.vpr.sequence.SequenceConfig`` applied to its scores when the run
  sets none (SeqSLAM's own sequence step); a run's ``sequence`` setting replaces it.

:class:`BaseDescriber` is the base class of hbvpr's own describers (and the easiest way to write one);
any object with these members is accepted (the CNN references in :mod:`hbvpr.models` cannot import
``vpr``, so they follow the protocol without subclassing). The functions below are the one place that
interprets the hooks.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar, Protocol, runtime_checkable

import numpy as np

from ...errors import HbvprError

HOOKS = ("prepare_into", "replicas", "warm_up", "similarity", "default_sequence")
KINDS = ("BNN", "CNN", "trainless", "custom")
_REQUIRED = ("cache_key", "prepare", "describe")


@runtime_checkable
class Describer(Protocol):
    """Images -> descriptors float32 [N, D]; see the module docstring for the members and hooks."""

    name: str
    kind: str
    hooks: frozenset[str]

    def cache_key(self) -> dict:
        """Return every parameter that changes the descriptor (JSON-able)."""

    def prepare(self, image_rgb: np.ndarray) -> np.ndarray:
        """Return the model input of one uint8 RGB image [H, W, 3] (untimed)."""

    def describe(self, batch: np.ndarray) -> np.ndarray:
        """Return float32 [N, D] for stacked ``prepare`` outputs [N, ...] (timed)."""


class BaseDescriber(ABC):
    """Base class of a describer: subclasses set ``name``/``kind``, implement the three methods, and list
    the optional hooks they implement in ``hooks`` (checked when the class is defined)."""

    name: str = ""
    kind: str = "custom"
    hooks: ClassVar[frozenset[str]] = frozenset()
    input_shape: tuple[int, ...] | None = None
    descriptor_dim: int | None = None

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        unknown = set(cls.hooks) - set(HOOKS)
        if unknown:
            raise TypeError(f"{cls.__name__}.hooks names unknown hooks {sorted(unknown)} (known: {', '.join(HOOKS)})")
        missing = [h for h in cls.hooks if not callable(getattr(cls, h, None))]
        if missing:
            raise TypeError(f"{cls.__name__} declares hooks {missing} but does not define them")

    @abstractmethod
    def cache_key(self) -> dict:
        """Return every parameter that changes the descriptor (JSON-able)."""

    @abstractmethod
    def prepare(self, image_rgb: np.ndarray) -> np.ndarray:
        """Return the model input of one uint8 RGB image [H, W, 3] (untimed)."""

    @abstractmethod
    def describe(self, batch: np.ndarray) -> np.ndarray:
        """Return float32 [N, D] for stacked ``prepare`` outputs [N, ...] (timed)."""


def check_describer(obj, what: str = "method"):
    """Return ``obj`` if it follows the describer protocol, else raise HbvprError naming what is missing."""
    if isinstance(obj, BaseDescriber):
        return obj
    label = getattr(obj, "name", None) or type(obj).__name__
    missing = [m for m in ("name", "kind", "hooks") if not hasattr(obj, m)]
    missing += [m for m in _REQUIRED if not callable(getattr(obj, m, None))]
    if missing:
        raise HbvprError(f"{what} {label!r} is not a describer: it lacks {', '.join(missing)} "
                         "(subclass hbvpr.vpr.describers.BaseDescriber)")
    bad = [h for h in obj.hooks if h not in HOOKS or not callable(getattr(obj, h, None))]
    if bad:
        raise HbvprError(f"{what} {label!r} declares hooks it does not implement or that do not exist: {bad}")
    return obj


def has_hook(describer, hook: str) -> bool:
    """Return whether ``describer`` declares the optional ``hook`` (one of ``HOOKS``)."""
    return hook in describer.hooks


def prepare_into(describer, image_rgb: np.ndarray, out: np.ndarray) -> None:
    """Write ``describer.prepare(image_rgb)`` into ``out`` (its ``prepare_into`` hook when declared)."""
    if has_hook(describer, "prepare_into"):
        describer.prepare_into(image_rgb, out)
        return
    x = describer.prepare(image_rgb)
    if np.shape(x) != out.shape:
        raise HbvprError(f"describer {describer.name} prepared images of different shapes "
                         f"({list(out.shape)} and {list(np.shape(x))}); cannot batch them")
    out[...] = x


def input_shape(describer) -> tuple[int, ...]:
    """Return the fixed shape of one ``prepare`` output (``describer.input_shape``), or raise HbvprError."""
    shape = getattr(describer, "input_shape", None)
    if shape is None:
        raise HbvprError(f"describer {describer.name} declares no fixed input_shape (needed to batch frames)")
    return tuple(int(v) for v in shape)


def descriptor_dim(describer) -> int:
    """Return the descriptor length D (``describer.descriptor_dim``), or raise HbvprError."""
    dim = getattr(describer, "descriptor_dim", None)
    if dim is None:
        raise HbvprError(f"describer {describer.name} declares no descriptor_dim (needed to size map codes)")
    return int(dim)


def replicas(describer, n: int) -> list | None:
    """Return ``describer.replicas(n)`` as a list when the hook is declared, else None."""
    return list(describer.replicas(n)) if has_hook(describer, "replicas") else None


def warm_up(describer) -> None:
    """Run ``describer.warm_up()`` when the hook is declared (nothing otherwise)."""
    if has_hook(describer, "warm_up"):
        describer.warm_up()


def own_similarity(describer):
    """Return the describer's own matcher ``similarity(query, ref) -> [n_q, n_r]``, or None (cosine/Hamming)."""
    return describer.similarity if has_hook(describer, "similarity") else None


def default_sequence(describer):
    """Return the describer's own sequence step (its ``default_sequence`` hook), or None."""
    return describer.default_sequence() if has_hook(describer, "default_sequence") else None
