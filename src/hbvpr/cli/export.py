"""`hbvpr export`: write a checkpoint (or a .tflite/.hbvpr model) as an engine ``.hbvpr`` or an LCE ``.tflite``."""

from __future__ import annotations


def add_parser(sub):
    p = sub.add_parser("export", help="export a trained checkpoint to .hbvpr (engine) or .tflite (LCE)",
                       description="Write a training checkpoint (or a .tflite / .hbvpr model) as an "
                                   "engine .hbvpr file or an LCE .tflite flatbuffer.")
    p.add_argument("source", metavar="CHECKPOINT",
                   help="training checkpoint (.pt), or a .tflite / .hbvpr model to convert")
    p.add_argument("--format", dest="fmt", choices=["engine", "tflite"],
                   help="output format (default: from the -o suffix, .hbvpr or .tflite)")
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="file to write")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from ..train.export import export_model

    path = export_model(args.source, args.output, args.fmt)
    print(f"wrote {path}")
    return 0
