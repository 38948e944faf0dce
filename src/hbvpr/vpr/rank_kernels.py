"""Numba kernel for the ranks of ground-truth pairs (Precision@N), imported lazily by ``metrics``."""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True, parallel=True)
def pair_ranks_capped(similarity, rows, cols, cap):
    """Return int64 [n_pairs]: rank of ``similarity[rows[i], cols[i]]`` in its row, capped at ``cap``.

    rank = #(S[q] > S[q, r]) + #(S[q] == S[q, r] and index < r) (score descending, index ascending);
    the row scan stops once the count reaches ``cap``, so pairs far down the ranking cost ~cap reads.
    """
    n = rows.shape[0]
    out = np.empty(n, dtype=np.int64)
    for i in prange(n):
        q = rows[i]
        r = cols[i]
        v = similarity[q, r]
        count = 0
        for j in range(similarity.shape[1]):
            s = similarity[q, j]
            if s > v or (s == v and j < r):
                count += 1
                if count >= cap:
                    break
        out[i] = count
    return out
