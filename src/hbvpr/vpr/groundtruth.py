"""Ground truth: for each query, the set of correct reference indices, and the file formats it comes in.

A :class:`GroundTruth` is stored as CSR (``indptr`` int64 [n_query + 1], ``indices`` int64, sorted per
query), so membership tests for millions of (query, ref) pairs are one ``searchsorted``.
Queries with no correct reference are allowed (VPR-Bench ``[-1]`` rows): their best match is always wrong.

Loaders (all return a ``GroundTruth`` of shape [n_query, n_ref] checked against the folders):

- :func:`from_tolerance`: ``|key_q - key_r| <= tolerance`` (inclusive, clipped to the references; keys are
  frame numbers or sorted file positions).
- :func:`gt_from_positions`: ``||xy_q - xy_r||_2 <= meters`` (VPR-methods-evaluation's rule, 25 m by default
  there; positions e.g. UTM east/north in metres, see :mod:`hbvpr.vpr.positions`).
- :func:`load_vprbench_npy`: VPR-Bench ``ground_truth_new.npy``, an object array of rows
  ``[query_index, [ref indices]]`` (``-1`` = no match), read with ``arrayio.RestrictedUnpickler`` that only
  builds numpy arrays, simple dtypes and numeric scalars: any other global (``os.system``, ...) is refused
  *before* it is called, and declared shapes are bounded.
- :func:`load_tutorial_npz`: VPR_Tutorial ``GT.npz``; ``GThard`` [n_ref, n_query] is used, ``GTsoft`` is
  ignored (soft-only pairs are neither rewarded nor penalised in single-match VPR).
- :func:`load_csv`: query/reference pairs, one per line (``query,ref``, or either order under a header),
  as file names, stems or 0-based positions.
- a plain ``.npy`` bool matrix [n_query, n_ref].

Dense matrices (plain ``.npy``, ``GThard``) must be boolean, or integers that are all 0 or 1; anything
else (a float similarity matrix passed as ground truth by mistake, NaN, strings) is refused, never
coerced with ``astype(bool)``. Every reader bounds its memory by what the file declares
(``hbvpr.limits``) and turns every failure into ``HbvprError`` naming the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import arrayio
from ..errors import ConfigError, HbvprError, printable
from ..fileio import csv_records

# VPR-Bench's GT files list windows that are not clipped at the top of the reference range
# (GardensPoint q=199 lists refs 200, 201). Indices up to this far past the end are dropped silently;
# anything further means the file belongs to another dataset.
TOP_OVERFLOW_SLACK = 10


def dense_bool(matrix, source: str) -> np.ndarray:
    """Return ``matrix`` as bool when it is boolean or holds only 0/1 integers; HbvprError otherwise."""
    m = np.asarray(matrix)
    if m.dtype == np.bool_:
        return m
    if m.dtype.kind in "iu":
        if m.size and (m.min() < 0 or m.max() > 1):
            raise HbvprError(f"{source} must be boolean or 0/1 integers, found {m.dtype} values in "
                             f"[{m.min()}, {m.max()}]")
        return m.astype(bool)
    what = f"{m.dtype}" + (" (a similarity matrix? pass scores with --similarity)" if m.dtype.kind == "f" else "")
    raise HbvprError(f"{source} must be boolean or 0/1 integers, found dtype {what}")


class GroundTruth:
    """Per-query sorted arrays of correct reference indices, stored as CSR.

    ``indptr`` int64 [n_query + 1], ``indices`` int64 [nnz]; query q's refs are
    ``indices[indptr[q]:indptr[q+1]]`` (sorted, unique, in ``[0, n_ref)``).
    """

    def __init__(self, indptr: np.ndarray, indices: np.ndarray, n_ref: int):
        self.indptr = np.asarray(indptr, dtype=np.int64)
        self.indices = np.asarray(indices, dtype=np.int64)
        self.n_ref = int(n_ref)
        self.n_query = len(self.indptr) - 1
        rows = np.repeat(np.arange(self.n_query, dtype=np.int64), np.diff(self.indptr))
        self._keys = rows * max(self.n_ref, 1) + self.indices  # globally sorted

    @classmethod
    def from_lists(cls, lists, n_ref: int) -> "GroundTruth":
        """Build from one iterable of ref indices per query (negative indices = no match are dropped)."""
        indptr = [0]
        chunks = []
        for refs in lists:
            arr = np.unique(np.asarray(list(refs), dtype=np.int64))
            arr = arr[arr >= 0]
            chunks.append(arr)
            indptr.append(indptr[-1] + len(arr))
        indices = np.concatenate(chunks) if chunks else np.zeros(0, np.int64)
        if len(indices) and indices.max() >= n_ref:
            raise HbvprError(f"ground truth refers to reference {int(indices.max())} but there are {n_ref}")
        return cls(np.asarray(indptr, np.int64), indices, n_ref)

    @classmethod
    def from_dense(cls, matrix: np.ndarray, source: str = "dense ground truth") -> "GroundTruth":
        """Build from a bool (or 0/1 integer) matrix [n_query, n_ref] (True = correct pair).

        Any other dtype or value raises HbvprError naming ``source`` and what was found.
        """
        m = dense_bool(matrix, source)
        if m.ndim != 2:
            raise HbvprError(f"dense ground truth must be 2-D [n_query, n_ref], got shape {m.shape}")
        rows, cols = np.nonzero(m)
        indptr = np.zeros(m.shape[0] + 1, np.int64)
        np.cumsum(np.bincount(rows, minlength=m.shape[0]), out=indptr[1:])
        return cls(indptr, cols.astype(np.int64), m.shape[1])

    def to_dense(self) -> np.ndarray:
        """Return the bool matrix [n_query, n_ref]."""
        m = np.zeros((self.n_query, self.n_ref), dtype=bool)
        rows = np.repeat(np.arange(self.n_query), np.diff(self.indptr))
        m[rows, self.indices] = True
        return m

    def refs(self, q: int) -> np.ndarray:
        """Return the sorted correct reference indices of query ``q``."""
        return self.indices[self.indptr[q] : self.indptr[q + 1]]

    def has_match(self) -> np.ndarray:
        """Return bool [n_query]: the query has at least one correct reference."""
        return np.diff(self.indptr) > 0

    def contains(self, query_index: np.ndarray, ref_index: np.ndarray) -> np.ndarray:
        """Return bool (broadcast shape): ``ref_index`` is a correct reference of ``query_index``."""
        q, r = np.broadcast_arrays(np.asarray(query_index, np.int64), np.asarray(ref_index, np.int64))
        keys = q * max(self.n_ref, 1) + r
        if len(self._keys) == 0:
            return np.zeros(keys.shape, dtype=bool)
        pos = np.searchsorted(self._keys, keys)
        pos = np.minimum(pos, len(self._keys) - 1)
        return (self._keys[pos] == keys) & (r >= 0) & (r < self.n_ref)

    def subset(self, query_keep: np.ndarray, ref_keep: np.ndarray) -> "GroundTruth":
        """Return the ground truth restricted to kept queries/refs (bool masks), re-indexed."""
        query_keep = np.asarray(query_keep, bool)
        ref_keep = np.asarray(ref_keep, bool)
        new_ref = np.cumsum(ref_keep) - 1
        lists = []
        for q in np.flatnonzero(query_keep):
            r = self.refs(q)
            lists.append(new_ref[r[ref_keep[r]]])
        return GroundTruth.from_lists(lists, int(ref_keep.sum()))

    def check_shape(self, n_query: int, n_ref: int, source: str) -> "GroundTruth":
        """Raise HbvprError naming ``source`` unless the shape is [n_query, n_ref]; return self."""
        if (self.n_query, self.n_ref) != (n_query, n_ref):
            raise HbvprError(
                f"ground truth {source} is for {self.n_query} queries x {self.n_ref} references, "
                f"but the folders hold {n_query} queries and {n_ref} references"
            )
        return self


def from_tolerance(query_keys, ref_keys, tolerance: int) -> GroundTruth:
    """Return GT with ref r correct for query q when ``|query_keys[q] - ref_keys[r]| <= tolerance``.

    ``query_keys`` int [n_query], ``ref_keys`` int [n_ref] (frame numbers or sorted positions).
    """
    if tolerance < 0:
        raise ConfigError(f"tolerance must be >= 0, got {tolerance}", "tolerance")
    rk = np.asarray(ref_keys, np.int64)
    qk = np.asarray(query_keys, np.int64)
    order = np.argsort(rk, kind="stable")
    sorted_keys = rk[order]
    lo = np.searchsorted(sorted_keys, qk - tolerance, side="left")
    hi = np.searchsorted(sorted_keys, qk + tolerance, side="right")
    return GroundTruth.from_lists((order[a:b] for a, b in zip(lo, hi)), len(rk))


def gt_from_positions(query_xy, ref_xy, meters: float, block_rows: int = 1024) -> np.ndarray:
    """Return bool [n_query, n_ref]: reference r is correct for query q when ``||xy_q - xy_r||_2 <= meters``.

    ``query_xy`` float [n_query, 2], ``ref_xy`` float [n_ref, 2] (metres, e.g. UTM east/north). The bound is
    inclusive, as sklearn's ``radius_neighbors`` used by VPR-methods-evaluation. Computed in float64 in
    blocks of ``block_rows`` queries (memory O(block_rows * n_ref)).
    """
    meters = float(meters)
    if not np.isfinite(meters) or meters < 0:
        raise ConfigError(f"gt_meters must be a finite distance >= 0, got {meters}", "gt_meters")
    q = np.asarray(query_xy, dtype=np.float64)
    r = np.asarray(ref_xy, dtype=np.float64)
    for what, a in (("query", q), ("reference", r)):
        if a.ndim != 2 or a.shape[1] != 2:
            raise HbvprError(f"{what} positions must be [n, 2] (east, north), got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise HbvprError(f"{what} positions contain NaN or infinite values")
    out = np.zeros((len(q), len(r)), dtype=bool)
    for a in range(0, len(q), block_rows):
        b = min(a + block_rows, len(q))
        out[a:b] = np.hypot(q[a:b, 0, None] - r[None, :, 0], q[a:b, 1, None] - r[None, :, 1]) <= meters
    return out


def _as_int_list(value, path: Path) -> list[int]:
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        return [int(value)]
    if isinstance(value, np.ndarray) and value.dtype.kind in "iu":
        return [int(v) for v in value.ravel()]
    if isinstance(value, (list, tuple, np.ndarray)):
        out = []
        for v in value:
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool):
                raise HbvprError(f"ground truth {path}: reference entries must be integers, got {type(v).__name__}")
            out.append(int(v))
        return out
    raise HbvprError(f"ground truth {path}: unexpected entry of type {type(value).__name__}")


def load_vprbench_npy(path: Path, n_query: int, n_ref: int) -> GroundTruth:
    """Load VPR-Bench ``ground_truth_new.npy`` (rows ``[query_index, refs]``) as GT [n_query, n_ref].

    A non-object .npy is taken as a dense bool matrix [n_query, n_ref].
    """
    path = Path(path)
    arr = arrayio.read_npy(path, "ground truth", allow_object=True)
    if not arr.dtype.hasobject:
        gt = GroundTruth.from_dense(arr, f"dense ground truth {str(path)!r}")
        return gt.check_shape(n_query, n_ref, str(path))
    if arr.ndim != 2 or arr.shape[1] < 2:
        raise HbvprError(f"ground truth {path}: expected rows [query_index, refs], got shape {arr.shape}")
    if arr.shape[0] != n_query:
        raise HbvprError(
            f"ground truth {path} has {arr.shape[0]} query rows but the query folder holds {n_query} images"
        )
    lists: list[list[int]] = [[] for _ in range(n_query)]
    for row in arr:
        q = _as_int_list(row[0], path)
        if len(q) != 1 or not 0 <= q[0] < n_query:
            raise HbvprError(f"ground truth {path}: query index {row[0]!r:.80} outside 0..{n_query - 1}")
        refs = np.unique(np.asarray(_as_int_list(row[1], path), np.int64))
        if len(refs) and refs[-1] >= n_ref + TOP_OVERFLOW_SLACK:
            raise HbvprError(
                f"ground truth {path} refers to reference {int(refs[-1])} but the reference folder holds "
                f"{n_ref} images"
            )
        lists[q[0]].extend(int(r) for r in refs if 0 <= r < n_ref)
    return GroundTruth.from_lists(lists, n_ref)


def load_tutorial_npz(path: Path, n_query: int, n_ref: int) -> GroundTruth:
    """Load VPR_Tutorial ``GT.npz`` (``GThard`` bool [n_ref, n_query]) as GT [n_query, n_ref]."""
    path = Path(path)
    with arrayio.NpzArchive(path, "ground truth") as z:
        if "GThard" not in z.files:
            raise HbvprError(f"ground truth {path} has no 'GThard' array (found: {z.listing()})")
        hard = dense_bool(z.read("GThard"), f"ground truth {str(path)!r}: GThard")
    if hard.ndim != 2:
        raise HbvprError(f"ground truth {path}: GThard must be 2-D [n_ref, n_query], got {hard.shape}")
    if hard.shape != (n_ref, n_query):
        raise HbvprError(
            f"ground truth {path}: GThard is {hard.shape[0]} refs x {hard.shape[1]} queries, but the folders "
            f"hold {n_ref} references and {n_query} queries"
        )
    return GroundTruth.from_dense(hard.T)


class NameLookup:
    """Resolve a CSV token to a position in a sorted image list: file name, then unique stem, then index.

    ``names``: file names (``"17901.jpg"``) in list order. An integer token that is neither a name nor a
    stem is a 0-based position (``-1`` = none, only where ``allow_none``).
    """

    def __init__(self, names: list[str], what: str):
        self.what = what
        self.n = len(names)
        self.by_name = {n: i for i, n in enumerate(names)}
        stems: dict[str, int] = {}
        for i, n in enumerate(names):
            stem = Path(n).stem
            stems[stem] = -2 if stem in stems else i  # -2 = ambiguous stem
        self.by_stem = stems

    def find(self, token: str, *, indices_only: bool = False) -> int | None:
        """Return the position of ``token`` (None when it names no image); ``-1`` for index -1."""
        token = token.strip()
        if not indices_only:
            if token in self.by_name:
                return self.by_name[token]
            if self.by_stem.get(token, -1) >= 0:
                return self.by_stem[token]
        try:
            i = int(token)
        except ValueError:
            return None
        return i if -1 <= i < self.n else None


_QUERY_COLUMNS = ("query", "q", "query_index", "query_name", "query_image")
_REF_COLUMNS = ("ref", "r", "reference", "ref_index", "ref_name", "ref_image", "db", "database")


def _csv_header(row: list[str], path: Path) -> tuple[int, int, bool, bool] | None:
    """Return (query column, ref column, query by index, ref by index) for a header row, else None."""
    cells = [c.strip().lower() for c in row]
    q_col = next((i for i, c in enumerate(cells) if c in _QUERY_COLUMNS), None)
    r_col = next((i for i, c in enumerate(cells) if c in _REF_COLUMNS), None)
    if q_col is None and r_col is None:
        return None
    if q_col is None or r_col is None:
        raise HbvprError(f"ground truth {path} line 1: a header needs a query column ({', '.join(_QUERY_COLUMNS)}) "
                         f"and a reference column ({', '.join(_REF_COLUMNS)}), got {printable(', '.join(row), 120)}")
    return q_col, r_col, cells[q_col].endswith("_index"), cells[r_col].endswith("_index")


def load_csv(path: Path, query_names: list[str], ref_names: list[str]) -> GroundTruth:
    """Load CSV pairs (one correct query/reference pair per line) as GT [len(query_names), len(ref_names)].

    Without a header the columns are ``query,ref``. A header row names the columns in either order
    (``query``/``q``/``query_index``/... and ``ref``/``reference``/``db``/``ref_index``/...; extra columns
    are ignored). A cell is a file name, else a unique file stem, else a 0-based position in the sorted
    list (``*_index`` columns: positions only; ``-1`` = no match). ``#`` lines are comments.
    """
    path = Path(path)
    n_query, n_ref = len(query_names), len(ref_names)
    lookups = (NameLookup(query_names, "query"), NameLookup(ref_names, "reference"))
    keys = np.zeros(0, np.int64)  # sorted unique q * n_ref + r: memory stays O(n_query * n_ref)
    pending: list[int] = []
    columns, by_index = (0, 1), (False, False)
    seen_row = False
    for lineno, row in csv_records(path, "ground truth"):
        if not seen_row:
            seen_row = True
            header = _csv_header(row, path)
            if header is not None:
                columns, by_index = header[:2], header[2:]
                continue
        if len(row) <= max(columns):
            raise HbvprError(f"ground truth {path} line {lineno}: expected {max(columns) + 1} "
                             "comma-separated columns (query and reference)")
        pair = []
        for col, lookup, only_index, n in zip(columns, lookups, by_index, (n_query, n_ref)):
            pos = lookup.find(row[col], indices_only=only_index)
            if pos is None:
                raise HbvprError(f"ground truth {path} line {lineno}: {row[col].strip()[:80]!r} is no "
                                 f"{lookup.what} file name, stem or index 0..{n - 1}")
            pair.append(pos)
        if pair[0] >= 0 and pair[1] >= 0:
            pending.append(pair[0] * n_ref + pair[1])
        if len(pending) >= 1 << 20:
            keys, pending = np.union1d(keys, np.asarray(pending, np.int64)), []
    keys = np.union1d(keys, np.asarray(pending, np.int64))
    rows = keys // max(n_ref, 1)
    indptr = np.zeros(n_query + 1, np.int64)
    np.cumsum(np.bincount(rows, minlength=n_query), out=indptr[1:])
    return GroundTruth(indptr, keys - rows * n_ref, n_ref)


def load_gt_file(path, query_names: list[str], ref_names: list[str]) -> GroundTruth:
    """Load a GT file by its extension (.npy VPR-Bench/dense, .npz VPR_Tutorial, .csv pairs).

    ``query_names``/``ref_names``: file names in sorted order (their counts fix the expected shape).
    """
    path = Path(path)
    if not path.is_file():
        raise HbvprError(f"ground truth file not found: {path}")
    n_query, n_ref = len(query_names), len(ref_names)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        return load_vprbench_npy(path, n_query, n_ref)
    if suffix == ".npz":
        return load_tutorial_npz(path, n_query, n_ref)
    if suffix in (".csv", ".txt"):
        return load_csv(path, query_names, ref_names)
    raise HbvprError(f"ground truth {path}: unknown format (use .npy, .npz or .csv)")
