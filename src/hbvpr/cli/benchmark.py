"""`hbvpr benchmark`: latency, per-layer times, first-stage share, images/s, cold start, ratios in one run.

Example::

    hbvpr benchmark --model HB12-FN --model FloppyNet --threads 1,2 --batch 1,64 --json out.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..errors import HbvprError


def int_list(text: str) -> list[int]:
    """Parse "1,2,4" into [1, 2, 4] (argparse type)."""
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values or any(v < 1 for v in values):
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def name_list(text: str) -> list[str]:
    """Parse "a,b" into ["a", "b"] (argparse type)."""
    return [v.strip() for v in text.split(",") if v.strip()]


def add_parser(sub):
    p = sub.add_parser(
        "benchmark",
        help="time models: median/p90 latency, per-layer times, first-stage share, cold start",
        description="Benchmark BNN models on the hbvpr engine (plus the same architecture in PyTorch "
        "float32, and LCE when installed) and baseline describers, all in one run.",
    )
    p.add_argument("--model", action="append", type=name_list, required=True, metavar="NAME",
                   help="model name (HB12-FN, FloppyNet, HOG, CoHOG, VGG16, AlexNet, CALC) or a "
                        ".tflite/.hbvpr path; repeat or comma-separate")
    p.add_argument("--threads", type=int_list, default=[1], metavar="N[,N]", help="thread counts (default 1)")
    p.add_argument("--batch", type=int_list, default=[1], metavar="N[,N]", help="batch sizes (default 1)")
    p.add_argument("--backend", type=name_list, default=None, metavar="B[,B]",
                   help="BNN backends: engine,torch_fp32,lce (default all; lce skipped when not installed)")
    p.add_argument("--repeats", type=int, default=50,
                   help="timed calls per configuration (default 50; --max-seconds caps slow ones)")
    p.add_argument("--warmup", type=int, default=3, help="untimed warm-up calls (default 3)")
    p.add_argument("--max-seconds", type=float, default=2.0,
                   help="stop a configuration's timed loop after this many seconds (min 3 calls; default 2)")
    p.add_argument("--min-seconds", type=float, default=2.0,
                   help="keep timing a fast configuration until its calls took this many seconds, so its "
                        "samples span more than one burst of load on a shared machine (default 2; capped by --max-seconds)")
    p.add_argument("--map-size", type=int, default=100,
                   help="map size for CoHOG's per-query matching time (default 100)")
    p.add_argument("--no-cold-start", action="store_true",
                   help="skip the fresh-process cold-start measurement")
    p.add_argument("--power-watts", type=float, default=None, metavar="W",
                   help="power figure for E_i = P x T_i when RAPL is not readable (never guessed)")
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="write the full result as JSON")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from ..bench.timing import DEFAULT_BACKENDS, format_report, json_safe, run_benchmark

    models = [m for group in args.model for m in group]
    if args.map_size < 1:
        raise HbvprError(f"--map-size must be >= 1, got {args.map_size}")
    result = run_benchmark(
        models,
        threads=args.threads,
        batches=args.batch,
        backends=args.backend or list(DEFAULT_BACKENDS),
        repeats=args.repeats,
        warmup=args.warmup,
        max_seconds=args.max_seconds,
        min_seconds=args.min_seconds,
        cold_start=not args.no_cold_start,
        power_watts=args.power_watts,
        map_size=args.map_size,
        log=lambda line: print(line, file=sys.stderr, flush=True),
    )
    print(format_report(result))
    if args.json is not None:
        write_json(args.json, json_safe(result.to_json()))
        print(f"\nwrote {args.json}")
    return 0


def write_json(path: Path, data: dict) -> None:
    """Write ``data`` as indented JSON to ``path`` (parent folders created), HbvprError on failure."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")
    except (OSError, ValueError) as exc:
        raise HbvprError(f"cannot write --json {path}: {exc}") from None
