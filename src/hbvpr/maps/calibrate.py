"""Running a stream through a ``LoopCloser``, scoring its events against ground truth, choosing a threshold.

Ground truth (:class:`PlaceTruth`): a frame's candidate place is correct when their *place keys* are
within ``tolerance`` (``|key_f - key_p| <= tolerance``); the key is the frame number: the last run of
digits in the image file's stem (Nordland ``images-00010.png`` -> 10, ``1234.jpg`` -> 1234) or a video's
frame index. Or a ground-truth file (``vpr.groundtruth.load_gt_file``) for frames x the map's places.

Scoring: a frame is *positive* when its decision score >= threshold (a ``loop`` event); it is correct
when its candidate is a correct place. ``precision = correct positives / positives``, ``recall =
correct positives / frames that have a correct place among their candidates`` (ids < n - exclude_recent).
Calibration picks, over all thresholds (the frames' own scores), the one with the highest recall among
those with precision >= the target (the highest such threshold when several give that recall).
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import HbvprError
from .describe import iter_described

_DIGITS = re.compile(r"(\d+)")


def place_key(meta: dict) -> int | None:
    """Return the frame number of a place/frame metadata row (see the module docstring), or None."""
    if meta.get("path"):
        runs = _DIGITS.findall(Path(meta["path"]).stem)
        return int(runs[-1]) if runs else None
    if meta.get("frame") is not None:
        return int(meta["frame"])
    return None


class PlaceTruth:
    """Ground truth by place keys within a tolerance, or by a matrix [n_frames, n_places] (``matrix``)."""

    def __init__(self, tolerance: int | None = None, matrix=None):
        if tolerance is None and matrix is None:
            raise HbvprError("ground truth needs --tolerance N or --gt FILE")
        if tolerance is not None and tolerance < 0:
            raise HbvprError(f"--tolerance must be >= 0, got {tolerance}")
        self.tolerance, self.matrix = tolerance, matrix
        self._place_keys: list = []

    def _keys(self, m, n: int) -> np.ndarray:
        while len(self._place_keys) < n:
            k = place_key(m.meta(len(self._place_keys)))
            self._place_keys.append(-(2**62) if k is None else k)
        return np.asarray(self._place_keys[:n], np.int64)

    def correct(self, m, frame_index: int, frame_meta: dict, place_ids: np.ndarray) -> np.ndarray:
        """Return bool [len(place_ids)]: each place is a correct match of the frame."""
        place_ids = np.asarray(place_ids, np.int64)
        if self.matrix is not None:
            ok = place_ids < self.matrix.n_ref
            out = np.zeros(len(place_ids), bool)
            out[ok] = self.matrix.contains(np.full(ok.sum(), frame_index), place_ids[ok])
            return out
        key = place_key(frame_meta)
        if key is None:
            raise HbvprError(f"no frame number in {frame_meta}: use --gt FILE")
        keys = self._keys(m, int(place_ids.max()) + 1 if len(place_ids) else 0)
        return np.abs(keys[place_ids] - key) <= self.tolerance

    def has_match(self, m, frame_index: int, frame_meta: dict, stop: int) -> bool:
        """Return True when some place with id < stop is correct for the frame."""
        return stop > 0 and bool(self.correct(m, frame_index, frame_meta, np.arange(stop)).any())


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


@dataclass
class Scored:
    """Per-frame arrays of a run: ``score`` float64 (nan = no candidate), ``correct``, ``has_match`` bool."""

    score: np.ndarray
    correct: np.ndarray
    has_match: np.ndarray


def score_run(m, truth: PlaceTruth, records, exclude_recent: int) -> Scored:
    """Return the Scored arrays of (frame_meta, Event, n_places_before) records."""
    score, correct, has = [], [], []
    for i, (meta, ev, n_before) in enumerate(records):
        stop = n_before - exclude_recent
        score.append(np.nan if ev.score is None else ev.score)
        correct.append(ev.id is not None and bool(truth.correct(m, i, meta, np.array([ev.id]))[0]))
        has.append(truth.has_match(m, i, meta, stop))
    return Scored(np.asarray(score, np.float64), np.asarray(correct, bool), np.asarray(has, bool))


def precision_recall(s: Scored, threshold: float) -> dict:
    """Return {"threshold", "precision", "recall", "loops", "correct", "with_match", "frames"} at a threshold."""
    pos = np.nan_to_num(s.score, nan=-np.inf) >= threshold
    tp = int((pos & s.correct).sum())
    n_pos, n_has = int(pos.sum()), int(s.has_match.sum())
    return {"threshold": float(threshold), "precision": tp / n_pos if n_pos else 1.0,
            "recall": tp / n_has if n_has else 0.0, "loops": n_pos, "correct": tp, "with_match": n_has,
            "frames": len(s.score)}


def choose_threshold(s: Scored, target_precision: float = 1.0) -> dict:
    """Return the PR point with the highest recall at precision >= target (see the module docstring)."""
    if not 0.0 < target_precision <= 1.0:
        raise HbvprError(f"--precision must be in (0, 1], got {target_precision}")
    valid = np.isfinite(s.score)
    if not valid.any() or not s.has_match.any():
        raise HbvprError("calibration needs frames with a correct place in the map (check the ground truth)")
    values = np.unique(s.score[valid])[::-1]  # candidate thresholds, high to low
    order = np.argsort(-s.score[valid], kind="stable")
    sc, ok = s.score[valid][order], s.correct[valid][order]
    tp = np.cumsum(ok)
    # at threshold v, positives are the frames with score >= v: the prefix up to the last index of v
    ends = np.searchsorted(-sc, -values, side="right")
    precision = tp[ends - 1] / ends
    recall = tp[ends - 1] / int(s.has_match.sum())
    good = precision >= target_precision - 1e-12
    if not good.any():
        best = precision_recall(s, float(values[0]) + 1e-6)
        best["note"] = f"no threshold reaches precision {target_precision}: none accepted"
        return best
    i = int(np.flatnonzero(good)[np.argmax(recall[good])])
    return precision_recall(s, float(values[i]))


@dataclass(frozen=True)
class CalibrationConfig:
    """How ``hbvpr loop`` will run (``sequence``, ``exclude_recent``) and the target ``precision``."""

    precision: float = 1.0
    sequence: int = 1
    exclude_recent: int = 50
    threads: int = 1


def run_records(m, frames, threshold: float, sequence: int, exclude_recent: int, progress: bool = False):
    """Return [(frame_meta, Event, n_places_before)] of a LoopCloser run (frames added to ``m`` in memory)."""
    from .loop import LoopCloser

    closer = LoopCloser(m, threshold=threshold, exclude_recent=exclude_recent, sequence=sequence)
    records = []
    for meta, ev in run_stream(closer, frames, progress):
        records.append((meta, ev, len(m) - 1))
    return records


def truth_for(m, records, tolerance: int | None, gt_file=None, n_places: int | None = None) -> PlaceTruth:
    """Return the ground truth of a run: by tolerance, or a gt file for frames x the map's first places."""
    if gt_file is None:
        return PlaceTruth(tolerance=tolerance)
    from ..vpr.groundtruth import load_gt_file

    n_places = len(m) if n_places is None else n_places
    query_names = [Path(r[0].get("path") or f"{r[0].get('frame')}").name for r in records]
    ref_names = [Path(m.meta(i).get("path") or f"{m.meta(i).get('frame')}").name for i in range(n_places)]
    gt = load_gt_file(Path(gt_file), query_names, ref_names)
    return PlaceTruth(matrix=gt)


def calibrate_map(map_path, frames, config: CalibrationConfig, tolerance: int | None = None, gt_file=None) -> dict:
    """Run a calibration traversal like ``hbvpr loop``, choose the threshold, store it in the map file.

    Returns the chosen PR point plus the run settings. The traversal's frames are not kept in the map.
    """
    from .map import Map

    m = Map.open(map_path, threads=config.threads)
    n_places = len(m)
    records = run_records(m, frames, float("inf"), config.sequence, config.exclude_recent)
    truth = truth_for(m, records, tolerance, gt_file, n_places)
    scored = score_run(m, truth, records, config.exclude_recent)
    result = choose_threshold(scored, config.precision)
    result.update({"target_precision": config.precision, "sequence": config.sequence,
                   "exclude_recent": config.exclude_recent, "tolerance": tolerance,
                   "gt": str(gt_file) if gt_file else None})
    stored = Map.open(map_path, threads=config.threads)
    stored.set_threshold(result["threshold"], result)
    stored.append_to(map_path)
    return result
