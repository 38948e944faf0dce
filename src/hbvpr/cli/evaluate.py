"""`hbvpr evaluate`: VPR evaluation of methods on datasets with VPR-Bench metrics (TP%, EP, AUC, R@N)."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import functools
from pathlib import Path

from ..errors import HbvprError
from ..fileio import atomic_write, write_json
from ..vpr.config import EvaluateConfig
from ..util import fmt
from ._options import add_config_options, config_from_args
from .outputs import prepare_output_dir, prepare_output_file

TABLE_COLUMNS = ["method", "type", "T_i [ms]", "EP", "AUC", "TP%", "R@1", "R@5", "R@10"]


def add_parser(sub):
    p = sub.add_parser("evaluate", help="evaluate place-recognition methods on a dataset (TP%%, EP, AUC, R@N)",
                       description="Describe the reference and query images with each method, match each query "
                                   "to its best reference, and report VPR-Bench metrics.")
    groups = add_config_options(p, EvaluateConfig)
    out = groups["output"]
    out.add_argument("--json", type=Path, metavar="FILE", help='write {"results": [...]} as JSON')
    out.add_argument("--per-query", type=Path, metavar="FILE.csv|.json",
                     help="write each query's best reference, score, correctness and the rank of its first "
                          "correct reference (1 = best match), per method")
    out.add_argument("--report", type=Path, metavar="DIR",
                     help="write an HTML report (DIR/index.html, offline): each query with its top-5 references "
                          "and ground truth, PR curves, similarity matrices")
    out.add_argument("--list", action="store_true", help="list the built-in methods and datasets, then exit")
    p.set_defaults(func=run)
    return p


_fmt = functools.partial(fmt, missing="-")  # table gaps as "-"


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
    """Return the paper's Table I layout: one block per dataset, one row per method (by its label)."""
    from ..vpr.evaluate import result_label

    blocks = []
    for dataset in dict.fromkeys(r["dataset"] for r in results):
        rows = [r for r in results if r["dataset"] == dataset]
        first = rows[0]
        lines = [f"{dataset}: {first['n_query']} queries x {first['n_ref']} references"
                 + (f"; correct: {first['gt_rule']}" if first.get("gt_rule") else "")]
        body = []
        for r in rows:
            rec = r["recall_at"]
            method = result_label(r) + _sequence_label(r)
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


PER_QUERY_COLUMNS = ["method", "dataset", "query", "query_index", "best_ref", "best_ref_index", "score", "correct",
                     "first_correct_rank", "n_correct_refs"]


def write_per_query(path: Path, per_query: list[tuple[str, str, list[dict]]]) -> None:
    """Write per-query rows of each (method, dataset) as CSV (``PER_QUERY_COLUMNS``) or JSON, atomically.

    JSON: ``{"per_query": [{"method", "dataset", "queries": [row, ...]}, ...]}``.
    """
    if path.suffix.lower() == ".json":
        data = {"per_query": [{"method": m, "dataset": d, "queries": rows} for m, d, rows in per_query]}
        text = json.dumps(data, indent=1) + "\n"
    else:
        buf = io.StringIO()
        writer = csv.DictWriter(buf, PER_QUERY_COLUMNS, lineterminator="\n")
        writer.writeheader()
        for method, dataset, rows in per_query:
            for row in rows:
                writer.writerow({"method": method, "dataset": dataset, **row,
                                 "first_correct_rank": "" if row["first_correct_rank"] is None
                                 else row["first_correct_rank"], "score": repr(row["score"])})
        text = buf.getvalue()
    with atomic_write(path, "--per-query file") as fh:
        fh.write(text.encode())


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
    from ..vpr.evaluate import evaluate, result_label

    if args.list:
        print(_list())
        return 0

    json_path = prepare_output_file(args.json, "--json")
    per_query_path = prepare_output_file(args.per_query, "--per-query", (".csv", ".json"))
    config = config_from_args(EvaluateConfig, args)
    prepare_output_dir(config.plot_dir, "--plot")
    prepare_output_file(config.save_similarity, "--save-similarity", (".npy",))
    if per_query_path is not None:
        config = dataclasses.replace(config, per_query=True)
    if args.report is not None:
        if config.similarity is not None:
            raise HbvprError("--report shows images: it does not apply to --similarity scores")
        prepare_output_dir(args.report, "--report")
        config = dataclasses.replace(config, report=True)
    results = evaluate(config=config)
    if args.report is not None:
        from ..vpr.report import write_evaluate_report

        print(f"wrote {write_evaluate_report(args.report, results)}")
    per_query = [(result_label(r), r["dataset"], r.pop("per_query")) for r in results if "per_query" in r]
    print(format_table(results))
    for r in results:
        if r.get("skipped_images"):
            print(f"skipped {len(r['skipped_images'])} unreadable image(s) for {r['method']}: "
                  + ", ".join(r["skipped_images"][:5]))
    if json_path is not None:
        write_json(json_path, {"results": results}, "--json file")
        print(f"wrote {json_path}")
    if per_query_path is not None:
        write_per_query(per_query_path, per_query)
        print(f"wrote {per_query_path}")
    if args.plot_dir is not None:
        print(f"wrote PR curves to {args.plot_dir}")
    return 0
