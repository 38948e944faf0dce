"""`hbvpr demo`: the main job of `make demo` -- evaluate every method on nordland_sample, then Table II.

Runs ``hbvpr evaluate`` (the same function) on the Nordland summer/winter sample with the paper's
BNNs (HB12-FN, FloppyNet) and every trainless baseline, prints the paper's Table I layout, and then
the complexity accounting of the seven pretrained networks (paper Table II). The CNN references
(VGG16, AlexNet, CALC) need user-supplied weights (``hbvpr evaluate --method VGG16 --weights FILE``)
and are listed as skipped rather than run with random weights.
"""

from __future__ import annotations

from ..catalog import paper_model_names

DEMO_METHODS = ["HB12-FN", "FloppyNet", "HOG", "HOG-vprbench", "CoHOG", "CoHOG-vprbench"]
NEEDS_WEIGHTS = ["VGG16", "AlexNet", "CALC"]


def add_parser(sub):
    p = sub.add_parser("demo", help="evaluate the paper's methods on nordland_sample and print Table II")
    p.add_argument("--dataset", default="nordland_sample", help="built-in dataset (default: nordland_sample)")
    p.add_argument("--methods", default=",".join(DEMO_METHODS),
                   help=f"comma-separated methods (default: {','.join(DEMO_METHODS)})")
    p.add_argument("--complexity-only", action="store_true", help="print only the complexity table")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from ..models.complexity import complexity_of, format_summary_table

    print("hbvpr demo: HB-DS binary networks for visual place recognition (Ferrarini et al., IROS 2022)\n")
    if not args.complexity_only:
        from ..vpr.evaluate import evaluate
        from .evaluate import format_table

        results = evaluate(args.methods, args.dataset, progress=False)
        print("Place recognition (paper Table I layout; T_i = median descriptor time per image, batch 1):")
        print(format_table(results))
        print(f"(not run: {', '.join(NEEDS_WEIGHTS)} need pretrained weights: "
              "hbvpr evaluate --method VGG16 --weights FILE)\n")
    print("First-stage complexity (paper Table II; counted from the module structure):")
    print(format_summary_table([complexity_of(name) for name in paper_model_names()]))
    return 0
