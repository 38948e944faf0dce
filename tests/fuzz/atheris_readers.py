"""Coverage-guided fuzzing of hbvpr's readers with atheris (``make fuzz``; not part of ``make test``).

``python tests/fuzz/atheris_readers.py TARGET [SECONDS]`` (TARGET: hbvpr, tflite, gt, image, checkpoint,
map, or all):
libFuzzer mutates the seeds of ``harness.seeds`` (for ``gt``, the first input byte picks the format),
every input (first byte: target, second: ground-truth format) runs through ``harness.run_case`` under the fuzz limits and a 2 GB address-space limit,
and anything but a valid result or a one-line ``HbvprError`` naming the file is a crash (libFuzzer
writes the input as ``crash-*``). After SECONDS it prints the number of cases, the seconds and cases/s.
"""

from __future__ import annotations

import os
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "src"))

os.environ["NUMBA_DISABLE_JIT"] = "1"  # plans only allocate buffers; binding them must not compile kernels

import atheris  # noqa: E402

try:  # imported before instrumentation: only hbvpr's readers are instrumented, not torch/numpy/cv2
    import torch  # noqa: E402,F401
except ImportError:
    pass
import cv2  # noqa: E402,F401
import numpy  # noqa: E402,F401

with atheris.instrument_imports():
    import harness  # noqa: E402
    import hbvpr.arrayio  # noqa: E402,F401
    import hbvpr.formats.hbvpr_file  # noqa: E402,F401
    import hbvpr.formats.tflite_read  # noqa: E402,F401
    import hbvpr.imageheader  # noqa: E402,F401
    import hbvpr.maps.store  # noqa: E402,F401
    import hbvpr.train.checkpoint  # noqa: E402,F401
    import hbvpr.vpr.groundtruth  # noqa: E402,F401
    import hbvpr.vpr.images  # noqa: E402,F401

_GT_SUFFIXES = (".npy", ".npz", ".csv")


def main() -> None:
    target = sys.argv[1] if len(sys.argv) > 1 else "all"
    seconds = int(sys.argv[2]) if len(sys.argv) > 2 else 60
    targets = harness.TARGETS if target == "all" else (target,)
    if any(t not in harness.TARGETS for t in targets):
        raise SystemExit(f"unknown target {target!r}; choose from {', '.join(harness.TARGETS)} or all")
    resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30))
    from hbvpr import limits

    limits.set_limits(**harness.FUZZ_LIMITS)
    work = Path(tempfile.mkdtemp(prefix="hbvpr-atheris-"))
    corpus = work / "corpus"
    corpus.mkdir()
    for t in targets:
        for seed in harness.seeds(t, work / "seeds" / t):
            fmt = _GT_SUFFIXES.index(seed.suffix) if seed.suffix in _GT_SUFFIXES else 0
            (corpus / f"{t}-{seed.name}").write_bytes(bytes([targets.index(t), fmt]) + seed.read_bytes())
    count = [0]
    start = time.perf_counter()

    def one_input(data: bytes) -> None:
        if len(data) < 3:
            return
        t = targets[data[0] % len(targets)]
        suffix = {"hbvpr": ".hbvpr", "tflite": ".tflite", "image": ".img", "checkpoint": ".pt", "map": ".hbmap"}.get(t) \
            or _GT_SUFFIXES[data[1] % 3]
        path = work / f"case{suffix}"
        path.write_bytes(data[2:])
        count[0] += 1
        harness.run_case(t, path)
        if time.perf_counter() - start > seconds:  # libFuzzer's own exit skips Python's atexit
            report()
            os._exit(0)

    def report() -> None:
        elapsed = time.perf_counter() - start
        print(f"hbvpr fuzz: targets {', '.join(targets)}: {count[0]} cases in {elapsed:.1f} s = "
              f"{count[0] / max(elapsed, 1e-9):.1f} cases/s, no crash", flush=True)

    atheris.Setup([sys.argv[0], f"-max_total_time={seconds + 60}", "-rss_limit_mb=2048", "-timeout=20",
                   str(corpus)], one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
