"""`hbvpr study`: the paper's Table II and Figs. 6-7 on this machine (complexity + benchmark + evaluate).

Example::

    hbvpr study --dataset nordland_sample --out report/ [--power-watts 6.4]

The options are generated from :class:`hbvpr.bench.config.StudyConfig` (one place for the defaults).
"""

from __future__ import annotations

from ..bench.config import StudyConfig
from ._options import add_config_parser, config_from_args, log_to_stderr


def add_parser(sub):
    p = add_config_parser(
        sub, "study", StudyConfig,
        help="efficiency study: Table II, EP vs time (Fig. 6), first layer vs rest (Fig. 7), PR curves",
        description="Run complexity, benchmark and evaluate for HB1/4/8/12/24/48-FN and FloppyNet "
        "(or --method) and write report.md, study.json, ep_vs_time.png, layer_time.png, pr_curves.png.",
    )
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from ..bench.study import run_study

    config = config_from_args(StudyConfig, args)
    result = run_study(config=config, log=log_to_stderr)
    out = config.out_dir
    print((out / "report.md").read_text())
    print(f"wrote {out}/report.md, study.json, ep_vs_time.png, layer_time.png, pr_curves.png "
          f"in {result.elapsed_s:.1f} s")
    return 0
