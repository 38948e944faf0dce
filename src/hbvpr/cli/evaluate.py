"""`hbvpr evaluate`: VPR evaluation of methods on datasets with VPR-Bench metrics (TP%, EP, AUC, R@N)."""

from __future__ import annotations

import math
from pathlib import Path

from ..errors import HbvprError
from ..vpr.config import EvaluateConfig
from ._options import add_config_options, config_from_args

TABLE_COLUMNS = ["method", "type", "T_i [ms]", "EP", "AUC", "TP%", "R@1", "R@5", "R@10"]


def add_parser(sub):
    p = sub.add_parser("evaluate", help="evaluate place-recognition methods on a dataset (TP%%, EP, AUC, R@N)",
                       description="Describe the reference and query images with each method, match each query "
                                   "to its best reference, and report VPR-Bench metrics.")
    groups = add_config_options(p, EvaluateConfig)
    out = groups["output"]
    out.add_argument("--json", type=Path, metavar="FILE", help='write {"results": [...]} as JSON')
    out.add_argument("--list", action="store_true", help="list the built-in methods and datasets, then exit")
    p.set_defaults(func=run)
    return p


def _fmt(value, spec: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return format(value, spec)


def _sequence_label(result: dict) -> str:
    """Return " [seq L causal, R 10, v 0.8-1.2]" for a result with a sequence step, else ""."""
    seq = result.get("sequence")
    if not seq or (seq["length"] == 1 and seq["contrast"] is None):
        return ""
    parts = [f"seq {seq['length']} {seq['mode']}"]
    if seq["contrast"] is not None:
        parts.append(f"R {seq['contrast']}")
    v = seq["velocities"]
    if list(v) != [1.0]:
        parts.append(f"v {min(v):g}-{max(v):g}" if len(v) > 1 else f"v {v[0]:g}")
    return " [" + ", ".join(parts) + "]"


def format_table(results: list[dict]) -> str:
    """Return the paper's Table I layout: one block per dataset, one row per method."""
    blocks = []
    for dataset in dict.fromkeys(r["dataset"] for r in results):
        rows = [r for r in results if r["dataset"] == dataset]
        first = rows[0]
        lines = [f"{dataset}: {first['n_query']} queries x {first['n_ref']} references"
                 + (f"; correct: {first['gt_rule']}" if first.get("gt_rule") else "")]
        body = []
        for r in rows:
            rec = r["recall_at"]
            method = r["method"] + (" (binary)" if r.get("similarity") == "hamming" else "") + _sequence_label(r)
            body.append([method, r["type"], _fmt(r.get("describe_ms"), ".2f"), _fmt(r["ep"], ".3f"),
                         _fmt(r["auc"], ".3f"), _fmt(r["tp_pct"], ".1f"), _fmt(rec.get("1"), ".3f"),
                         _fmt(rec.get("5"), ".3f"), _fmt(rec.get("10"), ".3f")])
        widths = [max(len(c), *(len(b[i]) for b in body)) for i, c in enumerate(TABLE_COLUMNS)]
        fmt_row = lambda cells: "  ".join(  # noqa: E731
            c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))
        lines.append(fmt_row(TABLE_COLUMNS))
        lines.append("  ".join("-" * w for w in widths))
        lines.extend(fmt_row(b) for b in body)
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def _list() -> str:
    from ..vpr.datasets import DATASETS, list_datasets
    from ..vpr.describers import METHODS

    lines = ["methods (or a .tflite/.hbvpr path):"]
    lines += [f"  {name:<16} {spec.kind}" for name, spec in METHODS.items()]
    lines.append("datasets (under $HBVPR_DATA):")
    for name in list_datasets():
        spec = DATASETS.get(name)
        where = f"{spec.ref} -> {spec.query}" if spec else "union of the paper's datasets, 200 queries each"
        lines.append(f"  {name:<16} {where}")
    return "\n".join(lines)


def run(args) -> int:
    from ..vpr.evaluate import evaluate, json_text

    if args.list:
        print(_list())
        return 0

    results = evaluate(config=config_from_args(EvaluateConfig, args))
    print(format_table(results))
    for r in results:
        if r.get("skipped_images"):
            print(f"skipped {len(r['skipped_images'])} unreadable image(s) for {r['method']}: "
                  + ", ".join(r["skipped_images"][:5]))
    if args.json is not None:
        try:
            args.json.write_text(json_text({"results": results}) + "\n")
        except OSError as exc:
            raise HbvprError(f"cannot write --json file {str(args.json)!r}: {exc.strerror}") from None
        print(f"wrote {args.json}")
    if args.plot_dir is not None:
        print(f"wrote PR curves to {args.plot_dir}")
    return 0
