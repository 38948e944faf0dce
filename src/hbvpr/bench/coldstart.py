"""Cold start of the engine: import + load + first call, measured in a fresh Python process.

Two child processes run ``python -c CHILD <source>``: the first primes numba's on-disk cache
(``NUMBA_CACHE_DIR``; it may compile), the second is the measurement, so ``cold_start_s`` is the
cost a user pays on every later process start with a warm cache. The child times itself with
``time.perf_counter`` (``import_s``: ``import hbvpr`` + ``hbvpr.engine``; ``load_s``: ``load_model``;
``first_call_s``: the first ``forward`` of one 227x227 image); ``process_s`` is the parent's wall
time for the whole child, interpreter start-up included.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
import numpy as np
import hbvpr
import hbvpr.engine
from hbvpr.formats import load_model
t1 = time.perf_counter()
model = load_model(sys.argv[1], threads=1)
t2 = time.perf_counter()
x = np.random.default_rng(0).random((1, 227, 227, 3), dtype=np.float32)
model.forward(x)
t3 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "load_s": t2 - t1, "first_call_s": t3 - t2,
                  "cold_start_s": t3 - t0, "torch_imported": "torch" in sys.modules}))
"""


def _run_child(source: str, timeout_s: float) -> tuple[dict, float]:
    start = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, source],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        env=dict(os.environ),
    )
    process_s = time.perf_counter() - start
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        raise RuntimeError(f"child exited with status {proc.returncode}: {tail[0]}")
    return json.loads(proc.stdout.strip().splitlines()[-1]), process_s


def measure_cold_start(source: str, timeout_s: float = 300.0) -> dict:
    """Return {cold_start_s, import_s, load_s, first_call_s, process_s, priming_process_s, numba_cache, ...}.

    On failure (child error or timeout) the timing keys are None and ``error`` says why: a cold-start
    problem is reported, it never aborts the benchmark.
    """
    info = {
        "source": source,
        "numba_cache": "warm (a priming process ran first)",
        "numba_cache_dir": os.environ.get("NUMBA_CACHE_DIR"),
    }
    try:
        _, priming_s = _run_child(source, timeout_s)
        timings, process_s = _run_child(source, timeout_s)
    except (RuntimeError, subprocess.TimeoutExpired, ValueError, OSError) as exc:
        info.update(
            cold_start_s=None, import_s=None, load_s=None, first_call_s=None, process_s=None,
            error=f"{exc.__class__.__name__}: {exc}",
        )
        return info
    info.update(timings)
    info["process_s"] = process_s
    info["priming_process_s"] = priming_s
    return info
