"""Sequence matching (SeqSLAM-style) on any single-image similarity [n_query, n_ref], causal or centred.

Milford & Wyeth, "SeqSLAM: Visual route-based navigation for sunny summer days and stormy winter nights",
ICRA 2012; the details follow OpenSeqSLAM (Suenderhauf 2013): ``doContrastEnhancement.m``,
``doFindMatches.m``. Query and reference lists must be in traversal order along a route.

**Contrast normalisation** (``contrast=R``, integer 2 <= R <= n_ref; SeqSLAM's local contrast
enhancement, done per query row over references): with h = R // 2 and the window
``W(r) = [max(0, r - h), min(n_ref - 1, r + h)]`` (2h + 1 references, clipped at the map ends)::

    mu = mean_{r' in W(r)} S[q, r'],   sd = sqrt(sum_{r' in W(r)} (S[q, r'] - mu)^2 / (|W(r)| - 1))
    C[q, r] = (S[q, r] - mu) / sd

(sample std, as MATLAB's ``std``; float64, one pass of sums shifted by S[q, r]). A window that is constant
up to rounding -- sum_{W(r)} (S[q, r'] - mu)^2 <= 1e-20 * |W(r)| * mu^2 -- gives C = 0. Without ``contrast``, C = S.
OpenSeqSLAM works on distances and subtracts the global minimum afterwards; on similarities the z-score
is the same up to sign, and the constant shift (not causal) is left out: it moves every score of the
final matrix by one constant and changes no metric.

**Sequence score**. ``length`` = L query frames per trajectory; the anchor a = L - 1 (``causal``: the
query is the last frame) or a = L // 2 (``centred``: a window around the query, the original's offline
form; for even L one more past than future frame). For a velocity v (references per query frame) the
trajectory through (q, r) visits query q - a + j and reference r + d_v(j), j = 0 .. L-1, with SeqSLAM's
rounding of the reference offset from the trajectory start, ``floor(j * v)``::

    d_v(j) = floor(j * v + 1e-9) - floor(a * v + 1e-9)          (so d_v(a) = 0)
    S_seq[q, r] = max_v  mean_{j in J(q, r, v)}  C[q - a + j, r + d_v(j)]

where J keeps the j with 0 <= q - a + j < n_query and 0 <= r + d_v(j) < n_ref. **Edges**: queries with
fewer than a past (or L - 1 - a future) frames use the frames they have, and trajectories that leave
the map at either end average the terms inside it (OpenSeqSLAM instead leaves the first and last ds/2
queries unmatched and gives an infinite cost to trajectories running past the last reference). j = a is
always in J, so every score is defined. The 1e-9 guards products such as 0.57 * 100 that land a hair
below an integer in binary floating point. ``mode="causal"`` uses queries q - L + 1 .. q only, so the
score of row q never depends on a later query (the online loop closer uses :class:`OnlineSequence`,
which gives bit-identical rows).

Cost O(n_query * n_ref * L * n_velocities) as shifted row adds in numba, rows split over threads; the
arithmetic is float64 (sums in order j = 0 .. L-1), the result float32.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from ..errors import ConfigError, HbvprError
from .matching import Matches, TileMatches
from .sequence_settings import DEFAULT_MODE, DEFAULT_VELOCITIES, SEQUENCE_MODES

_MODE_ALIASES = {"causal": "causal", "centred": "centred", "centered": "centred"}
VELOCITY_EPS = 1e-9


@dataclass(frozen=True)
class SequenceConfig:
    """A validated sequence step: ``length`` frames, ``mode``, ``contrast`` window R (or None), ``velocities``."""

    length: int
    mode: str = DEFAULT_MODE
    contrast: int | None = None
    velocities: tuple[float, ...] = DEFAULT_VELOCITIES

    @property
    def anchor(self) -> int:
        """Return the query's position a in its window (L - 1 causal, L // 2 centred)."""
        return self.length - 1 if self.mode == "causal" else self.length // 2

    def as_dict(self) -> dict:
        """Return {"length", "mode", "contrast", "velocities"} (JSON-able)."""
        return {"length": self.length, "mode": self.mode, "contrast": self.contrast,
                "velocities": list(self.velocities)}

    def shifts(self) -> np.ndarray:
        """Return int64 [n_velocities, length]: reference offsets d_v(j) (module docstring)."""
        a = self.anchor
        out = np.empty((len(self.velocities), self.length), np.int64)
        for i, v in enumerate(self.velocities):
            base = math.floor(a * v + VELOCITY_EPS)
            out[i] = [math.floor(j * v + VELOCITY_EPS) - base for j in range(self.length)]
        return out


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def sequence_config(length, *, mode: str = DEFAULT_MODE, contrast=None, velocities=DEFAULT_VELOCITIES,
                    n_ref: int | None = None) -> SequenceConfig:
    """Return a validated :class:`SequenceConfig`; raise HbvprError naming the bad argument.

    ``length``: integer >= 1; ``mode``: "causal" | "centred" ("centered" accepted); ``contrast``: None or an
    integer 2 <= R (<= ``n_ref`` when given); ``velocities``: non-empty, finite, > 0 (a comma-separated
    string is accepted).
    """
    if not _is_int(length) or int(length) < 1:
        raise HbvprError(f"sequence length must be an integer >= 1 (frames per sequence), got {length!r}")
    key = _MODE_ALIASES.get(str(mode).lower()) if isinstance(mode, str) else None
    if key is None:
        raise HbvprError(f"unknown sequence mode {mode!r} (choose from {', '.join(SEQUENCE_MODES)})")
    if contrast is not None:
        if not _is_int(contrast) or int(contrast) < 2:
            raise HbvprError(f"contrast window must be an integer >= 2 (references), got {contrast!r}")
        if n_ref is not None and int(contrast) > n_ref:
            raise HbvprError(f"contrast window {int(contrast)} is larger than the map ({n_ref} references)")
        contrast = int(contrast)
    if isinstance(velocities, str):
        try:
            velocities = [float(t) for t in velocities.split(",") if t.strip()]
        except ValueError:
            raise HbvprError(f"velocities must be comma-separated numbers, got {velocities!r}") from None
    try:
        vel = tuple(float(v) for v in np.atleast_1d(np.asarray(velocities, dtype=np.float64)))
    except (TypeError, ValueError):
        raise HbvprError(f"velocities must be numbers, got {velocities!r}") from None
    if not vel or not all(math.isfinite(v) and v > 0 for v in vel):
        raise HbvprError(f"velocities must be finite and > 0 (references per query frame), got {velocities!r}")
    return SequenceConfig(int(length), key, contrast, vel)


def _check_similarity(S) -> np.ndarray:
    s = np.asarray(S)
    if s.ndim != 2 or s.shape[0] == 0 or s.shape[1] == 0:
        raise HbvprError(f"similarity must be a non-empty 2-D array [n_query, n_ref], got shape {s.shape}")
    if s.dtype.kind not in "fiu":
        raise HbvprError(f"similarity must be numeric, got dtype {s.dtype}")
    if not np.all(np.isfinite(s)):
        raise HbvprError("similarity contains NaN or infinite values")
    return s


@njit(parallel=True, cache=True)
def _contrast_kernel(S, col0, n_ref, half, c_lo, c_hi, out):  # pragma: no cover - numba
    """Write out[i, c - c_lo] = C of global column c (module docstring) for rows i of the tile S.

    ``S`` float64 [rows, cols]: global columns col0 .. col0 + cols - 1, which must hold every window
    column of c_lo .. c_hi - 1; ``out`` float64 [rows, c_hi - c_lo]. One pass of shifted sums about the
    window's own centre value K = S[i, c] (the shifted-data variance: with d = S - K, mu = K + sum d / n,
    sum (S - mu)^2 = sum d^2 - (sum d)^2 / n), offsets in ascending order, so a value depends only on its
    window, never on the tile, and a constant window gives exactly 0.
    """
    rows = S.shape[0]
    width = c_hi - c_lo
    n_chunks = min(rows, 64)
    for ch in prange(n_chunks):
        s1 = np.empty(width, np.float64)
        s2 = np.empty(width, np.float64)
        cnt = np.empty(width, np.float64)
        for k in range(width):
            c = c_lo + k
            cnt[k] = min(n_ref - 1, c + half) - max(0, c - half) + 1
        for i in range(rows * ch // n_chunks, rows * (ch + 1) // n_chunks):
            s1[:] = 0.0
            s2[:] = 0.0
            centre = S[i, c_lo - col0:c_hi - col0]
            for o in range(-half, half + 1):
                lo = max(c_lo, -o)
                hi = min(c_hi, n_ref - o)
                a1 = s1[lo - c_lo:hi - c_lo]
                a2 = s2[lo - c_lo:hi - c_lo]
                kc = centre[lo - c_lo:hi - c_lo]
                src = S[i, lo + o - col0:hi + o - col0]
                for k in range(hi - lo):
                    d = src[k] - kc[k]
                    a1[k] += d
                    a2[k] += d * d
            dst = out[i]
            for k in range(width):
                n = cnt[k]
                m = s1[k] / n  # mean - K
                ss = s2[k] - s1[k] * m
                mu = centre[k] + m
                if n < 2.0 or ss <= 1e-20 * n * mu * mu:
                    dst[k] = 0.0
                else:
                    dst[k] = -m / math.sqrt(ss / (n - 1.0))


@njit(parallel=True, cache=True)
def _sequence_kernel(C, row0, col0, n_query, n_ref, q_lo, q_hi, r_lo, r_hi, anchor, shifts, out):  # pragma: no cover
    """Write out[q - q_lo, r - r_lo] = S_seq[q, r] (module docstring) for q_lo <= q < q_hi, r_lo <= r < r_hi.

    ``C`` float64 [rows, cols]: contrast values of global rows row0.. and columns col0.., holding every
    row and column a trajectory of the block visits; ``shifts`` int64 [n_v, L]; ``out`` float32.
    Each term is one shifted add of a C row slice (sums in order j = 0 .. L-1); the term counts are
    the number of valid rows less, at the map ends only, the trajectories that leave the map.
    """
    n_v, length = shifts.shape
    width = r_hi - r_lo
    n_rows = q_hi - q_lo
    n_chunks = min(n_rows, 64)
    for ch in prange(n_chunks):
        acc = np.empty(width, np.float64)
        cnt = np.empty(width, np.float64)
        best = np.empty(width, np.float64)
        for qi in range(n_rows * ch // n_chunks, n_rows * (ch + 1) // n_chunks):
            q = q_lo + qi
            for vi in range(n_v):
                acc[:] = 0.0
                n_valid = 0
                for j in range(length):
                    qq = q - anchor + j
                    if qq < 0 or qq >= n_query:
                        continue
                    n_valid += 1
                    s = shifts[vi, j]
                    lo = max(r_lo, -s)
                    hi = min(r_hi, n_ref - s)
                    if hi <= lo:
                        continue
                    dst = acc[lo - r_lo:hi - r_lo]
                    src = C[qq - row0, lo + s - col0:hi + s - col0]
                    for k in range(hi - lo):
                        dst[k] += src[k]
                cnt[:] = n_valid
                for j in range(length):  # terms outside the map: r + s < 0 or r + s >= n_ref
                    qq = q - anchor + j
                    if qq < 0 or qq >= n_query:
                        continue
                    s = shifts[vi, j]
                    for r in range(r_lo, min(r_hi, max(r_lo, -s))):
                        cnt[r - r_lo] -= 1.0
                    for r in range(max(r_lo, min(r_hi, n_ref - s)), r_hi):
                        cnt[r - r_lo] -= 1.0
                if vi == 0:
                    for k in range(width):
                        best[k] = acc[k] / cnt[k]
                else:
                    for k in range(width):
                        val = acc[k] / cnt[k]
                        if val > best[k]:
                            best[k] = val
            dst32 = out[qi]
            for k in range(width):
                dst32[k] = best[k]


def _kernel_input(s: np.ndarray) -> np.ndarray:
    """Return s as a C-contiguous float64 ndarray (the one type the kernels are compiled for)."""
    return np.ascontiguousarray(np.asarray(s), dtype=np.float64)


def warm_up() -> None:
    """Load (or compile) the kernels, so that a timed call times only the step."""
    apply_sequence(np.arange(6, dtype=np.float64).reshape(2, 3), sequence_config(2, contrast=2))


def contrast_normalise(S, contrast: int) -> np.ndarray:
    """Return float64 [n_query, n_ref]: SeqSLAM's local contrast normalisation C of S (module docstring)."""
    s = _kernel_input(_check_similarity(S))
    cfg = sequence_config(1, contrast=contrast, n_ref=s.shape[1])
    out = np.empty_like(s)
    _contrast_kernel(s, 0, s.shape[1], cfg.contrast // 2, 0, s.shape[1], out)
    return out


def _normalised(s: np.ndarray, cfg: SequenceConfig) -> np.ndarray:
    if cfg.contrast is None:
        return _kernel_input(s)
    return contrast_normalise(s, cfg.contrast)


def sequence_similarity(S, length, *, mode: str = DEFAULT_MODE, contrast=None,
                        velocities=DEFAULT_VELOCITIES) -> np.ndarray:
    """Return float32 [n_query, n_ref] sequence scores S_seq of a similarity S [n_query, n_ref].

    Higher = more similar; formula, contrast normalisation and edge handling in the module docstring.
    ``length=1`` without contrast returns S itself (as float32).
    """
    s = _check_similarity(S)
    cfg = sequence_config(length, mode=mode, contrast=contrast, velocities=velocities, n_ref=s.shape[1])
    return apply_sequence(s, cfg)


def apply_sequence(S, cfg: SequenceConfig) -> np.ndarray:
    """Return float32 [n_query, n_ref] ``sequence_similarity`` of S under a validated config."""
    s = _check_similarity(S)
    if cfg.contrast is not None and cfg.contrast > s.shape[1]:
        raise HbvprError(f"contrast window {cfg.contrast} is larger than the map ({s.shape[1]} references)")
    n_q, n_r = s.shape
    c = _normalised(s, cfg)
    out = np.empty((n_q, n_r), np.float32)
    _sequence_kernel(c, 0, 0, n_q, n_r, 0, n_q, 0, n_r, cfg.anchor, cfg.shifts(), out)
    return out


class OnlineSequence:
    """Causal sequence scores one query at a time: ``push(row)`` returns S_seq of the newest query.

    Keeps the last ``length`` contrast-normalised rows (float64 [length, n_ref]). Row t of the result
    equals row t of ``sequence_similarity(S, length, mode="causal", ...)`` bit for bit (same kernels,
    same rows, same order), so an online loop closer and the offline evaluation agree exactly.
    """

    def __init__(self, n_ref: int, length: int, *, contrast=None, velocities=DEFAULT_VELOCITIES):
        if not _is_int(n_ref) or int(n_ref) < 1:
            raise HbvprError(f"online sequence: n_ref must be an integer >= 1, got {n_ref!r}")
        self.config = sequence_config(length, mode="causal", contrast=contrast, velocities=velocities,
                                      n_ref=int(n_ref))
        self.n_ref = int(n_ref)
        self._rows = np.zeros((self.config.length, self.n_ref), np.float64)
        self._n = 0  # rows pushed so far
        self._shifts = self.config.shifts()

    @property
    def n_pushed(self) -> int:
        """Return the number of query rows pushed so far."""
        return self._n

    def push(self, row) -> np.ndarray:
        """Append the single-image similarity row float [n_ref] of the next query; return float32 [n_ref]."""
        r = _check_similarity(np.asarray(row).reshape(1, -1) if np.ndim(row) == 1 else row)
        if r.shape != (1, self.n_ref):
            raise HbvprError(f"online sequence: expected one row of {self.n_ref} scores, got shape {np.shape(row)}")
        c = _normalised(r, self.config)[0]
        L = self.config.length
        self._rows[:-1] = self._rows[1:]  # oldest first; L rows of n_ref, cheap next to the kernel
        self._rows[-1] = c
        self._n += 1
        m = min(self._n, L)
        out = np.empty((1, self.n_ref), np.float32)
        # the window's rows are global rows n-m .. n-1 stored at positions L-m .. L-1
        _sequence_kernel(self._rows, self._n - L, 0, self._n, self.n_ref, self._n - 1, self._n, 0, self.n_ref,
                         self.config.anchor, self._shifts, out)
        return out[0]


def sequence_matches_blocked(block, n_query: int, n_ref: int, cfg: SequenceConfig, *, k: int = 20,
                             block_rows: int = 1024, block_cols: int = 4096) -> Matches:
    """Return best matches and top-k of S_seq without the dense matrix, tile by tile.

    ``block(qa, qb, ra, rb)`` returns the single-image similarity float [qb - qa, rb - ra]. Each output
    tile [block_rows x block_cols] reads an input tile grown by the trajectory's reach (rows) and the
    velocities' reference offsets plus half the contrast window (columns), so the scores equal the
    dense ``apply_sequence`` exactly. Memory O((block_rows + L) * (block_cols + halo) + n_query * k).
    """
    if cfg.contrast is not None and cfg.contrast > n_ref:
        raise HbvprError(f"contrast window {cfg.contrast} is larger than the map ({n_ref} references)")
    shifts = cfg.shifts()
    a, L = cfg.anchor, cfg.length
    half = 0 if cfg.contrast is None else cfg.contrast // 2
    lo_shift, hi_shift = int(shifts.min()), int(shifts.max())
    result = TileMatches(n_query, n_ref, k)
    for ra in range(0, n_ref, block_cols):
        rb = min(ra + block_cols, n_ref)
        ca, cb = max(0, ra + lo_shift), min(n_ref, rb + hi_shift)  # contrast columns visited
        sa, sb = max(0, ca - half), min(n_ref, cb + half)  # raw columns their windows need
        for qa in range(0, n_query, block_rows):
            qb = min(qa + block_rows, n_query)
            ga, gb = max(0, qa - a), min(n_query, qb - a + L - 1)
            raw = _kernel_input(_check_similarity(block(ga, gb, sa, sb)))
            if raw.shape != (gb - ga, sb - sa):
                raise HbvprError(f"similarity block has shape {raw.shape}, expected {(gb - ga, sb - sa)}")
            if cfg.contrast is None:
                c = _kernel_input(raw[:, ca - sa:cb - sa])
            else:
                c = np.empty((gb - ga, cb - ca), np.float64)
                _contrast_kernel(raw, sa, n_ref, half, ca, cb, c)
            tile = np.empty((qb - qa, rb - ra), np.float32)
            _sequence_kernel(c, ga, ca, n_query, n_ref, qa, qb, ra, rb, a, shifts, tile)
            result.add(tile, qa, ra)
    return result.matches()


def check_route_order(gt, *, max_velocity: float = 1.0, what: str = "ground truth") -> None:
    """Raise HbvprError unless the GT looks ordered along a route (queries and references in traversal order).

    Test: over consecutive queries that both have a correct reference, the median jump of the median
    correct reference index must be <= ceil(2 * max_velocity) + 1 (3 for v = 1): along a route the
    correct reference moves about v references per query frame; shuffled lists jump by about a third
    of the list. Fewer than 2 such pairs pass (nothing to judge).
    """
    counts = np.diff(gt.indptr)
    centre = np.full(gt.n_query, np.nan)
    for q in np.flatnonzero(counts):
        centre[q] = float(np.median(gt.indices[gt.indptr[q]:gt.indptr[q + 1]]))
    steps = np.abs(np.diff(centre))
    steps = steps[np.isfinite(steps)]
    if len(steps) < 2:
        return
    limit = math.ceil(2 * max_velocity) + 1
    median = float(np.median(steps))
    if median > limit:
        raise ConfigError(f"sequence needs query and reference lists in traversal order along a route, but the "
                          f"{what}'s correct references jump by a median of {median:g} references between "
                          f"consecutive queries (at most {limit} expected for velocities up to {max_velocity:g})",
                          "sequence")
