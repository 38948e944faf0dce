"""Running a stream through a ``LoopCloser``, scoring its events against ground truth, choosing a threshold.

Ground truth (:class:`PlaceTruth`): a frame's candidate place is correct when their *place keys* are
within ``tolerance`` (``|key_f - key_p| <= tolerance``); the key is the frame number: the last run of
digits in the image file's stem (Nordland ``images-00010.png`` -> 10, ``1234.jpg`` -> 1234) or a video's
frame index. Or by positions: correct when the frame's and the place's ``x``, ``y`` (metres: a ``--meta`` CSV, or
a bag's ``--positions-topic``) are within ``meters`` (``vpr.groundtruth.gt_from_positions``, the rule of
``evaluate --gt-meters``). Or a ground-truth file (``vpr.groundtruth.load_gt_file``) for frames x the map's places.

Scoring: a frame is *positive* when its decision score >= threshold (a ``loop`` event); it is correct
when its candidate is a correct place. ``precision = correct positives / positives``, ``recall =
correct positives / frames that have a correct place among their candidates`` (ids < n - exclude_recent).

Calibration must also keep frames that have *no* correct place in the map from closing loops (a robot's
first pass), but a calibration traversal usually has a correct place for every frame. So each frame is
also replayed as if its correct places were missing: its *replay score* is the best decision score among
its wrong candidates, and a replay score >= threshold counts as one more false loop. Calibration picks,
over all thresholds (the frames' scores and replay scores), the one with the highest recall among those
whose precision ``correct / (positives + replay positives)`` is >= the target (the highest such
threshold when several give that recall). ``hbvpr loop --tolerance`` reports the plain precision.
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
    """Ground truth by place keys within a tolerance, by positions within ``meters`` (the frame's and the
    place's ``x``, ``y`` metadata, ``vpr.groundtruth.gt_from_positions``), or by a matrix [n_frames, n_places]."""

    def __init__(self, tolerance: int | None = None, matrix=None, meters: float | None = None):
        if tolerance is None and matrix is None and meters is None:
            raise HbvprError("ground truth needs --tolerance N, --gt-meters D or --gt FILE")
        if tolerance is not None and tolerance < 0:
            raise HbvprError(f"--tolerance must be >= 0, got {tolerance}")
        if meters is not None and not (np.isfinite(meters) and meters >= 0):
            raise HbvprError(f"--gt-meters must be a distance >= 0, got {meters}")
        self.tolerance, self.matrix, self.meters = tolerance, matrix, meters
        self._place_keys: list = []
        self._array: np.ndarray | None = None

    def _keys(self, m, n: int) -> np.ndarray:
        """Return the first ``n`` places' keys: int64 [n] frame numbers, or float64 [n, 2] positions (NaN: none)."""
        while len(self._place_keys) < n:
            meta = m.meta(len(self._place_keys))
            if self.meters is not None:
                k = _xy(meta)
                self._place_keys.append((np.nan, np.nan) if k is None else k)
            else:
                k = place_key(meta)
                self._place_keys.append(-(2**62) if k is None else k)
        if self._array is None or len(self._array) < n:  # converted once per growth, not per frame
            self._array = np.asarray(self._place_keys, np.float64 if self.meters is not None else np.int64)
        return self._array[:n]

    def correct(self, m, frame_index: int, frame_meta: dict, place_ids: np.ndarray) -> np.ndarray:
        """Return bool [len(place_ids)]: each place is a correct match of the frame."""
        place_ids = np.asarray(place_ids, np.int64)
        if self.matrix is not None:
            ok = place_ids < self.matrix.n_ref
            out = np.zeros(len(place_ids), bool)
            out[ok] = self.matrix.contains(np.full(ok.sum(), frame_index), place_ids[ok])
            return out
        n = int(place_ids.max()) + 1 if len(place_ids) else 0
        if self.meters is not None:
            from ..vpr.groundtruth import gt_from_positions

            xy = _xy(frame_meta)
            places = self._keys(m, n)[place_ids] if n else np.zeros((0, 2))
            known = np.isfinite(places).all(axis=1)
            out = np.zeros(len(place_ids), bool)
            if xy is not None and known.any():  # a frame or place without a position matches nothing
                out[known] = gt_from_positions(np.asarray([xy]), places[known], self.meters)[0]
            return out
        key = place_key(frame_meta)
        if key is None:
            raise HbvprError(f"no frame number in {frame_meta}: use --gt FILE")
        keys = self._keys(m, n)
        return np.abs(keys[place_ids] - key) <= self.tolerance

    def has_match(self, m, frame_index: int, frame_meta: dict, stop: int) -> bool:
        """Return True when some place with id < stop is correct for the frame."""
        return stop > 0 and bool(self.correct(m, frame_index, frame_meta, np.arange(stop)).any())


def _xy(meta: dict) -> tuple[float, float] | None:
    """Return the (x, y) metres of a metadata row (``x``/``y`` columns or bag positions), or None."""
    try:
        x, y = float(meta["x"]), float(meta["y"])
    except (KeyError, TypeError, ValueError):
        return None
    return (x, y) if np.isfinite(x) and np.isfinite(y) else None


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


@dataclass
class Scored:
    """Per-frame arrays of a run: ``score``, ``replay`` float64 (nan = none), ``correct``, ``has_match`` bool."""

    score: np.ndarray
    replay: np.ndarray
    correct: np.ndarray
    has_match: np.ndarray


def score_run(m, truth: PlaceTruth, records, exclude_recent: int) -> Scored:
    """Return the Scored arrays of ``run_records`` records."""
    score, replay, correct, has = [], [], [], []
    for i, (meta, ev, n_before, top_ids, top_scores) in enumerate(records):
        stop = n_before - exclude_recent
        score.append(np.nan if ev.score is None else ev.score)
        correct.append(ev.id is not None and bool(truth.correct(m, i, meta, np.array([ev.id]))[0]))
        has.append(truth.has_match(m, i, meta, stop))
        wrong = ~truth.correct(m, i, meta, top_ids) if len(top_ids) else np.zeros(0, bool)
        replay.append(float(top_scores[wrong].max()) if wrong.any() else np.nan)
    return Scored(np.asarray(score, np.float64), np.asarray(replay, np.float64), np.asarray(correct, bool),
                  np.asarray(has, bool))


def precision_recall(s: Scored, threshold: float, replay: bool = False) -> dict:
    """Return {"threshold", "precision", "recall", "loops", "correct", "with_match", "frames"} at a threshold.

    ``replay``: count replay positives as false loops in the precision (calibration, module docstring).
    """
    pos = np.nan_to_num(s.score, nan=-np.inf) >= threshold
    n_replay = int((np.nan_to_num(s.replay, nan=-np.inf) >= threshold).sum())
    tp = int((pos & s.correct).sum())
    n_pos, n_has = int(pos.sum()), int(s.has_match.sum())
    denominator = n_pos + (n_replay if replay else 0)
    out = {"threshold": float(threshold), "precision": tp / denominator if denominator else 1.0,
           "recall": tp / n_has if n_has else 0.0, "loops": n_pos, "correct": tp, "with_match": n_has,
           "frames": len(s.score)}
    if replay:
        out["replay_false_loops"] = n_replay
    return out


def choose_threshold(s: Scored, target_precision: float = 1.0) -> dict:
    """Return the PR point with the highest recall at precision >= target (see the module docstring)."""
    if not 0.0 < target_precision <= 1.0:
        raise HbvprError(f"--precision must be in (0, 1], got {target_precision}")
    valid = np.isfinite(s.score)
    if not valid.any() or not s.has_match.any():
        raise HbvprError("calibration needs frames with a correct place in the map (check the ground truth)")
    values = np.unique(np.concatenate([s.score[valid], s.replay[np.isfinite(s.replay)]]))[::-1]
    sc = np.sort(s.score[valid])
    ok_sc = np.sort(s.score[valid & s.correct])
    rp = np.sort(s.replay[np.isfinite(s.replay)])
    n_pos = len(sc) - np.searchsorted(sc, values, side="left")  # frames with score >= v
    tp = len(ok_sc) - np.searchsorted(ok_sc, values, side="left")
    n_rep = len(rp) - np.searchsorted(rp, values, side="left")
    denominator = n_pos + n_rep
    precision = np.where(denominator > 0, tp / np.maximum(denominator, 1), 1.0)
    recall = tp / int(s.has_match.sum())
    good = (precision >= target_precision - 1e-12) & (tp > 0)
    if not good.any():
        j = int(np.argmax(np.where(tp > 0, precision, -1.0)))
        raise HbvprError(f"no threshold reaches precision {target_precision} on this traversal (the best is "
                         f"{precision[j]:.4f} at recall {recall[j]:.4f}, threshold {values[j]:.6f}); nothing was "
                         "stored: try a longer --sequence or a lower --precision")
    i = int(np.flatnonzero(good)[np.argmax(recall[good])])
    return precision_recall(s, float(values[i]), replay=True)


@dataclass(frozen=True)
class CalibrationConfig:
    """How ``hbvpr loop`` will run (``sequence``, ``exclude_recent``) and the target ``precision``."""

    precision: float = 1.0
    sequence: int = 1
    exclude_recent: int = 50
    threads: int = 1
    contrast: int | None = None
    backend: str | None = None  # candidate search (maps.backends; None = exact whole rows)
    params: object = None  # maps.backends.SearchParams of the candidate search (None: the backend's defaults)


def run_records(m, frames, threshold: float, config: "CalibrationConfig"):
    """Return [(frame_meta, Event, n_places_before, top ids, top scores)] of a LoopCloser run.

    The frames are added to ``m`` (in memory); the top ``REPLAY_TOP`` candidates by decision score are
    kept per frame for the replay score.
    """
    from .loop import LoopCloser

    closer = LoopCloser(m, threshold=threshold, exclude_recent=config.exclude_recent, sequence=config.sequence,
                        contrast=config.contrast, backend=config.backend, params=config.params,
                        candidates=REPLAY_TOP)
    records = []
    for meta, ev in run_stream(closer, frames):
        top_ids, top_scores = closer.last_candidates(REPLAY_TOP)
        records.append((meta, ev, len(m) - 1, top_ids, top_scores.astype(np.float64)))
    return records


def truth_for(m, records, tolerance: int | None, gt_file=None, n_places: int | None = None,
              meters: float | None = None) -> PlaceTruth:
    """Return the ground truth of a run: by tolerance or positions (``meters``), or a gt file for frames x the
    map's first places."""
    if gt_file is None:
        return PlaceTruth(tolerance=tolerance, meters=meters)
    from ..vpr.groundtruth import load_gt_file

    n_places = len(m) if n_places is None else n_places
    query_names = [Path(r[0].get("path") or f"{r[0].get('frame')}").name for r in records]
    ref_names = [Path(m.meta(i).get("path") or f"{m.meta(i).get('frame')}").name for i in range(n_places)]
    gt = load_gt_file(Path(gt_file), query_names, ref_names)
    return PlaceTruth(matrix=gt)


def calibrate_map(map_path, frames, config: CalibrationConfig, tolerance: int | None = None, gt_file=None,
                  meters: float | None = None) -> dict:
    """Run a calibration traversal like ``hbvpr loop``, choose the threshold, store it in the map file.

    Returns the chosen PR point plus the run settings. The traversal's frames are not kept in the map.
    """
    from .map import Map

    m = Map.open(map_path, threads=config.threads)
    n_places = len(m)
    records = run_records(m, frames, float("inf"), config)
    truth = truth_for(m, records, tolerance, gt_file, n_places, meters)
    scored = score_run(m, truth, records, config.exclude_recent)
    result = choose_threshold(scored, config.precision)
    from .loop import default_contrast

    result.update({"target_precision": config.precision, "sequence": config.sequence,
                   "contrast": default_contrast(config.sequence, config.contrast),
                   "exclude_recent": config.exclude_recent, "tolerance": tolerance, "gt_meters": meters,
                   "gt": str(gt_file) if gt_file else None})
    stored = Map.open(map_path, threads=config.threads)
    stored.set_threshold(result["threshold"], result)
    stored.append_to(map_path)
    return result
