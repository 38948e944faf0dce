"""`hbvpr complexity [MODEL ...] [--json FILE] [--head]`: per-layer params and MACs, 32-bit vs 1-bit."""

from __future__ import annotations

from pathlib import Path

from ..catalog import paper_model_names
from ..fileio import write_json



def add_parser(sub):
    p = sub.add_parser("complexity", help="parameters and MACs per layer, 32-bit vs 1-bit "
                       "(first stage = the paper's Table II)",
                       description="Count parameters and multiply-accumulates of each layer from the module "
                                   "structure, split into 32-bit and 1-bit (a layer is 1-bit only when its input "
                                   "and weights are binary); the first-stage summary is the paper's Table II.")
    p.add_argument("models", nargs="*", metavar="MODEL",
                   help="registered model names, e.g. HB12-FN, HB6-FN, FloppyNet "
                        "(default: the paper's seven)")
    p.add_argument("--json", metavar="FILE", type=Path,
                   help="also write {model: {layers, first_stage, total}} as JSON")
    p.add_argument("--head", action="store_true",
                   help="include the Places365 classification head (default: up to pool5)")
    p.set_defaults(func=run)
    return p


def complexity_report(models: list[str], include_head: bool = False) -> tuple[str, dict]:
    """Return the printable tables and the JSON dict ``{model: {layers, first_stage, total}}``."""
    from ..models.complexity import complexity_of, format_layer_table, format_summary_table

    results = [complexity_of(name, include_head=include_head) for name in models]
    text = "\n\n".join([*(format_layer_table(r) for r in results), format_summary_table(results)])
    data = {}
    for r in results:
        entry = r.to_dict()
        entry.pop("model")
        data[r.model] = entry
    return text, data


def run(args) -> int:
    models = args.models or paper_model_names()
    text, data = complexity_report(models, include_head=args.head)
    print(text)
    if args.json is not None:
        write_json(args.json, data, "--json file")
        print(f"\nwrote {args.json}")
    return 0
