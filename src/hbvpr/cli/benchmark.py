"""`hbvpr benchmark`: latency, per-layer times, first-stage share, images/s, cold start, ratios in one run.

Example::

    hbvpr benchmark --method HB12-FN --method FloppyNet --threads 1,2 --batch 1,64 --json out.json

The options are generated from :class:`hbvpr.bench.config.BenchmarkConfig` (one place for the defaults).
"""

from __future__ import annotations

import sys

from pathlib import Path

from ..bench.config import BenchmarkConfig
from ..fileio import write_json
from ._options import add_config_parser, config_from_args, library_default, log_to_stderr


def add_parser(sub):
    p = add_config_parser(
        sub, "benchmark", BenchmarkConfig,
        help="time models: median/p90 latency, per-layer times, first-stage share, cold start",
        description="Benchmark BNN models on the hbvpr engine (plus the same architecture in PyTorch "
        "float32, and LCE when installed) and baseline describers, all in one run.",
    )
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="write the full result as JSON")
    p.add_argument("--map-search", type=_sizes, default=None, metavar="N[,N]",
                   help="instead: time map search (per backend, --map-backends) on maps of "
                        "N places (real descriptors padded with random codes); e.g. 10000,1000000")
    from ..bench.map_search import DEFAULT_BACKENDS, MAX_DEFAULT_BUILD_S

    p.add_argument("--map-backends", type=_names, default=None, metavar="NAME[,NAME]",
                   help=f"with --map-search: the search backends to time (default: {','.join(DEFAULT_BACKENDS)}, "
                        f"leaving out builds over {MAX_DEFAULT_BUILD_S / 60:g} minutes)")
    p.set_defaults(func=run)
    return p


def _sizes(text: str) -> list[int]:
    import argparse

    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated map sizes, got {text!r}") from None
    if not values or any(v < 1 for v in values):
        raise argparse.ArgumentTypeError(f"map sizes must be >= 1, got {text!r}")
    return values


def _names(text: str) -> list[str]:
    import argparse

    from ..maps.backends import BACKENDS

    names = [v.strip() for v in text.split(",") if v.strip()]
    unknown = [n for n in names if n not in BACKENDS]
    if not names or unknown:
        raise argparse.ArgumentTypeError(f"unknown map backend(s) {', '.join(unknown) or text!r} "
                                         f"(choose from {', '.join(BACKENDS)})")
    return names


def run_map_search(args) -> int:
    from ..bench.map_search import format_records, run_map_search as run_search
    from ..settings import split_list

    models = [str(m) for m in split_list(getattr(args, "models", None) or ())]
    given = {int(t) for t in (getattr(args, "threads", None) or ())}
    threads = sorted(given) if args.map_backends else sorted(set(library_default(run_search, "threads")) | given)
    model = {"model": models[0]} if models else {}  # else run_map_search's default model
    records = run_search(args.map_search, threads=threads, backends=args.map_backends, log=log_to_stderr, **model)
    print(format_records(records))
    if args.json is not None:
        write_json(args.json, {"map_search": records})
        print(f"\nwrote {args.json}")
    return 0


def run(args) -> int:
    if args.map_search:
        return run_map_search(args)
    from ..bench.benchmark import run_benchmark
    from ..bench.report import format_report
    from ..bench.result import json_safe

    result = run_benchmark(config=config_from_args(BenchmarkConfig, args), log=log_to_stderr)
    # on a terminal the rows were just shown live (stderr): one table per run, then the rest of the report
    live = sys.stdout.isatty() and sys.stderr.isatty()
    print(format_report(result, table=not live).lstrip("\n"))
    if args.json is not None:
        write_json(args.json, json_safe(result.to_json()), "--json file", parents=True)
        print(f"\nwrote {args.json}")
    return 0


