"""The ``engine`` backend: ``hbvpr.load_model(source, threads)``, ``forward`` of a seeded input."""

from __future__ import annotations

from .base import Runner, engine_input

__all__ = ["EngineRunner"]


class EngineRunner(Runner):
    """The hbvpr engine (numpy + numba)."""

    backend = "engine"

    def __init__(self, source: str):
        super().__init__(source)
        from ...formats import load_model

        self._load = load_model
        self._models: dict[int, object] = {}
        self._current = None
        self._load_model(1)

    def _load_model(self, threads: int):
        if threads not in self._models:
            self._models[threads] = self._load(self.source, threads=threads)
        return self._models[threads]

    def setting_round(self, threads, batch):
        # one EngineModel per thread count. Batches of at least T images run on Python threads (idle
        # between calls); smaller ones use numba's OpenMP pool, whose workers spin-wait after each
        # call, so those settings get a round of their own
        return "openmp" if threads > 1 and batch < threads else "plain"

    def prepare(self, threads, batch):
        model = self._load_model(threads)
        self._current = model
        x = engine_input(batch)
        return lambda: model.forward(x)

    def layer_times(self):
        return self._current.layer_times() if self._current is not None else None

    def layer_times_for(self, threads, batch):
        return self._load_model(threads).layer_times

    def roofline(self, per_layer_ms, batch):
        from ...engine.roofline import ceilings, roofline_rows, step_macs

        if not per_layer_ms:
            return None
        return roofline_rows(step_macs(self._load_model(1)), per_layer_ms, ceilings(), batch)

    def close(self):
        self._models.clear()
        self._current = None
