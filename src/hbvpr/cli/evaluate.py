"""`hbvpr evaluate`: VPR evaluation of methods on datasets with VPR-Bench metrics (TP%, EP, AUC, R@N)."""

from __future__ import annotations

import math
from pathlib import Path

from ..errors import HbvprError

TABLE_COLUMNS = ["method", "type", "T_i [ms]", "EP", "AUC", "TP%", "R@1", "R@5", "R@10"]


def add_parser(sub):
    p = sub.add_parser("evaluate", help="evaluate place-recognition methods on a dataset (TP%%, EP, AUC, R@N)",
                       description="Describe the reference and query images with each method, match each query "
                                   "to its best reference, and report VPR-Bench metrics.")
    p.add_argument("--method", "-m", action="append", metavar="NAME",
                   help="method name (HB12-FN, FloppyNet, HOG, CoHOG, VGG16, ...) or a .tflite/.hbvpr path; "
                        "repeatable and comma-separated")
    src = p.add_argument_group("images and ground truth")
    src.add_argument("--dataset", "-d", action="append", metavar="NAME",
                     help="built-in dataset (nordland_sample, nordland_64x32, gardens_point, sped, "
                          "robotcar_seasons, nordland, old_city, combined); repeatable")
    src.add_argument("--ref", type=Path, metavar="DIR", help="reference (map) image folder")
    src.add_argument("--query", type=Path, metavar="DIR", help="query image folder")
    src.add_argument("--tolerance", type=int, metavar="N",
                     help="with --ref/--query: correct when sorted positions differ by <= N")
    src.add_argument("--gt", type=Path, metavar="FILE",
                     help="ground truth: VPR-Bench ground_truth_new.npy, VPR_Tutorial GT.npz, CSV query,ref "
                          "pairs, or a bool .npy [n_query, n_ref]")
    src.add_argument("--gt-meters", type=float, metavar="M",
                     help="with --ref/--query: correct when the positions are within M metres (e.g. 25, as "
                          "VPR-methods-evaluation); positions from --gt-positions or @UTM_east@UTM_north@ file names")
    src.add_argument("--gt-positions", type=Path, metavar="FILE.csv",
                     help="CSV name,x,y (metres, e.g. UTM east/north) for the images of both folders")
    src.add_argument("--vprbench", type=Path, metavar="DIR", help="VPR-Bench dataset folder (ref/, query/, "
                     "ground_truth_new.npy)")
    src.add_argument("--similarity", type=Path, metavar="S.npy",
                     help="precomputed scores [n_query, n_ref], higher = more similar (needs --gt)")
    mt = p.add_argument_group("matching")
    mt.add_argument("--binary", action="store_true",
                    help="match sign bits by Hamming similarity (1,152 bytes per 9216-D descriptor)")
    mt.add_argument("--matcher", default="auto", choices=["auto", "dense", "blocked", "faiss-flat", "faiss-hnsw"],
                    help="auto: dense matrix for small maps, blocked top-k for large ones (default)")
    mt.add_argument("--recall-denominator", default="correct", choices=["correct", "queries"],
                    help="PR recall over correct best matches (VPR-Bench, default) or over queries with a match")
    run_g = p.add_argument_group("run")
    run_g.add_argument("--threads", type=int, metavar="N", help="decode and engine threads (default: all CPUs)")
    run_g.add_argument("--batch-size", type=int, default=32, metavar="N", help="images per describe call")
    run_g.add_argument("--skip-bad-images", action="store_true",
                       help="skip unreadable images (ground truth re-indexed) instead of failing")
    run_g.add_argument("--weights", metavar="FILE", help="weights/model file for the method")
    run_g.add_argument("--allow-random-weights", action="store_true",
                       help="CNN references: run with random weights when no pretrained file exists")
    run_g.add_argument("--no-cache", action="store_true", help="neither read nor write the descriptor cache")
    run_g.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    out = p.add_argument_group("output")
    out.add_argument("--json", type=Path, metavar="FILE", help='write {"results": [...]} as JSON')
    out.add_argument("--plot", type=Path, metavar="DIR", help="write PR curves (one PNG per dataset)")
    out.add_argument("--list", action="store_true", help="list the built-in methods and datasets, then exit")
    p.set_defaults(func=run)
    return p


def _fmt(value, spec: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return format(value, spec)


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
            method = r["method"] + (" (binary)" if r.get("similarity") == "hamming" else "")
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

    results = evaluate(
        args.method, args.dataset, ref=args.ref, query=args.query, tolerance=args.tolerance, gt=args.gt,
        vprbench=args.vprbench, similarity=args.similarity, binary=args.binary, threads=args.threads,
        batch_size=args.batch_size, skip_bad_images=args.skip_bad_images, weights=args.weights,
        allow_random_weights=args.allow_random_weights, use_cache=not args.no_cache, plot_dir=args.plot,
        matcher=args.matcher, recall_denominator=args.recall_denominator, progress=not args.quiet,
        gt_meters=args.gt_meters, gt_positions=args.gt_positions)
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
    if args.plot is not None:
        print(f"wrote PR curves to {args.plot}")
    return 0
