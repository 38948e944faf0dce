"""``BenchmarkConfig`` (``hbvpr benchmark``) and ``StudyConfig`` (``hbvpr study``): settings declared once.

The CLI options (flags, help, defaults) are generated from these fields (``{field}`` in a help text names
another setting); ``run_benchmark(models, **fields)`` / ``run_study(dataset, out_dir, **fields)`` build
one of these from their keywords; errors about a setting name its field (the CLI shows the flag).
``run_study`` times its models with the ``BenchmarkConfig`` of :meth:`StudyConfig.benchmark_config`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from ..settings import int_list, name_list, option, split_list
from ..vpr.describers.registry import methods_help

__all__ = ["BACKENDS", "BenchmarkConfig", "StudyConfig", "check_positive_ints"]

BACKENDS = ("engine", "torch_fp32", "lce")
_MODEL_HELP = f"method: {methods_help()}"


@dataclass(frozen=True)
class BenchmarkConfig:
    """What to time (models x backends x threads x batches) and how (repeats, time budgets, energy)."""

    models: Any = option((), f"{_MODEL_HELP}; repeat or comma-separate", flag="--method", aliases=("--model",),
                         short="-m", action="append", metavar="NAME")
    threads: tuple[int, ...] = option((1,), "thread counts", type=int_list, metavar="N[,N]")
    batches: tuple[int, ...] = option((1,), "batch sizes", flag="--batch", type=int_list, metavar="N[,N]")
    backends: tuple[str, ...] = option(BACKENDS, "BNN backends: engine,torch_fp32,lce (lce: in-process, "
                                       "else under $HBVPR_LCE_PYTHON, else skipped)", flag="--backend",
                                       type=name_list, metavar="B[,B]", default_text="all")
    repeats: int = option(50, "timed calls per configuration ({max_seconds} caps slow ones)")
    warmup: int = option(3, "untimed warm-up calls")
    max_seconds: float = option(2.0, "stop a configuration's timed loop after this many seconds (min 3 calls)")
    min_seconds: float = option(2.0, "keep timing a fast configuration until its calls took this many seconds, "
                                "so its samples span more than one burst of load on a shared machine "
                                "(capped by {max_seconds})")
    map_size: int = option(100, "map size for CoHOG's per-query matching time")
    cold_start: bool = option(True, "skip the fresh-process cold-start measurement", flag="--no-cold-start",
                              negate=True)
    power_watts: float | None = option(None, "power figure for E_i = P x T_i when RAPL is not readable (never "
                                       "guessed)", type=float, metavar="W")

    def model_list(self) -> list[str]:
        """Return the models as a flat list (comma-separated entries split)."""
        return [str(m) for m in split_list(self.models)]

    def check(self) -> None:
        """Raise ConfigError for a setting out of range (naming its field)."""
        if not self.model_list():
            raise ConfigError("models is empty: the benchmark needs at least one model", "models")
        check_positive_ints(self.threads, "threads")
        check_positive_ints(self.batches, "batches")
        unknown = [b for b in self.backends if b not in BACKENDS]
        if unknown:
            raise ConfigError(f"unknown backends {', '.join(unknown)} (choose from {', '.join(BACKENDS)})",
                              "backends")
        if not self.max_seconds > 0:
            raise ConfigError(f"max_seconds must be > 0, got {self.max_seconds}", "max_seconds")
        if not self.min_seconds >= 0:
            raise ConfigError(f"min_seconds must be >= 0, got {self.min_seconds}", "min_seconds")
        check_repeats(self.repeats, self.warmup)
        if self.map_size < 1:
            raise ConfigError(f"map_size must be >= 1, got {self.map_size}", "map_size")
        check_power_watts(self.power_watts)


def check_positive_ints(values, name: str) -> list[int]:
    """Return sorted distinct ints of ``values``, or raise ConfigError naming field ``name``."""
    try:
        ints = [int(v) for v in split_list(values)]
    except (TypeError, ValueError):
        raise ConfigError(f"{name} needs positive integers, got {values!r}", name) from None
    if not ints or any(v < 1 for v in ints):
        raise ConfigError(f"{name} needs positive integers, got {ints}", name)
    return sorted(set(ints))


def check_repeats(repeats: int, warmup: int) -> None:
    """Raise ConfigError unless ``repeats >= 1`` and ``warmup >= 0``."""
    if repeats < 1 or warmup < 0:
        raise ConfigError(f"repeats must be >= 1 and warmup >= 0, got {repeats} and {warmup}", "repeats", "warmup")


def check_power_watts(power_watts) -> None:
    """Raise ConfigError unless ``power_watts`` is None or a positive finite number of watts."""
    if power_watts is None:
        return
    try:
        value = float(power_watts)
    except (TypeError, ValueError):
        value = math.nan
    if isinstance(power_watts, bool) or not math.isfinite(value) or value <= 0:
        raise ConfigError(f"power_watts must be a positive finite number of watts, got {power_watts!r}",
                          "power_watts")


@dataclass(frozen=True)
class StudyConfig:
    """The efficiency study: dataset, output folder, models, and the benchmark's thread counts and budgets."""

    dataset: str = option("nordland_sample", "dataset to evaluate on")
    out_dir: Path = option(Path("report"), "output folder", flag="--out", type=Path, metavar="DIR")
    models: Any = option((), f"{_MODEL_HELP}; repeatable", flag="--method", aliases=("--model",), short="-m",
                         action="append", metavar="NAME",
                         default_text="the paper's seven")
    threads: tuple[int, ...] = option((), "benchmark thread counts", type=int_list, metavar="N[,N]",
                                      default_text="1 and all usable cores")
    power_watts: float | None = option(None, "power for E_i = P x T_i (e.g. a measured Raspberry Pi 4 figure); "
                                       "default: RAPL when readable, else energy is reported as unavailable",
                                       type=float, metavar="W")
    repeats: int = option(30, "timed calls per configuration")
    warmup: int = option(5, "warm-up calls")
    max_seconds: float = option(1.5, "stop a model/thread setting's timed loop after this many seconds")
    min_seconds: float = option(1.0, "time each model/thread setting for at least this many seconds "
                                "(see benchmark)")

    def benchmark_config(self, models: list[str], threads: list[int]) -> BenchmarkConfig:
        """Return the study's benchmark: the engine at batch 1 on ``threads``, no cold start."""
        return BenchmarkConfig(models=tuple(models), threads=tuple(threads), batches=(1,), backends=("engine",),
                               repeats=self.repeats, warmup=self.warmup, max_seconds=self.max_seconds,
                               min_seconds=self.min_seconds, cold_start=False, power_watts=self.power_watts)
