"""``LoopCloser``: one call per camera frame that queries the map, decides, and adds the frame.

Per step (frame t; the map holds n places before it is added):

1. ``S_t[r] = 1 - 2 * hamming(frame, place r) / D`` for every place r < n (``search.py``);
2. ``C_t`` = SeqSLAM's local contrast normalisation of the row over ``contrast`` = R places
   (``vpr.sequence.contrast_normalise``; windows clipped at the ends of the map as it is at step t;
   R is capped at n while the map is smaller), or ``C_t = S_t`` without contrast;
3. decision score ``D_t = C_t`` (``sequence=1``) or the causal sequence score of the last L frames
   ``D_t[r] = mean_{i < m, i <= r} C_{t-i}[r-i]``, m = min(L, t+1) (= row t of
   ``vpr.sequence.sequence_similarity(S, L, mode="causal", contrast=R)`` for a map that does not grow;
   for a growing map, of the rows as they were at each step); rows are kept in a ring of L rows;
4. candidates are the places ``m - 1 <= id < stop`` (every candidate's score averages the same m frames:
   places near the map's start would otherwise be scored on fewer, noisier frames), where
   ``stop = max(n_prior, n - exclude_recent)`` (:func:`candidate_stop`): only the newest ``exclude_recent``
   places *this stream added* are too recent; the ``n_prior`` places the map held when the LoopCloser was
   made (a prior map) are old whatever their number;
   ``best`` = argmax of D over them (ties: lowest id); status, in this order:

   - ``new_place`` ("no candidate"): no place can be a candidate: none is old enough (start of a stream /
     empty map), or fewer than L frames have been seen (a sequence decision needs the whole window:
     scores over fewer frames are noisier and would pass a threshold calibrated on full windows). Every
     frame is added as a place whatever its status: ``new_place`` does not count stored places;
   - ``loop``: ``D_t[best] >= threshold``;
   - ``inconsistent``: (sequence > 1) some candidate's single-image score reaches the threshold but no
     candidate's sequence score does: the frames before do not confirm it;
   - ``too_recent``: only places within the last ``exclude_recent`` reach the threshold;
   - ``low_score``: no place reaches it;
5. the frame is added to the map as a new place (``add=True``, the default), whatever the status.

``Event.score`` is ``D_t[best]`` (None for ``new_place``), ``Event.id`` the candidate ``best``.

Candidate search: by default (``backend`` None or "exact") step 1 computes the whole row with the one
Hamming kernel (the sequence score and the contrast need whole rows). With another backend
(``maps.backends``, e.g. "twostage", "faiss-ivf", "milvus"; ``sequence = 1`` and no contrast only) the
frame's ``candidates + exclude_recent`` nearest places come from ``Map.search``: that list holds the best
place below ``n - exclude_recent`` and, when one reaches the threshold, the best recent one, so an exact
backend gives the same events as the whole row (an approximate one may miss places).
``contrast`` default: 10 (SeqSLAM's R, ``config.CONTRAST_WITH_SEQUENCE``) with ``sequence > 1``, none with
``sequence = 1``; 0 = none. The defaults of ``exclude_recent``, ``sequence`` and ``contrast`` are the fields of
``config.LoopRunConfig``; a bad value raises ``ConfigError`` naming the field.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import ConfigError, HbvprError
from ..vpr.describers.base import input_shape
from .describe import frame_meta, pack_codes, as_rgb, describe_batch
from . import search

from .config import LoopRunConfig, check_contrast
from ..vpr.hamming import similarity_from_distance


def candidate_stop(n: int, n_prior: int, exclude_recent: int) -> int:
    """Return the end (exclusive) of the candidates in a map of ``n`` places: ``max(min(n_prior, n), n - exclude_recent)``."""
    return max(min(n_prior, n), n - exclude_recent)


@dataclass
class Event:
    """One decision: ``status``, candidate place ``id`` (None if none), ``score``, ``latency_ms``, ``frame`` meta."""

    status: str
    id: int | None
    score: float | None
    latency_ms: float
    single_score: float | None = None
    frame: dict = field(default_factory=dict)

    def to_json(self, m=None) -> dict:
        """Return the JSON event: frame path (or video + frame), status, score, id/match_path for a loop."""
        out = dict(self.frame)
        out.update({"status": self.status, "score": self.score, "latency_ms": round(self.latency_ms, 4)})
        if self.status == "loop":
            out["id"] = self.id
            if m is not None:
                meta = m.meta(self.id)
                out["match_path"] = meta.get("path") or f"{meta.get('video')}#{meta.get('frame')}"
        elif self.id is not None:
            out["candidate"] = self.id
        return out


class LoopCloser:
    """Online loop-closure decisions against a map (see the module docstring).

    ``threshold``: the decision threshold (None: the map's stored, calibrated value); ``exclude_recent``:
    the newest places added by this LoopCloser that are never candidates (``candidate_stop``);
    ``sequence``: length L of the causal sequence score.
    """

    def __init__(self, m, threshold: float | None = None, exclude_recent: int = LoopRunConfig.exclude_recent,
                 sequence: int = LoopRunConfig.sequence, add: bool = True,
                 contrast: int | None = LoopRunConfig.contrast, backend: str | None = None, params=None,
                 candidates: int = 64):
        if threshold is None:
            threshold = m.threshold
        if threshold is None:
            raise ConfigError("give threshold: the map holds no calibrated one (hbvpr map calibrate)", "threshold")
        run = LoopRunConfig(sequence=sequence, contrast=contrast, exclude_recent=exclude_recent).check()
        self.map, self.threshold = m, float(threshold)
        self.exclude_recent, self.sequence, self.add = int(exclude_recent), int(sequence), bool(add)
        self.contrast = run.contrast_window
        self.n_prior = len(m)  # places of a prior map: never "recent"
        self.backend = None if backend in (None, "exact") else str(backend)
        if self.backend is not None and (self.sequence > 1 or self.contrast is not None):
            raise HbvprError(f"backend {self.backend!r}: the sequence score and the contrast need whole "
                             "similarity rows, which only the exact backend computes: use sequence 1 "
                             "without contrast, or the exact backend")
        self.params, self.candidates = params, max(1, int(candidates))
        self._last_ids, self._last_top = np.zeros(0, np.int64), np.zeros(0, np.float32)
        self._ring = np.zeros((self.sequence, 0), np.float64)
        self._dist = np.zeros(0, np.int32)
        self._seq = np.zeros(0, np.float32)
        self._seen = 0
        self._batch = None
        self.last_scores, self.last_lo, self.last_stop = np.zeros(0, np.float32), 0, 0

    def _grow(self, n: int) -> None:
        if n > self._ring.shape[1]:
            cap = max(n, 2 * self._ring.shape[1], 1024)
            ring = np.zeros((self.sequence, cap), np.float64)
            ring[:, : self._ring.shape[1]] = self._ring
            self._ring, self._dist, self._seq = ring, np.empty(cap, np.int32), np.empty(cap, np.float32)

    def step(self, frame, add: bool | None = None) -> Event:
        """Describe one frame (Frame, path or RGB uint8 array), decide, and add it; return the Event."""
        t0 = time.perf_counter()
        describer = self.map.describer
        if self._batch is None:
            self._batch = np.empty((1, *input_shape(describer)), np.float32)
        desc = describe_batch(describer, [as_rgb(frame)], self._batch)
        codes = pack_codes(desc)
        return self.step_codes(codes[0], desc[0] if self.map.float_descriptors else None, frame_meta(frame, 0),
                               add=add, t0=t0)

    def step_codes(self, code_bits: np.ndarray, floats=None, meta: dict | None = None, add: bool | None = None,
                   t0: float | None = None) -> Event:
        """Decide for one packed code uint8 [W] (the part of ``step`` after describing)."""
        t0 = time.perf_counter() if t0 is None else t0
        m = self.map
        n = len(m)
        if self.backend is not None:
            return self._step_backend(code_bits, floats, meta, add, t0)
        self._grow(n)
        slot = self._seen % self.sequence
        single = similarity_from_distance(m.hamming_row(code_bits, n, self._dist), m.n_bits)
        with search.numba_threads(m.threads):
            self._ring[slot, :n] = contrast_row(single, self.contrast)
        self._seen += 1
        window = min(self.sequence, self._seen)
        if self.sequence > 1:
            with search.numba_threads(m.threads):
                scores = search.causal_sequence_scores(self._ring, slot, window, n, self._seq)
        else:
            scores = self._seq[:n]
            scores[...] = self._ring[slot, :n]
        event = self._decide(scores, self._ring[slot, :n], n, window - 1, window < self.sequence)
        if self.add if add is None else add:
            m.add_codes(code_bits[None, :], None if floats is None else floats[None, :], [meta or {}])
        event.latency_ms = (time.perf_counter() - t0) * 1e3
        event.frame = dict(meta or {})
        return event

    def _step_backend(self, code_bits, floats, meta, add, t0) -> Event:
        """``step_codes`` with the candidates from the backend (sequence 1, no contrast; module docstring)."""
        m = self.map
        n = len(m)
        stop = candidate_stop(n, self.n_prior, self.exclude_recent)
        self.last_scores, self.last_lo, self.last_stop = np.zeros(0, np.float32), 0, max(0, stop)
        if stop <= 0:
            event = Event("new_place", None, None, 0.0, None)
            self._last_ids, self._last_top = np.zeros(0, np.int64), np.zeros(0, np.float32)
        else:
            ids, dist = m.search(code_bits[None, :], self.candidates + n - stop, backend=self.backend,
                                 params=self.params)
            ids, dist = ids[0], dist[0]
            found = ids >= 0
            scores = similarity_from_distance(dist[found], m.n_bits)
            ids = ids[found]
            below = ids < stop
            self._last_ids, self._last_top = ids[below], scores[below]
            event = self._decide_from_list(ids, scores, stop)
        if self.add if add is None else add:
            m.add_codes(code_bits[None, :], None if floats is None else floats[None, :], [meta or {}])
        event.latency_ms = (time.perf_counter() - t0) * 1e3
        event.frame = dict(meta or {})
        return event

    def _decide_from_list(self, ids: np.ndarray, scores: np.ndarray, stop: int) -> Event:
        below = ids < stop
        if not below.any():  # an approximate backend found no old-enough place
            return Event("low_score", None, None, 0.0, None)
        best = int(np.flatnonzero(below)[0])  # the list is best first, ties to the lower id
        score = float(scores[best])
        if score >= self.threshold:
            status = "loop"
        elif (~below).any() and float(scores[~below].max()) >= self.threshold:
            status = "too_recent"
        else:
            status = "low_score"
        return Event(status, int(ids[best]), score, 0.0, score)

    def last_candidates(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Return (ids int64 [k'], scores float32 [k']) of the last step's best candidates, best first.

        Candidates are places ``last_lo <= id < last_stop``; ties to the lower id. With a backend other
        than exact, at most ``candidates`` of them (those the backend returned).
        """
        if self.backend is not None:
            return self._last_ids[:k], self._last_top[:k]
        from .query import topk_indices

        cand = self.last_scores[self.last_lo : self.last_stop]
        top = topk_indices(cand, k)
        return top + self.last_lo, cand[top]

    def _decide(self, scores: np.ndarray, single: np.ndarray, n: int, lo: int, filling: bool) -> Event:
        thr = self.threshold
        stop = lo if filling else candidate_stop(n, self.n_prior, self.exclude_recent)
        self.last_scores, self.last_lo, self.last_stop = scores, lo, max(lo, stop)
        if stop <= lo:
            return Event("new_place", None, None, 0.0, None)
        best = lo + int(np.argmax(scores[lo:stop]))
        score = float(scores[best])
        single_best = float(single[lo:stop].max())
        if score >= thr:
            status = "loop"
        elif self.sequence > 1 and single_best >= thr:
            status = "inconsistent"
        elif n > stop and float(scores[stop:n].max()) >= thr:
            status = "too_recent"
        else:
            status = "low_score"
        return Event(status, best, score, 0.0, single_best)

    def reset_sequence(self) -> None:
        """Forget the frames before (e.g. after a jump in the stream): the next step starts a new sequence."""
        self._seen = 0


default_contrast = check_contrast  # the contrast window of (sequence, contrast): config.check_contrast


def contrast_row(single: np.ndarray, contrast: int | None) -> np.ndarray:
    """Return float64 [n]: the contrast-normalised row (``vpr.sequence.contrast_normalise``), R capped at n."""
    if contrast is None or len(single) == 0:
        return single.astype(np.float64)
    if len(single) < 2:
        return np.zeros(len(single), np.float64)
    from ..vpr.sequence import contrast_normalise

    return contrast_normalise(single[None, :], min(contrast, len(single)))[0]
