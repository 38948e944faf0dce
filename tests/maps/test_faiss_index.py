"""faiss binary indexes: built, persisted with the map, extended on append, recall against exact."""

from __future__ import annotations

import numpy as np
import pytest
from maps_helpers import synthetic_map

from hbvpr.maps.map import Map

pytest.importorskip("faiss")


def _clustered(n, seed=0):
    """A map of n codes in 50 clusters (random codes flipped 10%), like descriptors of nearby places."""
    rng = np.random.default_rng(seed)
    m = synthetic_map(0)
    centres = rng.integers(0, 256, (50, m.code_bytes), dtype=np.uint8)
    codes = centres[rng.integers(0, 50, n)] ^ np.packbits(rng.random((n, m.code_bytes * 8)) < 0.1, axis=1)
    m.add_codes(codes)
    return m


def test_flat_equals_exact_and_hnsw_recall(tmp_path):
    m = _clustered(3000)
    rng = np.random.default_rng(1)
    q = m.codes(rng.integers(0, 3000, 40)) ^ np.packbits(rng.random((40, 9216)) < 0.05, axis=1)
    exact_s, exact_i = m.search_bits(q, 1, backend="exact")
    m.build_index("faiss-flat")
    flat_s, flat_i = m.search_bits(q, 1)
    np.testing.assert_array_equal(flat_s, exact_s)
    m.build_index("faiss-hnsw")
    hnsw_s, hnsw_i = m.search_bits(q, 1)
    assert (hnsw_i[:, 0] == exact_i[:, 0]).mean() >= 0.95


def test_hnsw_persisted_and_extended(tmp_path):
    m = _clustered(500)
    m.build_index("faiss-hnsw", M=16)
    path = tmp_path / "a.hbmap"
    m.save(path)
    o = Map.open(path)
    assert o.backend is not None and o.backend.kind == "faiss-hnsw" and o.backend.stats()["n"] == 500
    assert o.backend.params["M"] == 16
    extra = _clustered(100, seed=5)
    o.add_codes(extra.codes(np.arange(100)))
    _, ids = o.search_bits(extra.codes(np.arange(100)), 1)  # synced before the search
    assert (ids[:, 0] == np.arange(500, 600)).mean() >= 0.95
    o.append_to()
    r = Map.open(path)
    assert r.backend.stats()["n"] == 600 and len(r) == 600
    _, ids = r.search_bits(r.codes([3]), 5, stop=400)
    assert ids.max() < 400
