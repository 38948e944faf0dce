"""The runner interface: one model on one backend; ``prepare(threads, batch)`` returns the call to time."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from ...catalog import MODEL_SUFFIXES

__all__ = ["INPUT_HW", "RANDOM_WEIGHTS", "SEED", "Runner", "SkipBackend", "engine_input", "model_label"]

INPUT_HW = (227, 227)
SEED = 0
RANDOM_WEIGHTS = "random (latency does not depend on weight values)"


def model_label(source: str) -> str:
    """Return the display name of a model source: registered names as-is, file paths by stem."""
    path = Path(source)
    if path.suffix.lower() in MODEL_SUFFIXES:
        return path.stem
    return source


def engine_input(batch: int) -> np.ndarray:
    """Return a seeded float32 [batch, 227, 227, 3] input, uniform in [0, 1)."""
    rng = np.random.default_rng(SEED)
    return rng.random((batch, *INPUT_HW, 3), dtype=np.float32)


class SkipBackend(Exception):
    """Raised by ``Runner.prepare`` when this backend cannot run here; the benchmark notes it and goes on."""


class Runner:
    """One model on one backend. ``prepare(threads, batch)`` returns the call to time."""

    backend = "?"
    type = "BNN"
    weights = "pretrained"
    self_timed = False
    """True when the prepared call returns its own duration in ms (measured in a worker process)."""

    def __init__(self, source: str):
        self.source = source
        self.model = model_label(source)
        self.notes: list[str] = []

    @property
    def runtime(self) -> str:
        """Thread runtime this runner uses; only runners with the same runtime are timed interleaved.

        Different OpenMP runtimes (numba's, torch's, LCE's) spin-wait after parallel regions and slow
        each other down several-fold when their calls alternate, so they are timed one after another.
        """
        return self.backend

    def prepare(self, threads: int, batch: int) -> Callable[[], object]:
        """Return a zero-argument callable that runs one timed call with these settings."""
        raise NotImplementedError

    def setting_round(self, threads: int, batch: int) -> str | None:
        """Name the round-robin this setting may share with other settings of the runtime, or None.

        Settings with the same name are timed interleaved (each owns its model and threads, so their
        calls do not disturb each other); None times the setting on its own, as runtimes whose thread
        pool is process-wide (torch, LCE) need.
        """
        return None

    def layer_times(self) -> list[dict] | None:
        """Return [{name, kind, stage, ms}] of the last call, or None when not available."""
        return None

    def layer_times_for(self, threads: int, batch: int) -> Callable[[], list[dict] | None]:
        """Return the layer-times reader of the call ``prepare(threads, batch)`` returned."""
        return self.layer_times

    def roofline(self, per_layer_ms: list[dict], batch: int) -> list[dict] | None:
        """Return the per-step roofline rows of a setting from its per-layer medians, or None (no MAC counts)."""
        return None

    def extra_fields(self, threads: int, batch: int) -> dict:
        """Return additional result-row fields (e.g. matching time); measured here if needed."""
        return {}

    def close(self) -> None:
        """Release models and buffers."""
