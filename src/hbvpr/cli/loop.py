"""`hbvpr loop`: online loop-closure decisions for every frame of a traversal (optionally against a map)."""

from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path

from ..errors import HbvprError
from ..maps.config import LoopConfig, MapBuildConfig, TruthConfig  # no numpy: cheap at parser build
from ..maps.loop_settings import STATUS_HELP
from ._options import add_config_options, config_from_args
from .backendargs import add_backend_arguments, backend_name, search_params, searched_map
from .sourceargs import add_source_arguments, frames_from_args, write_json


def add_parser(sub):
    statuses = "; ".join(f"{k}: {v}" for k, v in STATUS_HELP.items())
    p = sub.add_parser("loop", help="loop-closure decisions (loop / new_place / ...) for each frame of a source",
                       description="Run a LoopCloser over a traversal: each frame is queried against the map "
                                   "(a prior map and/or the frames before it), decided, and added as a new "
                                   f"place whatever its status. Statuses: {statuses}.")
    p.add_argument("source", metavar="SOURCE")
    p.add_argument("--map", type=Path, metavar="MAP", help="prior map to start from (default: an empty map)")
    add_config_options(p, LoopConfig)  # threshold, model, sequence, contrast, exclude_recent, threads
    add_config_options(p, TruthConfig, exclude=("gt",),
                       title="ground truth: also report precision/recall of the loop events (one of)")
    p.add_argument("--save", type=Path, metavar="MAP", help="write the grown map here afterwards")
    p.add_argument("--plot", type=Path, metavar="DIR",
                   help="write loop_events_*.png (score per frame, decisions, threshold) and, when frames carry "
                        "positions, loop_trajectory_*.png (route with loop-closure lines)")
    p.add_argument("--json", type=Path, metavar="FILE", help='write {"events": [...]}, one per frame')
    p.add_argument("--report", type=Path, metavar="DIR",
                   help="write an HTML report (DIR/index.html, offline): decision timeline, trajectory, loop events "
                        "with thumbnails")
    add_backend_arguments(p, "exact: whole rows")
    add_source_arguments(p)
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from ..maps.calibrate import run_records
    from ..maps.truth import PlaceTruth, precision_recall, score_run
    from ..maps.map import Map

    config = config_from_args(LoopConfig, args, backend=backend_name(args), params=search_params(args)).check()
    truth = config_from_args(TruthConfig, args).check()
    if args.map is not None:
        m = Map.open(args.map, threads=config.threads)
        if config.model:
            from ..maps.describe import check_identity, load_describer

            check_identity(m.identity, load_describer(config.model, config.threads), args.map)
    else:
        m = Map.create(config.model or MapBuildConfig.model, threads=config.threads)
    if args.backend == "milvus" and args.map is None:
        raise HbvprError("--backend milvus needs --map MAP: the published map the collection holds")
    m = searched_map(m, args, growing=True)
    threshold = config.threshold if config.threshold is not None else m.threshold
    if threshold is None:
        raise HbvprError("no threshold: give --threshold T or a --map calibrated with hbvpr map calibrate")
    cal = m.calibration or {}
    if config.threshold is None and cal:
        wanted = {"sequence": config.sequence, "contrast": config.contrast_window,
                  "exclude_recent": config.exclude_recent}
        differ = [f"{args.config_flags[k]} {cal.get(k)}" for k, v in wanted.items() if cal.get(k, v) != v]
        if differ:
            raise HbvprError(f"the map's threshold was calibrated with {', '.join(differ)}: run with those "
                             "settings or give --threshold")
    _, frames = frames_from_args(args.source, args, "loop")
    frames, thumbs = _report_frames(args, frames)
    records = run_records(m, frames, threshold, config)
    events = [rec[1].to_json(m) for rec in records]
    counts = Counter(e["status"] for e in events)
    summary = {"frames": len(events), "threshold": threshold, "sequence": config.sequence,
               "contrast": config.contrast_window, "exclude_recent": config.exclude_recent,
               "statuses": dict(counts)}
    scored = None
    if truth.given:
        scored = score_run(m, PlaceTruth(tolerance=truth.tolerance, meters=truth.gt_meters), records)
        summary["accuracy"] = precision_recall(scored, threshold)
    if args.plot:
        from ..maps.figures import loop_figures

        for path in loop_figures(m, records, threshold, args.plot, Path(str(args.source)).name,
                                 None if scored is None else scored.correct):
            print(f"wrote {path}", file=sys.stderr)
    _write_report(args, m, records, summary, scored, thumbs)
    print(format_summary(counts, len(events), threshold))
    if "accuracy" in summary:
        a = summary["accuracy"]
        print(f"precision {a['precision']:.4f}, recall {a['recall']:.4f} ({a['correct']} correct of {a['loops']} "
              f"loops; {a['with_match']} frames with a match)")
    if args.save:
        m.save(args.save)
    if args.json:
        write_json(args.json, {"summary": summary, "events": events})
        print(f"{len(events)} events -> {args.json}", file=sys.stderr)
    return 0


_STATUS_WORDS = {"loop": "loop", "inconsistent": "inconsistent", "too_recent": "too recent",
                 "low_score": "low score", "new_place": "no candidate (new_place)"}


def format_summary(counts, n_frames: int, threshold: float) -> str:
    """Return the one-line status count of a run, e.g. ``42 frames: loop 30, low score 2, no candidate
    (new_place) 10; every frame was added as a place (threshold 0.5)``."""
    parts = [f"{_STATUS_WORDS.get(k, k)} {counts[k]}" for k in _STATUS_WORDS if counts.get(k)]
    return (f"{n_frames} frames: {', '.join(parts) or 'none'}; every frame was added as a place "
            f"(threshold {threshold:.6f})")


def _report_frames(args, frames):
    """Return (frames holding thumbnails of file-less frames, ThumbWriter) for --report, else (frames, None)."""
    if args.report is None:
        return frames, None
    from ..maps.report import report_frames
    from .outputs import prepare_output_dir

    prepare_output_dir(args.report, "--report")
    return report_frames(frames, args.report)


def _write_report(args, m, records, summary: dict, scored, thumbs) -> None:
    """Write the --report page of a run (nothing without --report)."""
    if args.report is None:
        return
    from ..maps.report import loop_report

    page = loop_report(args.report, m, records, summary, Path(str(args.source)).name,
                       None if scored is None else scored.correct, thumbs)
    print(f"wrote {page}", file=sys.stderr)
