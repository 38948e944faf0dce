"""The ``lce`` backend in a worker process: LCE under ``$HBVPR_LCE_PYTHON`` when this Python cannot import it.

LCE 0.16's wheels need numpy < 2; hbvpr's own environment may have numpy 2. Then ``HBVPR_LCE_PYTHON``
names a Python that has ``larq-compute-engine`` (``make lce-venv`` builds ``.venv-lce``; the Makefile
exports the variable), and each timed call is one request to a worker process running
:mod:`hbvpr.bench.runners.lce_worker` there: the worker brackets ``predict`` with
``time.perf_counter_ns`` and sends the time back, so the request's own round trip is not timed. The
parent's timing loop (:func:`hbvpr.bench.timing.time_interleaved`: warm-up, repeats, stopping rules,
interleaving) and statistics (:func:`hbvpr.bench.result.summarize`) are the in-process ones; the call
is ``self_timed`` (it returns its own duration in ms). The input is this process's ``engine_input(batch)``,
passed as a .npy file. Rows carry ``"lce_process": "subprocess"`` and the worker's Python and numpy.
"""

from __future__ import annotations

import json
import os
import select
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from ...errors import HbvprError
from .base import Runner, SkipBackend, engine_input

__all__ = ["LCE_PYTHON_ENV", "LceProcessRunner", "LceWorker", "WorkerError", "lce_python"]

LCE_PYTHON_ENV = "HBVPR_LCE_PYTHON"
WORKER_SCRIPT = Path(__file__).with_name("lce_worker.py")
LOAD_TIMEOUT_S = 120.0
CALL_TIMEOUT_S = 60.0


class WorkerError(HbvprError):
    """The LCE worker process failed, timed out, or answered with an error."""


def lce_python() -> str | None:
    """Return ``$HBVPR_LCE_PYTHON`` when set (may name a missing file: the runner says so), else None."""
    return os.environ.get(LCE_PYTHON_ENV) or None


class LceWorker:
    """One ``python lce_worker.py`` process; ``request(dict)`` returns its JSON answer (WorkerError if none)."""

    def __init__(self, python: str):
        if not Path(python).is_file():
            raise WorkerError(f"{LCE_PYTHON_ENV}={python} is not a file")
        self.python = python
        self._stderr = tempfile.TemporaryFile()
        self._proc = subprocess.Popen([python, str(WORKER_SCRIPT)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                      stderr=self._stderr, text=True, bufsize=1)

    def request(self, message: dict, timeout_s: float) -> dict:
        """Send one request and return the answer; WorkerError on an error answer, exit or timeout."""
        try:
            self._proc.stdin.write(json.dumps(message) + "\n")
            self._proc.stdin.flush()
        except (OSError, ValueError):  # broken pipe, or closed after a timeout
            raise WorkerError(f"the LCE worker ({self.python}) exited: {self._stderr_tail()}") from None
        ready, _, _ = select.select([self._proc.stdout], [], [], timeout_s)
        line = self._proc.stdout.readline() if ready else ""
        if not ready:
            self.close()
            raise WorkerError(f"the LCE worker ({self.python}) gave no answer in {timeout_s:.0f} s")
        if not line:
            raise WorkerError(f"the LCE worker ({self.python}) exited: {self._stderr_tail()}")
        answer = json.loads(line)
        if "error" in answer:
            raise WorkerError(f"the LCE worker ({self.python}): {answer['error']}")
        return answer

    def _stderr_tail(self) -> str:
        self._proc.poll()
        self._stderr.seek(0)
        text = self._stderr.read().decode(errors="replace").strip().splitlines()
        return " / ".join(text[-3:]) or f"exit status {self._proc.returncode}"

    def close(self) -> None:
        """End the worker (closing its input ends it; killed if it does not exit in 10 s)."""
        if self._proc.poll() is None:
            try:
                self._proc.stdin.close()
                self._proc.wait(timeout=10)
            except (OSError, subprocess.TimeoutExpired):
                self._proc.kill()
                self._proc.wait()
        self._stderr.close()


class LceProcessRunner(Runner):
    """LCE's interpreter with its fastest x86 options, in a worker process under ``$HBVPR_LCE_PYTHON``."""

    backend = "lce"
    self_timed = True

    def __init__(self, source: str, tflite: Path, python: str):
        super().__init__(source)
        self._tflite = tflite
        self._worker = LceWorker(python)
        try:
            hello = self._worker.request({"op": "hello"}, LOAD_TIMEOUT_S)
        except WorkerError:
            self._worker.close()
            raise
        self._worker_info = {"lce_python": python, "lce_numpy": hello["numpy"], "lce_version": hello["lce"]}
        self._tmp = tempfile.TemporaryDirectory(prefix="hbvpr-lce-")
        self._flags: dict[int, dict] = {}
        self.notes.append(f"lce {self.model}: Larq Compute Engine {hello['lce']} interpreter on {tflite}, "
                          f"in a worker process ({python}, numpy {hello['numpy']}); the worker times each call")

    def extra_fields(self, threads, batch):
        return {"lce_flags": dict(self._flags.get(threads, {})), "lce_process": "subprocess", **self._worker_info}

    def prepare(self, threads, batch):
        key = f"{threads}x{batch}"
        path = Path(self._tmp.name) / f"input_{key}.npy"
        np.save(path, engine_input(batch))
        try:
            answer = self._worker.request({"op": "load", "key": key, "model": str(self._tflite), "threads": threads,
                                           "input": str(path)}, LOAD_TIMEOUT_S)
        except WorkerError as exc:
            raise SkipBackend(f"lce {self.model}: {exc}") from None
        self._flags[threads] = answer["flags"]
        request = {"op": "call", "key": key}
        return lambda: float(self._worker.request(request, CALL_TIMEOUT_S)["ms"])

    def close(self):
        self._worker.close()
        self._tmp.cleanup()
