"""`hbvpr demo`: the main job of `make demo` -- for now, the complexity table of the seven models."""

from __future__ import annotations

from .complexity import PAPER_MODELS, complexity_report


def add_parser(sub):
    p = sub.add_parser("demo", help="show the paper's models: complexity (Table II)")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from ..models.complexity import complexity_of, format_summary_table

    print("hbvpr demo: HB-DS binary networks (Ferrarini et al., IROS 2022)\n")
    text, _ = complexity_report(["HB12-FN"])
    print(text.split("\n\n")[0])
    print()
    print(format_summary_table([complexity_of(name) for name in PAPER_MODELS]))
    return 0
