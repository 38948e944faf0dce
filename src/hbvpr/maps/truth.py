"""Ground truth of map queries and loop closure: which places are correct for a frame, and run scoring.

:class:`PlaceTruth` says which of a map's places are correct matches of a frame, by one of three rules:

- frame numbers within ``tolerance`` (``|key_f - key_p| <= tolerance``); the key is the last run of digits in
  an image file's stem (Nordland ``images-00010.png`` -> 10, ``1234.jpg`` -> 1234) or a video's / bag's frame
  index. Keys are compared only when the frame and the place are numbered the same way: both by file
  stems, or both by their index in the same stream (same video or bag file name, same topic). A folder
  queried against a video map (stems 17901, ... against frames 0, 1, ...) is an error naming what to use
  instead, never a silent 0 %;
- positions within ``meters`` (``vpr.groundtruth.gt_from_positions``, the rule of ``evaluate --gt-meters``): the
  frame's and the place's ``x``, ``y`` metadata (a ``--meta`` CSV, or a bag's ``--positions-topic``). A frame or
  place without a position is an error, except a bag frame (it has ``stamp_ns``) with no position sample
  within 1 s, which has no ground truth (it matches nothing);
- a ground-truth matrix [n_frames, n_places] (``vpr.groundtruth.load_gt_file``, :func:`truth_for`).

Scoring of a run (:func:`score_run`): a frame is *positive* when its decision score >= threshold (a ``loop``
event); it is correct when its candidate is a correct place. ``precision = correct positives / positives``,
``recall = correct positives / frames that have a correct place among their candidates`` (the places
before the loop's candidate stop, ``maps.loop.candidate_stop``: ``--exclude-recent`` counts only the
stream's own newest places, never a prior map's).

Calibration must also keep frames that have *no* correct place in the map from closing loops (a robot's
first pass), but a calibration traversal usually has a correct place for every frame. So each frame is
also replayed as if its correct places were missing: its *replay score* is the best decision score among
its wrong candidates, and a replay score >= threshold counts as one more false loop. Calibration
(:func:`choose_threshold`) picks, over all thresholds (the frames' scores and replay scores), the one with
the highest recall among those whose precision ``correct / (positives + replay positives)`` is >= the
target (the highest such threshold when several give that recall). ``hbvpr loop --tolerance`` reports the
plain precision.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ConfigError, HbvprError
from .config import CalibrationConfig, TruthConfig

_DIGITS = re.compile(r"(\d+)")
_NO_KEY = -(2**62)
USE_INSTEAD = ("give --gt FILE (frames x places), --gt-meters D (x, y positions on both sides), or "
               "--tolerance on sources numbered the same way (both image folders, or the same video/bag)")


def place_key(meta: dict) -> int | None:
    """Return the frame number of a place/frame metadata row (see the module docstring), or None."""
    if meta.get("path"):
        runs = _DIGITS.findall(Path(meta["path"]).stem)
        return int(runs[-1]) if runs else None
    if meta.get("frame") is not None:
        return int(meta["frame"])
    return None


def numbering(meta: dict) -> str:
    """Return how a row's frame number is counted: ``"file stems"`` or ``"frames of NAME[ TOPIC]"``."""
    if meta.get("path"):
        return "file stems"
    if meta.get("video") is not None:
        topic = meta.get("topic")
        return f"frames of {Path(str(meta['video'])).name}" + (f" {topic}" if topic else "")
    return "no frame numbers"


def _describe(meta: dict) -> str:
    return str(meta.get("path") or f"{meta.get('video')}#{meta.get('frame')}")


def xy_of(meta: dict) -> tuple[float, float] | None:
    """Return the (x, y) metres of a metadata row (``x``/``y`` columns or bag positions), or None."""
    try:
        x, y = float(meta["x"]), float(meta["y"])
    except (KeyError, TypeError, ValueError):
        return None
    return (x, y) if np.isfinite(x) and np.isfinite(y) else None


def _position(meta: dict, what: str) -> tuple[float, float] | None:
    """Return a row's (x, y); None for a bag frame in a position gap; HbvprError when it has no position."""
    xy = xy_of(meta)
    if xy is None and "stamp_ns" not in meta:
        raise HbvprError(f"--gt-meters needs x, y positions on the frames and the map's places, but {what} "
                         f"{_describe(meta)} has none (add them with --meta CSV, or a bag's --positions-topic; "
                         "or use --gt FILE / --tolerance N)")
    return xy


class PlaceTruth:
    """Ground truth by frame numbers within ``tolerance``, positions within ``meters``, or a ``matrix``
    [n_frames, n_places] (a ``vpr.groundtruth.GroundTruth``); see the module docstring."""

    def __init__(self, tolerance: int | None = None, matrix=None, meters: float | None = None):
        if tolerance is None and matrix is None and meters is None:
            raise ConfigError("ground truth needs tolerance, gt_meters or gt", "tolerance", "gt_meters", "gt")
        TruthConfig(tolerance=tolerance, gt_meters=meters).check()  # ConfigError naming the field
        self.tolerance, self.matrix, self.meters = tolerance, matrix, meters
        self._place_keys: list = []
        self._schemes: dict[str, int] = {}
        self._place_scheme: list[int] = []
        self._array: np.ndarray | None = None
        self._scheme_array: np.ndarray | None = None

    def _keys(self, m, n: int) -> np.ndarray:
        """Return the first ``n`` places' keys: int64 [n] frame numbers, or float64 [n, 2] positions (NaN: none)."""
        while len(self._place_keys) < n:
            i = len(self._place_keys)
            meta = m.meta(i)
            if self.meters is not None:
                k = _position(meta, f"map place {i}")
                self._place_keys.append((np.nan, np.nan) if k is None else k)
            else:
                k = place_key(meta)
                self._place_keys.append(_NO_KEY if k is None else k)
                self._place_scheme.append(self._schemes.setdefault(numbering(meta), len(self._schemes)))
        if self._array is None or len(self._array) < n:  # converted once per growth, not per frame
            self._array = np.asarray(self._place_keys, np.float64 if self.meters is not None else np.int64)
            self._scheme_array = np.asarray(self._place_scheme, np.int64)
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
            return self._correct_by_position(m, frame_meta, place_ids, n)
        key = place_key(frame_meta)
        if key is None:
            raise HbvprError(f"no frame number in {_describe(frame_meta)}: {USE_INSTEAD}")
        keys = self._keys(m, n)
        self._check_numbering(m, frame_meta, place_ids)
        return np.abs(keys[place_ids] - key) <= self.tolerance

    def _correct_by_position(self, m, frame_meta: dict, place_ids: np.ndarray, n: int) -> np.ndarray:
        from ..vpr.groundtruth import gt_from_positions

        xy = _position(frame_meta, "frame")
        places = self._keys(m, n)[place_ids] if n else np.zeros((0, 2))
        known = np.isfinite(places).all(axis=1)
        out = np.zeros(len(place_ids), bool)
        if xy is not None and known.any():  # a bag frame in a position gap matches nothing
            out[known] = gt_from_positions(np.asarray([xy]), places[known], self.meters)[0]
        return out

    def _check_numbering(self, m, frame_meta: dict, place_ids: np.ndarray) -> None:
        """Raise HbvprError when some place in ``place_ids`` is numbered another way than the frame."""
        if not len(place_ids):
            return
        scheme = numbering(frame_meta)
        other = self._scheme_array[place_ids] != self._schemes.get(scheme, -1)
        if other.any():
            i = int(place_ids[np.argmax(other)])
            raise HbvprError(f"--tolerance compares frame numbers, but frame {_describe(frame_meta)} is numbered "
                             f"by {scheme} and map place {i} ({_describe(m.meta(i))}) by {numbering(m.meta(i))}: "
                             f"{USE_INSTEAD}")

    def has_match(self, m, frame_index: int, frame_meta: dict, stop: int) -> bool:
        """Return True when some place with id < stop is correct for the frame."""
        return stop > 0 and bool(self.correct(m, frame_index, frame_meta, np.arange(stop)).any())


@dataclass
class Scored:
    """Per-frame arrays of a run: ``score``, ``replay`` float64 (nan = none), ``correct``, ``has_match`` bool."""

    score: np.ndarray
    replay: np.ndarray
    correct: np.ndarray
    has_match: np.ndarray


def score_run(m, truth: PlaceTruth, records) -> Scored:
    """Return the Scored arrays of ``calibrate.run_records`` records.

    A frame has a match when one of its candidates (the places ``id <`` the record's candidate stop) is correct.
    """
    score, replay, correct, has = [], [], [], []
    for i, (meta, ev, stop, top_ids, top_scores) in enumerate(records):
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


def choose_threshold(s: Scored, target_precision: float = CalibrationConfig.precision) -> dict:
    """Return the PR point with the highest recall at precision >= target (see the module docstring)."""
    if not 0.0 < target_precision <= 1.0:
        raise ConfigError(f"precision must be in (0, 1], got {target_precision}", "precision")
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


def truth_for(m, records, tolerance: int | None, gt_file=None, n_places: int | None = None,
              meters: float | None = None) -> PlaceTruth:
    """Return the ground truth of a run: by tolerance or positions (``meters``), or a gt file for frames x the
    map's first ``n_places`` places."""
    if gt_file is None:
        return PlaceTruth(tolerance=tolerance, meters=meters)
    from ..vpr.groundtruth import load_gt_file

    n_places = len(m) if n_places is None else n_places
    query_names = [Path(r[0].get("path") or f"{r[0].get('frame')}").name for r in records]
    ref_names = [Path(m.meta(i).get("path") or f"{m.meta(i).get('frame')}").name for i in range(n_places)]
    gt = load_gt_file(Path(gt_file), query_names, ref_names)
    return PlaceTruth(matrix=gt)
