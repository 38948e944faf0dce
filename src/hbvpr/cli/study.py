"""`hbvpr study`: the paper's Table II and Figs. 6-7 on this machine (complexity + benchmark + evaluate).

Example::

    hbvpr study --dataset nordland_sample --out report/ [--power-watts 6.4]
"""

from __future__ import annotations

import sys
from pathlib import Path

from .benchmark import int_list, name_list


def add_parser(sub):
    p = sub.add_parser(
        "study",
        help="efficiency study: Table II, EP vs time (Fig. 6), first layer vs rest (Fig. 7), PR curves",
        description="Run complexity, benchmark and evaluate for HB1/4/8/12/24/48-FN and FloppyNet "
        "(or --model) and write report.md, study.json, ep_vs_time.png, layer_time.png, pr_curves.png.",
    )
    p.add_argument("--dataset", default="nordland_sample", help="dataset to evaluate on (default nordland_sample)")
    p.add_argument("--out", type=Path, default=Path("report"), help="output folder (default report/)")
    p.add_argument("--model", action="append", type=name_list, default=None, metavar="NAME",
                   help="model names or .tflite/.hbvpr paths (default: the paper's seven); repeatable")
    p.add_argument("--threads", type=int_list, default=None, metavar="N[,N]",
                   help="benchmark thread counts (default: 1 and all usable cores)")
    p.add_argument("--power-watts", type=float, default=None, metavar="W",
                   help="power for E_i = P x T_i (e.g. a measured Raspberry Pi 4 figure); default: RAPL "
                        "when readable, else energy is reported as unavailable")
    p.add_argument("--repeats", type=int, default=30, help="timed calls per configuration (default 30)")
    p.add_argument("--warmup", type=int, default=5, help="warm-up calls (default 5)")
    p.add_argument("--min-seconds", type=float, default=1.0,
                   help="time each model/thread setting for at least this many seconds (default 1; see benchmark)")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from ..bench.study import run_study

    models = [m for group in args.model for m in group] if args.model else None
    result = run_study(
        dataset=args.dataset,
        out_dir=args.out,
        models=models,
        threads=args.threads,
        power_watts=args.power_watts,
        repeats=args.repeats,
        warmup=args.warmup,
        min_seconds=args.min_seconds,
        log=lambda line: print(line, file=sys.stderr, flush=True),
    )
    print((args.out / "report.md").read_text())
    print(f"wrote {args.out}/report.md, study.json, ep_vs_time.png, layer_time.png, pr_curves.png "
          f"in {result.elapsed_s:.1f} s")
    return 0
