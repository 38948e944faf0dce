"""Running a stream through a ``LoopCloser`` and choosing a loop-closure threshold on a calibration traversal.

:func:`run_records` replays ``hbvpr loop`` on a traversal (the frames join the map in memory only),
keeping each frame's top candidates; :func:`calibrate_map` scores the run against ground truth
(:mod:`hbvpr.maps.truth`: rules, precision/recall, the replayed false loops, the threshold choice) and
stores the chosen threshold with its PR point in the map file.
"""

from __future__ import annotations

import time

import numpy as np

from ..errors import ConfigError
from .config import CalibrationConfig, LoopRunConfig, TruthConfig
from .describe import iter_described
from .truth import choose_threshold, score_run, truth_for

__all__ = ["CalibrationConfig", "calibrate_map", "run_records", "run_stream"]  # CalibrationConfig: maps.config


def run_stream(closer, frames, progress: bool = False):
    """Yield (frame_meta, Event) for every frame of an iterable, describing in batches of the map's model.

    ``Event.latency_ms`` = the frame's share of its batch's describe time + its own search and decision.
    """
    t0 = time.perf_counter()
    for codes, desc, rows in iter_described(closer.map.describer, frames):
        share_ms = (time.perf_counter() - t0) * 1e3 / len(rows)
        for i, row in enumerate(rows):
            floats = desc[i] if closer.map.float_descriptors else None
            ev = closer.step_codes(codes[i], floats, row)
            ev.latency_ms += share_ms
            yield row, ev
        t0 = time.perf_counter()


REPLAY_TOP = 64  # candidates kept per frame for the replay score


def run_records(m, frames, threshold: float, config: LoopRunConfig):
    """Return [(frame_meta, Event, candidate stop, top ids, top scores)] of a LoopCloser run.

    The frames are added to ``m`` (in memory); ``candidate stop``: the frame's candidates are the places
    ``id < stop`` (``loop.candidate_stop``: the prior map's places and the stream's own places older than
    ``exclude_recent``); the top ``REPLAY_TOP`` candidates by decision score are kept per frame for the
    replay score.
    """
    from .loop import LoopCloser, candidate_stop

    closer = LoopCloser(m, threshold=threshold, exclude_recent=config.exclude_recent, sequence=config.sequence,
                        contrast=config.contrast, backend=config.backend, params=config.params,
                        candidates=REPLAY_TOP)
    records = []
    for meta, ev in run_stream(closer, frames):
        top_ids, top_scores = closer.last_candidates(REPLAY_TOP)
        stop_all = candidate_stop(len(m) - 1, closer.n_prior, closer.exclude_recent)
        records.append((meta, ev, stop_all, top_ids, top_scores.astype(np.float64)))
    return records


def calibrate_map(map_path, frames, config: CalibrationConfig, truth: TruthConfig, searched=None) -> dict:
    """Run a calibration traversal like ``hbvpr loop``, choose the threshold, store it in the map file.

    ``config``: the run's settings (``maps.config.CalibrationConfig``), ``truth`` its ground truth (one rule of
    ``maps.config.TruthConfig``). Returns the chosen PR point plus the run settings. The traversal's frames are
    not kept in the map.
    ``searched``: None, or a function of the opened map returning what the run searches instead (e.g. a
    ``backends.remote_view.RemoteMapView`` of it).
    """
    from .map import Map

    if not truth.check().given:
        raise ConfigError("calibration needs ground truth: tolerance, gt_meters or gt", "tolerance", "gt_meters",
                          "gt")
    m = Map.open(map_path, threads=config.threads)
    m = m if searched is None else searched(m)
    n_places = len(m)
    records = run_records(m, frames, float("inf"), config)
    scored = score_run(m, truth_for(m, records, truth.tolerance, truth.gt, n_places, truth.gt_meters), records)
    result = choose_threshold(scored, config.precision)
    result.update({"target_precision": config.precision, "sequence": config.sequence,
                   "contrast": config.contrast_window,
                   "exclude_recent": config.exclude_recent, "tolerance": truth.tolerance,
                   "gt_meters": truth.gt_meters, "gt": str(truth.gt) if truth.gt else None})
    stored = Map.open(map_path, threads=config.threads)
    stored.set_threshold(result["threshold"], result)
    stored.append_to(map_path)
    return result
