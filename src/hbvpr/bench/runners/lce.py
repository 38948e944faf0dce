"""The ``lce`` backend: Larq Compute Engine's Python interpreter (its fastest x86 options), when installed."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...catalog import find_model_file
from .base import Runner, SkipBackend, engine_input
from .lce_worker import LCE_FAST_FLAGS, import_lce_interpreter, make_interpreter

__all__ = ["LCE_FAST_FLAGS", "LceRunner", "import_lce_interpreter", "resolve_tflite"]


def resolve_tflite(source: str) -> Path | None:
    """Return the file ``catalog.find_model_file`` finds for a path or name if it is a .tflite, else None."""
    path = find_model_file(source)
    return path if path is not None and path.suffix.lower() == ".tflite" else None


class LceRunner(Runner):
    """Larq Compute Engine's Python interpreter, with its fastest x86 options (``LCE_FAST_FLAGS``)."""

    backend = "lce"

    def __init__(self, source: str, tflite: Path):
        super().__init__(source)
        self._interpreter_cls = import_lce_interpreter()
        self.notes.append(f"lce {self.model}: Larq Compute Engine interpreter on {tflite}")
        self._flatbuffer = tflite.read_bytes()
        self._interpreters: dict[int, object] = {}
        self._flags: dict[int, dict] = {}

    def _make(self, threads: int):
        """Create an interpreter with LCE's fastest x86 options (``make_interpreter``)."""
        try:
            interpreter, self._flags[threads] = make_interpreter(self._interpreter_cls, self._flatbuffer, threads)
        except TypeError:
            raise SkipBackend(f"lce {self.model}: cannot construct LCE's Interpreter") from None
        return interpreter

    def extra_fields(self, threads, batch):
        return {"lce_flags": dict(self._flags.get(threads, {})), "lce_process": "in-process"}

    def prepare(self, threads, batch):
        if threads not in self._interpreters:
            self._interpreters[threads] = self._make(threads)
        interpreter = self._interpreters[threads]
        x = engine_input(batch)
        try:
            interpreter.predict(x[:1])
        except (RuntimeError, ValueError, TypeError) as exc:
            raise SkipBackend(
                f"lce {self.model}: LCE's interpreter failed on a float32 [1, 227, 227, 3] input ({str(exc).strip()}); "
                f"LCE's wheels may be built for numpy 1.x (numpy {np.__version__} is installed)"
            ) from None
        return lambda: interpreter.predict(x)

    def close(self):
        self._interpreters.clear()
