"""Settings of the loop closer and the map commands (``hbvpr loop``, ``hbvpr map ...``), each declared once.

Every field is a :func:`hbvpr.settings.option`: its default and help text live here only. The CLI generates
the commands' options from these fields (``hbvpr.cli._options``; ``{field}`` in a help text is another
setting, shown as its flag), and the library takes the same values (``LoopCloser``'s keyword defaults,
``run_records(m, frames, threshold, LoopRunConfig)``, ``calibrate_map(..., CalibrationConfig)``,
``Map.create``, ``query_stream``). A bad value raises ``ConfigError`` naming the field
(``exclude_recent``); the CLI shows it with the flag (``--exclude-recent``).
Fields without help (``backend``, ``params``) are library-only: the CLI fills them from the backend
options (``cli/backendargs.py``). numpy-free, so building the parser stays cheap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from ..errors import ConfigError
from ..settings import option

__all__ = ["CONTRAST_WITH_SEQUENCE", "CalibrationConfig", "LoopConfig", "LoopRunConfig", "MapBuildConfig",
           "MapQueryConfig", "TruthConfig", "backend_names", "check_contrast", "check_int"]

CONTRAST_WITH_SEQUENCE = 10  # SeqSLAM's R: the contrast window when a sequence score is asked for without one


def check_int(name: str, value, minimum: int) -> int:
    """Return ``value`` as int; ConfigError naming field ``name`` unless it is an integer >= ``minimum``."""
    if isinstance(value, bool) or not hasattr(value, "__index__") or int(value) < minimum:
        raise ConfigError(f"{name} must be an integer >= {minimum}, got {value!r}", name)
    return int(value)


def check_contrast(sequence: int, contrast: int | None) -> int | None:
    """Return the contrast window: None -> ``CONTRAST_WITH_SEQUENCE`` with sequence > 1 (else none); 0 -> none.

    ConfigError naming ``contrast`` for anything but None, 0 or an integer >= 2.
    """
    if contrast is None:
        return CONTRAST_WITH_SEQUENCE if sequence > 1 else None
    if isinstance(contrast, bool) or not hasattr(contrast, "__index__") or int(contrast) < 0 or contrast == 1:
        raise ConfigError(f"contrast must be 0 (none) or an integer >= 2, got {contrast!r}", "contrast")
    return int(contrast) or None


def _sequence():
    """Return the ``sequence`` field of the loop and query settings (one declaration)."""
    return option(1, "causal sequence score of the last L frames (L = 1: single images)", metavar="L")


def _threads():
    """Return the ``threads`` field of the map and loop settings (one declaration)."""
    return option(1, "engine and search threads", metavar="N")


def backend_names() -> list[str]:
    """Return the registered search backends (``maps.backends.BACKENDS``), read when a parser is built."""
    from .backends import BACKENDS

    return list(BACKENDS)


@dataclass(frozen=True)
class LoopRunConfig:
    """How a stream runs through a ``LoopCloser``: ``hbvpr loop``, and the replay of ``hbvpr map calibrate``."""

    sequence: int = _sequence()
    contrast: int | None = option(
        None, "local contrast normalisation over R places (0 = none)", type=int, metavar="R",
        default_text=f"{CONTRAST_WITH_SEQUENCE} with {{sequence}} > 1, else none")
    exclude_recent: int = option(
        50, "the newest N places this run added are never loop candidates (the places of a prior map always "
        "are)", metavar="N")
    threads: int = _threads()
    backend: str | None = None  # candidate search (maps.backends; None = exact whole rows); CLI: --backend
    params: object = None  # maps.backends.SearchParams of the candidate search (None: the backend's defaults)

    def check(self) -> "LoopRunConfig":
        """Return self; ConfigError naming the field for a bad ``sequence``, ``exclude_recent`` or ``contrast``."""
        check_int("sequence", self.sequence, 1)
        check_int("exclude_recent", self.exclude_recent, 0)
        check_contrast(self.sequence, self.contrast)
        return self

    @property
    def contrast_window(self) -> int | None:
        """Return the contrast window the run uses (``check_contrast``)."""
        return check_contrast(self.sequence, self.contrast)


@dataclass(frozen=True)
class MapBuildConfig:
    """``hbvpr map build``: the network, stored descriptors and index, and where the describing runs."""

    model: str = option("HB12-FN", "binary network or a .tflite/.hbvpr path")
    float_descriptors: bool = option(False, "also store the float32 descriptors (36,864 B/place)", flag="--float")
    index: str = option("exact", "search backend stored with the map (exact: no index)",
                        choices=backend_names)
    executor: str = option("local", "describe locally, or with Ray Data (pip install 'hbvpr[distributed]')",
                           choices=("local", "ray"))
    ray_address: str | None = option(None, "Ray cluster address", metavar="ADDR", default_text="start a local Ray")
    threads: int = _threads()


@dataclass(frozen=True)
class LoopConfig(LoopRunConfig):
    """``hbvpr loop``: a ``LoopRunConfig`` plus the decision threshold and the model of a new map."""

    threshold: float | None = option(None, "decision threshold", type=float, metavar="T",
                                     default_text="the map's calibrated one")
    model: str | None = option(None, "network for a new map; with --map: checked against the map's",
                               default_text=f"{MapBuildConfig.model} for a new map")


@dataclass(frozen=True)
class CalibrationConfig(LoopRunConfig):
    """``hbvpr map calibrate``: the run as ``hbvpr loop`` will make it, and the target ``precision``."""

    precision: float = option(1.0, "target precision of the chosen threshold", type=float)


@dataclass(frozen=True)
class MapQueryConfig:
    """``hbvpr map query``: places per frame and the sequence score."""

    k: int = option(5, "places per frame")
    sequence: int = _sequence()
    threads: int = _threads()

    def check(self) -> "MapQueryConfig":
        """Return self; ConfigError naming ``k`` or ``sequence`` unless it is an integer >= 1."""
        check_int("k", self.k, 1)
        check_int("sequence", self.sequence, 1)
        return self


_TRUTH = "ground truth"  # the mutually exclusive choice of one rule


@dataclass(frozen=True)
class TruthConfig:
    """The ground truth of a run, by one rule (``maps.truth.PlaceTruth``; its ``meters`` is ``gt_meters``)."""

    tolerance: int | None = option(None, "correct when frame numbers differ by <= N", type=int, metavar="N",
                                   exclusive=_TRUTH)
    gt_meters: float | None = option(
        None, "correct when positions (x, y metadata or a bag's --positions-topic) are within D metres",
        type=float, metavar="D", exclusive=_TRUTH)
    gt: Path | None = option(None, "a ground-truth file of frames x map places (the formats of evaluate --gt)",
                             type=Path, metavar="FILE", exclusive=_TRUTH)

    def check(self) -> "TruthConfig":
        """Return self; ConfigError naming ``tolerance`` or ``gt_meters`` for a negative (or non-finite) value."""
        if self.tolerance is not None:
            check_int("tolerance", self.tolerance, 0)
        if self.gt_meters is not None and not (math.isfinite(self.gt_meters) and self.gt_meters >= 0):
            raise ConfigError(f"gt_meters must be a distance >= 0, got {self.gt_meters}", "gt_meters")
        return self

    @property
    def given(self) -> bool:
        """Return True when some rule is set."""
        return self.tolerance is not None or self.gt_meters is not None or self.gt is not None
