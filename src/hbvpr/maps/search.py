"""The loop closer's numba part: causal sequence scores over a ring of rows (+ ``numba_threads``, from vpr).

Hamming distances come from the one kernel, ``vpr.hamming``; searches go through ``maps.backends``.

- :func:`causal_sequence_scores`: ``seq[r] = mean_{i < m, i <= r} S_{t-i}[r-i]`` over the last ``m``
  rows (m = min(L, frames seen)); equals ``vpr.sequence.sequence_similarity(S, L, mode="causal")`` row t.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..vpr.hamming import numba_threads

__all__ = ["causal_sequence_scores", "numba_threads"]


@njit(parallel=True, cache=True)
def _sequence_scores(ring, newest, m, n, out):
    length = ring.shape[0]
    n_chunks = max(1, min(64, n // 2048))
    for ch in prange(n_chunks):
        a = n * ch // n_chunks
        e = n * (ch + 1) // n_chunks
        acc = np.zeros(e - a, np.float64)
        for j in range(m):  # oldest frame first, as vpr.sequence sums j = 0 .. L-1
            i = m - 1 - j
            src = ring[(newest - i) % length]
            for r in range(max(a, i), e):  # contiguous: place r of this frame's row is r - i
                acc[r - a] += src[r - i]
        for r in range(a, e):
            out[r] = np.float32(acc[r - a] / min(m, r + 1))


def causal_sequence_scores(ring: np.ndarray, newest: int, m: int, n: int, out: np.ndarray | None = None):
    """Return float32 [n]: causal sequence scores of places [0, n) from the last ``m`` similarity rows.

    ``ring`` float64 [L, capacity]: row ``(newest - i) % L`` holds the (contrast-normalised) similarity row
    of the frame i steps back (i < m).
    ``out[r] = f32((sum_{i=0}^{min(m, r+1)-1} ring[newest - i][r - i]) / min(m, r+1))``, summed in float64
    from the oldest frame to the newest: the arithmetic of ``vpr.sequence`` (causal, velocity 1, no
    contrast), so the scores are bit-identical to ``sequence_similarity(S, L, mode="causal")`` row t.
    """
    out = np.empty(n, np.float32) if out is None else out
    _sequence_scores(ring, int(newest), int(m), int(n), out)
    return out
