"""`hbvpr map build|add|info|repair|query|calibrate|publish`: persistent place maps (``.hbmap``), threshold, Milvus."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ..maps.config import CalibrationConfig, MapBuildConfig, MapQueryConfig, TruthConfig  # no numpy
from ._options import add_config_options, config_from_args
from .backendargs import add_backend_arguments, backend_name, search_params, searched_map
from .sourceargs import add_source_arguments, frames_from_args, open_source_from_args, write_json


def add_parser(sub):
    p = sub.add_parser("map", help="build, grow, inspect, query and calibrate a place map (.hbmap)",
                       description="Persistent maps of places: binary descriptors + metadata + model identity.")
    msub = p.add_subparsers(dest="map_command", metavar="ACTION")
    msub.required = True

    b = msub.add_parser("build", help="describe a source's frames into a new map")
    b.add_argument("source", metavar="SOURCE")
    b.add_argument("-o", "--output", type=Path, required=True, metavar="MAP", help="the .hbmap file to write")
    add_config_options(b, MapBuildConfig)  # model, --float, index, executor, ray_address, threads
    b.add_argument("--meta", type=Path, metavar="CSV", help="per-frame metadata columns (pose, GPS; see docs)")
    add_source_arguments(b)
    b.set_defaults(func=run_build)

    a = msub.add_parser("add", help="append a source's frames to a map (atomic)")
    a.add_argument("map", type=Path, metavar="MAP")
    a.add_argument("source", metavar="SOURCE")
    a.add_argument("--meta", type=Path, metavar="CSV", help="per-frame metadata columns")
    _model_check(a)
    _threads(a)
    add_source_arguments(a)
    a.set_defaults(func=run_add)

    i = msub.add_parser("info", help="print a map's places, model, threshold and index")
    i.add_argument("map", type=Path, metavar="MAP")
    i.add_argument("--verify", action="store_true",
                   help="check every checksum (header, slots, manifest, codes, floats, metadata, index)")
    i.add_argument("--json", type=Path, metavar="FILE", help="write the summary as JSON")
    i.set_defaults(func=run_info)

    _add_repair(msub)
    _add_query(msub)
    _add_calibrate(msub)
    add_publish_parser(msub)
    p.set_defaults(func=lambda args: p.error("choose an action"))
    return p


def _add_query(msub) -> None:
    """Add ``map query``: top-k places per frame (``MapQueryConfig``), figures, report, ground truth."""
    q = msub.add_parser("query", help="top-k places for each frame of a source")
    q.add_argument("map", type=Path, metavar="MAP")
    q.add_argument("source", metavar="SOURCE")
    add_config_options(q, MapQueryConfig)  # k, sequence, threads
    _model_check(q)
    q.add_argument("--json", type=Path, metavar="FILE", help='write {"queries": [...]}')
    q.add_argument("--plot", type=Path, metavar="DIR",
                   help="write similarity_*.png: queries x places, best match marked (maps up to 50,000 places)")
    add_config_options(q, TruthConfig, exclude=("gt",), title="ground truth for the figure and a top-1 line "
                                                              "(one of)")
    q.add_argument("--report", type=Path, metavar="DIR", help="write an HTML report (DIR/index.html): top-k places "
                   "per frame, ground truth, similarity matrix")
    add_backend_arguments(q, "the map's stored backend, else exact")
    add_source_arguments(q)
    q.set_defaults(func=run_query)


def _add_calibrate(msub) -> None:
    """Add ``map calibrate``: the loop threshold from a traversal with ground truth (``CalibrationConfig``)."""
    c = msub.add_parser("calibrate", help="choose the loop-closure threshold on a calibration traversal",
                        description="Run a calibration traversal as hbvpr loop will run (give the same "
                                    "--sequence, --contrast and --exclude-recent), score it against ground truth, "
                                    "and store the threshold reaching --precision in the map.")
    c.add_argument("map", type=Path, metavar="MAP")
    c.add_argument("source", metavar="SOURCE")
    add_config_options(c, TruthConfig, title="ground truth (one of, required)", choose_one=True)
    add_config_options(c, CalibrationConfig)  # precision, and the run as hbvpr loop will make it
    c.add_argument("--json", type=Path, metavar="FILE", help='write {"threshold", "precision", "recall", ...}')
    add_backend_arguments(c, "exact: whole rows")
    add_source_arguments(c)
    c.set_defaults(func=run_calibrate)


def _add_repair(msub) -> None:
    r = msub.add_parser("repair", help="roll a damaged map back to its last intact append (a backup first)",
                        description="Roll a damaged map back to its newest append whose every part is intact "
                                    "(docs/maps.md, Integrity and repair). A backup copy <MAP>.bak-<UTC time> is "
                                    "written first; the dropped appends are reported. An intact map is left as "
                                    "it is.")
    r.add_argument("map", type=Path, metavar="MAP")
    r.add_argument("--to-last-intact", action="store_true", required=True,
                   help="roll back to the last intact append (required: the only repair there is)")
    r.set_defaults(func=run_repair)


def add_publish_parser(msub) -> None:
    """Add ``map publish``: upload a map to a Milvus collection (``run_publish``)."""
    from .milvusargs import add_milvus_arguments

    u = msub.add_parser("publish", help="upload a map (ids, codes, metadata, model identity) to Milvus",
                        description="Publish a map to Milvus for fleet queries (--backend milvus); the token "
                                    "comes from the environment variable HBVPR_MILVUS_TOKEN.")
    u.add_argument("map", type=Path, metavar="MAP")
    add_milvus_arguments(u, publishing=True)
    u.add_argument("--json", type=Path, metavar="FILE", help="write the collection's summary as JSON")
    u.set_defaults(func=run_publish)


def run_publish(args) -> int:
    from ..maps.backends.milvus import publish
    from ..maps.map import Map
    from .milvusargs import milvus_backend_from_args

    m = Map.open(args.map)
    backend = milvus_backend_from_args(args, m.code_bytes * 8, m.identity, map_path=args.map)
    info = publish(m, backend, replace=args.replace)
    print(f"published {info['places']} places of {args.map} ({m.identity.get('name')}) to {backend.where()}, "
          f"index {info['index']}, in {info['build_s']:.1f} s")
    if args.json:
        write_json(args.json, {"map": str(args.map), **info})
    return 0


def _threads(p) -> None:
    """Add ``--threads`` (``MapBuildConfig.threads``: the one declaration) to ``map add``."""
    add_config_options(p, MapBuildConfig, only=("threads",))


def _model_check(p) -> None:
    """Add ``--model``: the network a command on an existing map checks the map's model against."""
    p.add_argument("--model", help="must be the map's model (checked)")


def _open(path: Path, args, threads: int):
    """Open map ``path`` with ``threads``; with ``--model``, check that it is the map's model."""
    from ..maps.map import Map

    m = Map.open(path, threads=threads)
    if args.model:
        from ..maps.describe import check_identity, load_describer

        check_identity(m.identity, load_describer(args.model, threads), path)
    return m


def run_build(args) -> int:
    from ..maps.map import Map

    config = config_from_args(MapBuildConfig, args)
    if config.executor == "ray":
        from ..maps.distributed import build_with_ray, source_paths

        source = open_source_from_args(args.source, args)
        paths = source_paths(source)
        metas = [{"path": p} for p in paths]
        if args.meta is not None:
            from ..maps.meta import MetaTable

            table = MetaTable(args.meta)
            metas = [{**row, **table.row_for(row, i)} for i, row in enumerate(metas)]
            table.finish(len(metas))
        m = build_with_ray(config.model, paths, metas, threads=config.threads,
                           float_descriptors=config.float_descriptors, address=config.ray_address)
    else:
        m = Map.create(config.model, threads=config.threads, float_descriptors=config.float_descriptors)
        source, frames = frames_from_args(args.source, args, "describing", args.meta)
        m.add(frames)
    if config.index != "exact":
        m.build_index(config.index)
    m.save(args.output)
    print(f"map {args.output}: {len(m)} places from {source.label} ({m.identity['name']}, {m.code_bytes} B/place)")
    return 0


def run_add(args) -> int:
    m = _open(args.map, args, config_from_args(MapBuildConfig, args).threads)
    before = len(m)
    source, frames = frames_from_args(args.source, args, "describing", args.meta)
    m.add(frames)
    m.append_to(args.map)
    print(f"map {args.map}: {len(m) - before} places added from {source.label}, {len(m)} in all")
    return 0


def run_info(args) -> int:
    from ..maps.map import Map

    report = None
    if args.verify:
        from ..maps.repair import verify_map

        report = verify_map(args.map)
    m = Map.open(args.map, verify=False if args.verify else None)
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
    if report is not None:
        print(f"{'verified':18s} generation {report['generation']}: {report['blobs']} blobs ({report['bytes']} bytes) "
              f"intact; previous append: {report['previous']}")
    return 0


def run_repair(args) -> int:
    from ..maps.repair import repair

    done = repair(args.map)
    if not done["changed"]:
        print(f"map {args.map}: intact (generation {done['generation']}, {done['places']} places): nothing to repair")
        return 0
    backup = f"backup of the damaged file: {done['backup']}"
    if done["generation"] >= done["from_generation"]:
        print(f"map {args.map}: repaired generation {done['generation']} ({done['places']} places): no places "
              f"dropped; {backup}")
        return 0
    first, last = done["generation"] + 1, done["from_generation"]
    dropped = f"dropped generation {first}" if first == last else f"dropped generations {first}-{last}"
    if done["from_places"] is not None and done["from_places"] > done["places"]:
        dropped += f" (place ids {done['places']}-{done['from_places'] - 1})"
    was = f"{done['from_places']} places" if done["from_places"] is not None else "its place count damaged"
    print(f"map {args.map}: rolled back from generation {done['from_generation']} ({was}) to generation "
          f"{done['generation']} ({done['places']} places): {dropped}; {backup}")
    return 0


def run_query(args) -> int:
    from ..maps.query import query_stream

    config = config_from_args(MapQueryConfig, args).check()
    truth = _place_truth(args)
    m = searched_map(_open(args.map, args, config.threads), args, growing=False)
    source, frames = frames_from_args(args.source, args, "querying")
    want = config.k
    figure = _QueryFigure(m, args, want, truth) if (args.plot or truth is not None) else None
    out = []
    k = figure.k if figure is not None else want
    report = None
    if args.report is not None:
        from ..maps.figures import MAX_FIGURE_PLACES

        frames, report = _query_report(m, args, frames, want, truth)
        k = max(k, len(m) if len(m) <= MAX_FIGURE_PLACES else want)
    for row, scores, ids, describe_ms, search_ms in query_stream(m, frames, k, config.sequence, backend_name(args),
                                                                 search_params(args)):
        correct = None
        if figure is not None:
            correct = figure.add(row, scores, ids)
        if report is not None:
            report[0].add(row, scores, ids)
        scores, ids = scores[:want], ids[:want]
        hits = [{"id": int(i), "score": float(s), **m.meta(int(i))} for s, i in zip(scores, ids)]
        out.append({**row, "hits": hits, "describe_ms": round(describe_ms, 4), "search_ms": round(search_ms, 4)})
        if correct is not None:
            out[-1]["correct"] = correct  # the top-1 hit is a correct place (--tolerance / --gt-meters)
        if not args.json:
            top = hits[0] if hits else {}
            print(f"{row.get('path') or row.get('frame')}\t{top.get('id')}\t{top.get('score', float('nan')):.4f}\t"
                  f"{top.get('path') or top.get('frame')}")
    if figure is not None:
        figure.finish(source.label)
    if report is not None:
        print(f"wrote {report[0].write(args.report, args.map, source.label, report[1])}", file=sys.stderr)
    if args.json:
        write_json(args.json, {"map": str(args.map), "k": want, "sequence": config.sequence, "queries": out})
        print(f"{len(out)} queries -> {args.json}", file=sys.stderr)
    return 0


def _place_truth(args):
    """Return the ``PlaceTruth`` of the ground-truth options (``TruthConfig``), or None when none is given."""
    truth = config_from_args(TruthConfig, args).check()
    if not truth.given:
        return None
    from ..maps.truth import PlaceTruth

    return PlaceTruth(tolerance=truth.tolerance, meters=truth.gt_meters)


def _query_report(m, args, frames, k: int, truth):
    """Return (frames holding thumbnails, (QueryReport, ThumbWriter)) for ``map query --report``."""
    from ..maps.report import QueryReport, report_frames
    from .outputs import prepare_output_dir

    prepare_output_dir(args.report, "--report")
    frames, thumbs = report_frames(frames, args.report)
    return frames, (QueryReport(m, truth, k), thumbs)


class _QueryFigure:
    """Collect whole score rows and ground truth of a map query for ``--plot`` and the top-1 line."""

    def __init__(self, m, args, k: int, truth):
        from ..maps.figures import MAX_FIGURE_PLACES

        self.m, self.args, self.truth = m, args, truth
        self.whole = bool(args.plot) and len(m) <= MAX_FIGURE_PLACES
        if args.plot and not self.whole:
            print(f"hbvpr: warning: no similarity figure for a map of {len(m)} places (at most {MAX_FIGURE_PLACES})",
                  file=sys.stderr)
        self.k = len(m) if self.whole else k
        self.rows, self.gt, self.top_ok, self.metas = [], [], [], []

    def add(self, meta: dict, scores, ids) -> bool | None:
        """Keep one query's row; return whether its top-1 is correct (None without ground truth)."""
        import numpy as np

        if self.whole:
            self.metas.append(meta)
            row = np.full(len(self.m), np.nan, np.float32)
            row[np.asarray(ids, np.int64)] = scores
            self.rows.append(row)
        if self.truth is not None:
            i = len(self.top_ok)
            if self.whole:
                self.gt.append(self.truth.correct(self.m, i, meta, np.arange(len(self.m))))
            self.top_ok.append(bool(len(ids)) and bool(self.truth.correct(self.m, i, meta, np.asarray(ids[:1]))[0]))
            return self.top_ok[-1]
        return None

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
                                f"{label} against map {self.args.map} ({self.m.identity.get('name')})",
                                self.m, self.metas)
            print(f"wrote {path}", file=sys.stderr)


def run_calibrate(args) -> int:
    from ..maps.calibrate import calibrate_map

    config = config_from_args(CalibrationConfig, args, backend=backend_name(args), params=search_params(args)).check()
    _, frames = frames_from_args(args.source, args, "calibrating")
    result = calibrate_map(args.map, frames, config, config_from_args(TruthConfig, args),
                           searched=lambda m: searched_map(m, args, growing=True))
    print(f"threshold {result['threshold']:.6f}: precision {result['precision']:.4f}, recall {result['recall']:.4f} "
          f"({result['correct']} correct of {result['loops']} loops + {result['replay_false_loops']} replayed false "
          f"loops, {result['with_match']} frames with a match, {result['frames']} frames)")
    print(f"wrote threshold {result['threshold']:.6f} and its calibration into {args.map} "
          "(hbvpr loop --map uses it; map info shows it)")
    if args.json:
        write_json(args.json, result)
    return 0
