"""LCE's interpreter, constructed with its fastest x86 options; also a worker process that times its calls.

This module needs only the standard library, numpy and ``larq_compute_engine`` (no hbvpr import, no
relative import), so it runs as a script under another Python: LCE 0.16's wheels need numpy < 2, and
``hbvpr benchmark`` runs LCE in ``python lce_worker.py`` under ``$HBVPR_LCE_PYTHON`` when the
benchmark's own Python cannot import it (:mod:`hbvpr.bench.runners.lce_process`). In-process, the
``lce`` runner (:mod:`hbvpr.bench.runners.lce`) imports ``import_lce_interpreter`` and ``make_interpreter``
from here, so both ways build the interpreter the same way.

Worker protocol: one JSON object per line on stdin, one JSON reply per line on the original stdout (the
worker moves anything LCE prints to stderr):

- ``{"op": "hello"}`` -> ``{"numpy": version, "lce": version}``;
- ``{"op": "load", "key": k, "model": tflite_path, "threads": t, "input": npy_path}`` -> ``{"flags": {...}}``
  after one untimed check call on the input's first image;
- ``{"op": "call", "key": k}`` -> ``{"ms": t}``: one ``predict`` of the whole input, bracketed by
  ``time.perf_counter_ns`` as the in-process timing loop brackets its calls (``hbvpr.bench.timing``);
- any failure -> ``{"error": message}``. End of input ends the worker.
The garbage collector is off in the worker (collected after each load), as the timing loop pauses it.
"""

import gc
import importlib
import importlib.util
import json
import os
import sys
import time

import numpy as np

LCE_FAST_FLAGS = {"use_indirect_bgemm": True, "use_xnnpack": True}
"""LCE interpreter options that are fastest on x86 (its default binary kernels there are reference ones)."""


def import_lce_interpreter():
    """Return LCE's ``Interpreter`` class, without TensorFlow when possible; raise ImportError if absent.

    ``larq_compute_engine/__init__.py`` imports its converter, which imports TensorFlow; the
    interpreter itself needs only its compiled extension. When the normal import fails for that
    reason, the package is registered without running its ``__init__`` and the interpreter module
    is imported from it.
    """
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


def make_interpreter(interpreter_cls, flatbuffer: bytes, threads: int):
    """Return (interpreter, flags used): LCE's fastest x86 options, falling back for older LCE versions.

    Raises TypeError when no signature fits.
    """
    attempts = [({"num_threads": threads, **LCE_FAST_FLAGS}, dict(LCE_FAST_FLAGS)),
                ({"num_threads": threads}, {}), ({}, {})]
    for kwargs, flags in attempts:
        try:
            interpreter = interpreter_cls(flatbuffer, **kwargs)
        except TypeError:
            continue
        return interpreter, {**flags, "num_threads": kwargs.get("num_threads")}
    raise TypeError("no known signature of LCE's Interpreter fits")


def _lce_version() -> str:
    try:
        from importlib.metadata import version

        return version("larq-compute-engine")
    except Exception:  # noqa: BLE001 - metadata missing (e.g. a source tree): report unknown
        return "unknown"


class _Worker:
    """The worker's state: the interpreter class, interpreters per (model, threads), per key one and its input."""

    def __init__(self):
        self.cls = None
        self.interpreters = {}
        self.loaded = {}

    def handle(self, request: dict) -> dict:
        """Answer one request (see the module docstring)."""
        op = request.get("op")
        if op == "hello":
            self.cls = self.cls or import_lce_interpreter()
            return {"numpy": np.__version__, "lce": _lce_version()}
        if op == "load":  # one interpreter per model and thread count, as the in-process runner keeps
            self.cls = self.cls or import_lce_interpreter()
            made = (request["model"], int(request["threads"]))
            if made not in self.interpreters:
                with open(request["model"], "rb") as f:
                    self.interpreters[made] = make_interpreter(self.cls, f.read(), made[1])
            interpreter, flags = self.interpreters[made]
            x = np.load(request["input"])
            interpreter.predict(x[:1])
            self.loaded[request["key"]] = (interpreter, x)
            gc.collect()
            return {"flags": flags}
        if op == "call":
            interpreter, x = self.loaded[request["key"]]
            t0 = time.perf_counter_ns()
            interpreter.predict(x)
            t1 = time.perf_counter_ns()
            return {"ms": (t1 - t0) / 1e6}
        return {"error": f"unknown request {op!r}"}


def serve(requests, reply) -> None:
    """Answer each JSON line of ``requests`` with ``reply(json_line)`` until the input ends."""
    worker = _Worker()
    gc.disable()
    for line in requests:
        if not line.strip():
            continue
        try:
            answer = worker.handle(json.loads(line))
        except Exception as exc:  # noqa: BLE001 - every failure goes back to the parent as a message
            answer = {"error": f"{type(exc).__name__}: {str(exc).strip()}"}
        reply(json.dumps(answer) + "\n")


def main() -> None:
    """Run the worker on stdin/stdout, LCE's own prints moved to stderr."""
    out = os.fdopen(os.dup(sys.stdout.fileno()), "w", buffering=1)
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())

    def reply(text: str) -> None:
        out.write(text)
        out.flush()

    serve(sys.stdin, reply)


if __name__ == "__main__":
    main()
