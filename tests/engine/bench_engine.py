"""Timing script (not a test): per-model median forward times of the engine.

Run: ``python tests/engine/bench_engine.py [--repeat 30] [--models HB12-FN,FloppyNet] [--batch64]
[--profile] [--fuse-stages]`` (with HBVPR_MODELS set).
Prints batch-1 1-thread medians with the per-step profile, and with ``--batch64`` batch-64 times
for 1 and 2 threads.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

import hbvpr

MODELS = ["HB1-FN", "HB4-FN", "HB8-FN", "HB12-FN", "HB24-FN", "HB48-FN", "FloppyNet"]


def median_ms(model, x, repeat: int):
    """Return (median ms, per-step median ms dict, min ms) of model.forward(x) after 3 warm-ups."""
    for _ in range(3):
        model.forward(x)
    times, steps = [], {}
    for _ in range(repeat):
        t0 = time.perf_counter()
        model.forward(x)
        times.append((time.perf_counter() - t0) * 1e3)
        for t in model.layer_times():
            steps.setdefault((t["name"], t["stage"]), []).append(t["ms"])
    return statistics.median(times), {k: statistics.median(v) for k, v in steps.items()}, min(times)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeat", type=int, default=30)
    parser.add_argument("--models", default=",".join(MODELS))
    parser.add_argument("--batch64", action="store_true")
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("--fuse-stages", action="store_true", help="let fusion cross the first/rest boundary")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    x1 = rng.random((1, 227, 227, 3), dtype=np.float32)
    x64 = rng.random((64, 227, 227, 3), dtype=np.float32)
    for name in args.models.split(","):
        model = hbvpr.load_model(name, threads=1, fuse_stages=args.fuse_stages)
        ms, steps, best = median_ms(model, x1, args.repeat)
        line = f"{name:10s} b1 t1 median {ms:7.3f} ms (min {best:7.3f})"
        if args.batch64:
            t1, _, _ = median_ms(model, x64, max(3, args.repeat // 10))
            model.threads = 2
            t2, _, _ = median_ms(model, x64, max(3, args.repeat // 10))
            line += f" | b64 t1 {t1:8.1f} ms  t2 {t2:8.1f} ms  speedup {t1 / t2:4.2f}x"
        print(line, flush=True)
        if args.profile:
            for (step, stage), v in steps.items():
                print(f"    {stage:5s} {v:7.3f} ms  {step}")


if __name__ == "__main__":
    main()
