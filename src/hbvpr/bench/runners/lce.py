"""The ``lce`` backend: Larq Compute Engine's Python interpreter (its fastest x86 options), when installed."""

from __future__ import annotations

import importlib
import importlib.util
from pathlib import Path

import numpy as np

from ...catalog import find_model_file
from .base import Runner, SkipBackend, engine_input

__all__ = ["LCE_FAST_FLAGS", "LceRunner", "import_lce_interpreter", "resolve_tflite"]


def resolve_tflite(source: str) -> Path | None:
    """Return the file ``catalog.find_model_file`` finds for a path or name if it is a .tflite, else None."""
    path = find_model_file(source)
    return path if path is not None and path.suffix.lower() == ".tflite" else None


def import_lce_interpreter():
    """Return LCE's ``Interpreter`` class, without TensorFlow when possible; raise ImportError if absent.

    ``larq_compute_engine/__init__.py`` imports its converter, which imports TensorFlow; the
    interpreter itself needs only its compiled extension. When the normal import fails for that
    reason, the package is registered without running its ``__init__`` and the interpreter module
    is imported from it.
    """
    import sys

    try:
        from larq_compute_engine.tflite.python.interpreter import Interpreter

        return Interpreter
    except ImportError:
        spec = importlib.util.find_spec("larq_compute_engine")
        if spec is None or not spec.submodule_search_locations:
            raise
    for name in [m for m in sys.modules if m == "larq_compute_engine" or m.startswith("larq_compute_engine.")]:
        del sys.modules[name]
    package = importlib.util.module_from_spec(spec)  # not executed: no TensorFlow import
    sys.modules["larq_compute_engine"] = package
    try:
        module = importlib.import_module("larq_compute_engine.tflite.python.interpreter")
    except ImportError:
        del sys.modules["larq_compute_engine"]
        raise
    return module.Interpreter


LCE_FAST_FLAGS = {"use_indirect_bgemm": True, "use_xnnpack": True}
"""LCE interpreter options that are fastest on x86 (its default binary kernels there are reference ones)."""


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
        """Create an interpreter with LCE's fastest x86 options, falling back for older LCE versions."""
        attempts = [({"num_threads": threads, **LCE_FAST_FLAGS}, dict(LCE_FAST_FLAGS)),
                    ({"num_threads": threads}, {}), ({}, {})]
        for kwargs, flags in attempts:
            try:
                interpreter = self._interpreter_cls(self._flatbuffer, **kwargs)
            except TypeError:
                continue
            self._flags[threads] = {**flags, "num_threads": kwargs.get("num_threads")}
            return interpreter
        raise SkipBackend(f"lce {self.model}: cannot construct LCE's Interpreter")

    def extra_fields(self, threads, batch):
        return {"lce_flags": dict(self._flags.get(threads, {}))}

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
