"""`hbvpr export`: write a checkpoint (or a .tflite/.hbvpr model) as an engine ``.hbvpr`` or an LCE ``.tflite``.

The options are generated from :class:`hbvpr.train.config.ExportConfig` (``hbvpr.cli._options``).
"""

from __future__ import annotations

from ._options import add_config_options, config_from_args


def add_parser(sub):
    from ..train.config import ExportConfig

    p = sub.add_parser("export", help="export a trained checkpoint to .hbvpr (engine) or .tflite (LCE)",
                       description="Write a training checkpoint (or a .tflite / .hbvpr model) as an "
                                   "engine .hbvpr file or an LCE .tflite flatbuffer.")
    add_config_options(p, ExportConfig)
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from ..train.config import ExportConfig
    from ..train.export import run_export

    path = run_export(config_from_args(ExportConfig, args))
    print(f"wrote {path}")
    return 0
