"""`hbvpr map build|add|info|query|calibrate`: persistent place maps (``.hbmap``) and their threshold."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ..errors import HbvprError
from .sourceargs import add_source_arguments, frames_from_args, open_source_from_args, write_json


def add_parser(sub):
    p = sub.add_parser("map", help="build, grow, inspect, query and calibrate a place map (.hbmap)",
                       description="Persistent maps of places: binary descriptors + metadata + model identity.")
    msub = p.add_subparsers(dest="map_command", metavar="ACTION")
    msub.required = True

    b = msub.add_parser("build", help="describe a source's frames into a new map")
    b.add_argument("source", metavar="SOURCE")
    b.add_argument("-o", "--output", type=Path, required=True, metavar="MAP", help="the .hbmap file to write")
    b.add_argument("--model", default="HB12-FN", help="binary network (default HB12-FN) or a .tflite/.hbvpr path")
    b.add_argument("--meta", type=Path, metavar="CSV", help="per-frame metadata columns (pose, GPS; see docs)")
    b.add_argument("--float", action="store_true", help="also store the float32 descriptors (36,864 B/place)")
    b.add_argument("--index", default="exact", choices=list(_backend_kinds()),
                   help="search backend stored with the map (default exact: no index)")
    b.add_argument("--executor", default="local", choices=["local", "ray"],
                   help="describe locally (default) or with Ray Data (pip install 'hbvpr[distributed]')")
    b.add_argument("--ray-address", metavar="ADDR", help="Ray cluster address (default: start a local Ray)")
    _threads(b)
    add_source_arguments(b)
    b.set_defaults(func=run_build)

    a = msub.add_parser("add", help="append a source's frames to a map (atomic)")
    a.add_argument("map", type=Path, metavar="MAP")
    a.add_argument("source", metavar="SOURCE")
    a.add_argument("--meta", type=Path, metavar="CSV", help="per-frame metadata columns")
    a.add_argument("--model", help="must be the map's model (checked)")
    _threads(a)
    add_source_arguments(a)
    a.set_defaults(func=run_add)

    i = msub.add_parser("info", help="print a map's places, model, threshold and index")
    i.add_argument("map", type=Path, metavar="MAP")
    i.add_argument("--verify", action="store_true", help="check every checksum, codes included")
    i.add_argument("--json", type=Path, metavar="FILE", help="write the summary as JSON")
    i.set_defaults(func=run_info)

    q = msub.add_parser("query", help="top-k places for each frame of a source")
    q.add_argument("map", type=Path, metavar="MAP")
    q.add_argument("source", metavar="SOURCE")
    q.add_argument("--k", type=int, default=5, help="places per frame (default 5)")
    q.add_argument("--sequence", type=int, default=1, metavar="L", help="causal sequence score of the last L frames")
    q.add_argument("--model", help="must be the map's model (checked)")
    q.add_argument("--json", type=Path, metavar="FILE", help='write {"queries": [...]}')
    q.add_argument("--plot", type=Path, metavar="DIR",
                   help="write similarity_*.png: queries x places, best match marked (maps up to 50,000 places)")
    qg = q.add_mutually_exclusive_group()
    qg.add_argument("--tolerance", type=int, metavar="N",
                    help="ground truth for the figure and a top-1 line: frame numbers within N")
    qg.add_argument("--gt-meters", type=float, metavar="D",
                    help="ground truth for the figure and a top-1 line: positions within D metres")
    _threads(q)
    add_backend_arguments(q, "the map's stored backend, else exact")
    add_source_arguments(q)
    q.set_defaults(func=run_query)

    c = msub.add_parser("calibrate", help="choose the loop-closure threshold on a calibration traversal")
    c.add_argument("map", type=Path, metavar="MAP")
    c.add_argument("source", metavar="SOURCE")
    g = c.add_mutually_exclusive_group(required=True)
    g.add_argument("--gt", type=Path, metavar="FILE", help="ground truth frames x map places (formats of evaluate --gt)")
    g.add_argument("--tolerance", type=int, metavar="N", help="correct when frame numbers differ by <= N")
    g.add_argument("--gt-meters", type=float, metavar="D",
                   help="correct when positions (x, y metadata or a bag's --positions-topic) are within D metres")
    c.add_argument("--precision", type=float, default=1.0, help="target precision (default 1.0)")
    c.add_argument("--sequence", type=int, default=1, metavar="L", help="as hbvpr loop will run (default 1)")
    c.add_argument("--contrast", type=int, default=None, metavar="R",
                   help="as hbvpr loop (default 10 with --sequence > 1; 0 = none)")
    c.add_argument("--exclude-recent", type=int, default=50, metavar="N", help="as hbvpr loop (default 50)")
    c.add_argument("--json", type=Path, metavar="FILE", help='write {"threshold", "precision", "recall", ...}')
    _threads(c)
    add_backend_arguments(c, "exact: whole rows")
    add_source_arguments(c)
    c.set_defaults(func=run_calibrate)
    p.set_defaults(func=lambda args: p.error("choose an action"))
    return p


def _backend_kinds():
    from ..maps.backends import BACKENDS

    return BACKENDS


def _threads(p) -> None:
    p.add_argument("--threads", type=int, default=1, metavar="N", help="engine and search threads (default 1)")


def _open(path: Path, args, verify=None):
    from ..maps.map import Map

    m = Map.open(path, threads=args.threads, verify=verify)
    model = getattr(args, "model", None)
    if model:
        from ..maps.describe import check_identity, load_describer

        check_identity(m.identity, load_describer(model, args.threads), path)
    return m


def run_build(args) -> int:
    from ..maps.map import Map

    if args.executor == "ray":
        from ..maps.distributed import build_with_ray, source_paths

        source = open_source_from_args(args.source, args)
        paths = source_paths(source)
        metas = [{"path": p} for p in paths]
        if args.meta is not None:
            from ..maps.meta import MetaTable

            table = MetaTable(args.meta)
            metas = [{**row, **table.row_for(row, i)} for i, row in enumerate(metas)]
        m = build_with_ray(args.model, paths, metas, threads=args.threads, float_descriptors=args.float,
                           address=args.ray_address)
    else:
        m = Map.create(args.model, threads=args.threads, float_descriptors=args.float)
        source, frames = frames_from_args(args.source, args, "describing", args.meta)
        m.add(frames)
    if args.index != "exact":
        m.build_index(args.index)
    m.save(args.output)
    print(f"map {args.output}: {len(m)} places from {source.label} ({m.identity['name']}, {m.code_bytes} B/place)")
    return 0


def run_add(args) -> int:
    m = _open(args.map, args)
    before = len(m)
    source, frames = frames_from_args(args.source, args, "describing", args.meta)
    m.add(frames)
    m.append_to(args.map)
    print(f"map {args.map}: {len(m) - before} places added from {source.label}, {len(m)} in all")
    return 0


def run_info(args) -> int:
    from ..maps.map import Map

    m = Map.open(args.map, verify=True if args.verify else None)
    info = m.info()
    info["file_bytes"] = args.map.stat().st_size
    if args.json:
        write_json(args.json, info)
    for key in ("path", "places", "n_bits", "code_bytes", "float_descriptors", "threshold", "index", "segments",
                "file_bytes"):
        print(f"{key:18s} {info[key]}")
    ident = info["model"]
    print(f"{'model':18s} {ident.get('name')} (weights sha256 {ident.get('weights_sha256')})")
    print(f"{'preprocess':18s} {ident.get('preprocess')}")
    if info["calibration"]:
        print(f"{'calibration':18s} {json.dumps(info['calibration'])}")
    return 0


def add_backend_arguments(p, default: str) -> None:
    """Add ``--backend NAME`` and the per-call search parameters ``--ef``, ``--nprobe``, ``--rerank``, ``--candidates``."""
    from ..maps.backends import BACKENDS

    p.add_argument("--backend", choices=list(BACKENDS), default=None, metavar="NAME",
                   help=f"search backend: {', '.join(BACKENDS)} (default: {default}); one the map does not "
                        "store is built in memory for this run")
    p.add_argument("--ef", type=int, default=None, metavar="N", help="faiss-hnsw: search breadth per query")
    p.add_argument("--nprobe", type=int, default=None, metavar="N", help="faiss-ivf: lists visited per query")
    p.add_argument("--rerank", type=int, default=None, metavar="R", help="twostage: places re-ranked exactly")
    p.add_argument("--candidates", type=int, default=None, metavar="C",
                   help="twostage: places kept by the first (head) scan")


def search_params(args):
    """Return the ``SearchParams`` of ``add_backend_arguments``' flags; HbvprError for values < 1."""
    from ..maps.backends import SearchParams

    for name in ("ef", "nprobe", "rerank", "candidates"):
        value = getattr(args, name, None)
        if value is not None and value < 1:
            raise HbvprError(f"--{name} must be >= 1, got {value}")
    return SearchParams(ef=args.ef, nprobe=args.nprobe, rerank=args.rerank,
                        candidates=getattr(args, "candidates", None))


def run_query(args) -> int:
    from ..maps.query import query_stream

    if args.k < 1:
        raise HbvprError(f"--k must be >= 1, got {args.k}")
    if args.sequence < 1:
        raise HbvprError(f"--sequence must be >= 1, got {args.sequence}")
    m = _open(args.map, args)
    source, frames = frames_from_args(args.source, args, "querying")
    figure = _QueryFigure(m, args) if (args.plot or args.tolerance is not None or args.gt_meters is not None) else None
    out = []
    k = figure.k if figure is not None else args.k
    for row, scores, ids, describe_ms, search_ms in query_stream(m, frames, k, args.sequence, args.backend,
                                                                 search_params(args)):
        if figure is not None:
            figure.add(row, scores, ids)
            scores, ids = scores[: args.k], ids[: args.k]
        hits = [{"id": int(i), "score": float(s), **m.meta(int(i))} for s, i in zip(scores, ids)]
        out.append({**row, "hits": hits, "describe_ms": round(describe_ms, 4), "search_ms": round(search_ms, 4)})
        if not args.json:
            top = hits[0] if hits else {}
            print(f"{row.get('path') or row.get('frame')}\t{top.get('id')}\t{top.get('score', float('nan')):.4f}\t"
                  f"{top.get('path') or top.get('frame')}")
    if figure is not None:
        figure.finish(source.label)
    if args.json:
        write_json(args.json, {"map": str(args.map), "k": args.k, "sequence": args.sequence, "queries": out})
        print(f"{len(out)} queries -> {args.json}", file=sys.stderr)
    return 0


class _QueryFigure:
    """Collect whole score rows and ground truth of a map query for ``--plot`` and the top-1 line."""

    def __init__(self, m, args):
        from ..maps.calibrate import PlaceTruth
        from ..maps.figures import MAX_FIGURE_PLACES

        self.m, self.args = m, args
        self.truth = None if args.tolerance is None and args.gt_meters is None else \
            PlaceTruth(tolerance=args.tolerance, meters=args.gt_meters)
        self.whole = bool(args.plot) and len(m) <= MAX_FIGURE_PLACES
        if args.plot and not self.whole:
            print(f"hbvpr: warning: no similarity figure for a map of {len(m)} places (at most {MAX_FIGURE_PLACES})",
                  file=sys.stderr)
        self.k = len(m) if self.whole else args.k
        self.rows, self.gt, self.top_ok = [], [], []

    def add(self, meta: dict, scores, ids) -> None:
        import numpy as np

        if self.whole:
            row = np.full(len(self.m), np.nan, np.float32)
            row[np.asarray(ids, np.int64)] = scores
            self.rows.append(row)
        if self.truth is not None:
            i = len(self.top_ok)
            if self.whole:
                self.gt.append(self.truth.correct(self.m, i, meta, np.arange(len(self.m))))
            self.top_ok.append(bool(len(ids)) and bool(self.truth.correct(self.m, i, meta, np.asarray(ids[:1]))[0]))

    def finish(self, label: str) -> None:
        import numpy as np

        if self.top_ok:
            print(f"top-1 correct: {sum(self.top_ok)} of {len(self.top_ok)} queries "
                  f"({100.0 * sum(self.top_ok) / len(self.top_ok):.1f}%)")
        if self.whole and self.rows:
            from ..maps.figures import query_figure

            gt = np.stack(self.gt) if self.gt else None
            name = f"{Path(str(self.args.map)).stem}_{Path(label.split()[0]).name}"
            path = query_figure(np.stack(self.rows), gt, self.args.plot, name,
                                f"{label} against map {self.args.map} ({self.m.identity.get('name')})")
            print(f"wrote {path}", file=sys.stderr)


def run_calibrate(args) -> int:
    from ..maps.calibrate import CalibrationConfig, calibrate_map

    _, frames = frames_from_args(args.source, args, "calibrating")
    config = CalibrationConfig(args.precision, args.sequence, args.exclude_recent, args.threads, args.contrast,
                               args.backend, search_params(args))
    result = calibrate_map(args.map, frames, config, tolerance=args.tolerance, gt_file=args.gt, meters=args.gt_meters)
    print(f"threshold {result['threshold']:.6f}: precision {result['precision']:.4f}, recall {result['recall']:.4f} "
          f"({result['correct']} correct of {result['loops']} loops, {result['with_match']} frames with a match, "
          f"{result['frames']} frames)")
    if args.json:
        write_json(args.json, result)
    return 0
