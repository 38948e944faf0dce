"""Map search backends against a slow reference: protocol, exactness, ties, padding, persistence, params."""

from __future__ import annotations

import numpy as np
import pytest
from maps_helpers import synthetic_map

from hbvpr.errors import HbvprError
from hbvpr.maps import backends
from hbvpr.maps.backends import SearchParams, get_backend
from hbvpr.maps.backends.base import Backend, order_results
from hbvpr.maps.backends.twostage import variance_ranked_bits
from hbvpr.maps.map import Map

LOCAL = ("exact", "twostage", "faiss-flat", "faiss-hnsw", "faiss-ivf")
N_BITS = 512


def _naive(q, codes, ids, k, n_bits):
    """(ids, hamming) by (hamming asc, id asc) from unpacked bits; padded with -1 / n_bits + 1."""
    d = np.unpackbits(q[:, None, :] ^ codes[None, :, :], axis=2).sum(2).astype(np.int64)
    out_i = np.full((len(q), k), -1, np.int64)
    out_d = np.full((len(q), k), n_bits + 1, np.int64)
    for r in range(len(q)):
        order = np.lexsort((ids, d[r]))[:k]
        out_i[r, : len(order)], out_d[r, : len(order)] = ids[order], d[r][order]
    return out_i, out_d


def _clustered(n, n_bits=N_BITS, seed=0, flip=0.08, duplicates=True):
    """n codes in 20 clusters (centres flipped ``flip``), with exact duplicates for ties."""
    rng = np.random.default_rng(seed)
    centres = rng.integers(0, 256, (20, n_bits // 8), dtype=np.uint8)
    codes = centres[rng.integers(0, 20, n)] ^ np.packbits(rng.random((n, n_bits)) < flip, axis=1)
    if duplicates:
        codes[n // 2 :: 7] = codes[1]
    return codes


def _make(kind, n_bits=N_BITS, **options):
    if kind.startswith("faiss"):
        pytest.importorskip("faiss")
    if kind == "twostage":
        options.setdefault("short_bits", 128)
    return get_backend(kind, n_bits, **options)


@pytest.mark.parametrize("kind", LOCAL)
def test_every_local_backend_follows_the_protocol(kind):
    b = _make(kind)
    assert isinstance(b, Backend) and b.kind == kind and b.n_bits == N_BITS
    assert set(b.stats()) >= {"kind", "n", "build_s", "memory_bytes"}


@pytest.mark.parametrize("kind, options", [("exact", {}), ("twostage", {"rerank": 10_000}),
                                           ("twostage", {"rerank": 10_000, "short_bits": 256, "head_bits": 64}),
                                           ("faiss-flat", {}),
                                           ("faiss-ivf", {"nlist": 8, "nprobe": 8})])
def test_exact_backends_equal_the_reference_with_ties_and_padding(kind, options):
    codes = _clustered(600)
    ids = np.arange(600, dtype=np.int64) * 3 + 7  # ids are not positions
    b = _make(kind, **options)
    b.build(codes[:400], ids[:400])
    b.add(codes[400:], ids[400:])
    rng = np.random.default_rng(1)
    q = np.concatenate([codes[[1, 5, 599]], rng.integers(0, 256, (2, N_BITS // 8), dtype=np.uint8)])
    got_i, got_d = b.search(q, 9)
    ref_i, ref_d = _naive(q, codes, ids, 9, N_BITS)
    np.testing.assert_array_equal(got_d, ref_d)
    np.testing.assert_array_equal(got_i, ref_i)
    assert got_i.dtype == np.int64 and got_d.dtype == np.int64
    few_i, few_d = _make(kind, **options), None
    few_i.build(codes[:3], ids[:3])
    small_i, small_d = few_i.search(q[:2], 5)  # fewer places than k
    assert (small_i[:, 3:] == -1).all() and (small_d[:, 3:] == N_BITS + 1).all()
    np.testing.assert_array_equal(small_i[:, :3], _naive(q[:2], codes[:3], ids[:3], 3, N_BITS)[0])


def test_batched_exact_equals_one_query_at_a_time():
    codes = _clustered(3000, n_bits=9216, seed=3)
    b = _make("exact", 9216)
    b.build(codes, np.arange(3000))
    rng = np.random.default_rng(2)
    q = codes[rng.integers(0, 3000, 13)] ^ np.packbits(rng.random((13, 9216)) < 0.03, axis=1)
    batch_i, batch_d = b.search(q, 4)
    for r in range(13):
        one_i, one_d = b.search(q[r : r + 1], 4)
        np.testing.assert_array_equal(one_i[0], batch_i[r])
        np.testing.assert_array_equal(one_d[0], batch_d[r])
    np.testing.assert_array_equal(batch_i, _naive(q, codes, np.arange(3000), 4, 9216)[0])


def test_twostage_rerank_depth_and_bit_selection():
    codes = _clustered(800, seed=4)
    b = _make("twostage", short_bits=64, rerank=5)
    b.build(codes, np.arange(800))
    assert len(set(b.bits.tolist())) == 64 and b.params["head_bits"] == 64  # no tail: one short stage
    bits = np.unpackbits(codes, axis=1, bitorder="little")
    short = np.packbits(bits[:, b.bits], axis=1, bitorder="little")
    np.testing.assert_array_equal(b.short_codes(codes), short)
    q = codes[[3, 400]] ^ np.packbits(np.random.default_rng(5).random((2, N_BITS)) < 0.05, axis=1)
    full_i, full_d = b.search(q, 3, SearchParams(rerank=800))  # R = n: exact
    np.testing.assert_array_equal(full_i, _naive(q, codes, np.arange(800), 3, N_BITS)[0])
    few_i, few_d = b.search(q, 3, SearchParams(rerank=3))
    d_short = np.unpackbits(b.short_codes(q)[:, None, :] ^ short[None], axis=2).sum(2)
    for r in range(2):  # the 3 re-ranked are the 3 best by short distance (ties to the lower id)
        cand = np.lexsort((np.arange(800), d_short[r]))[:3]
        assert set(few_i[r]) == set(cand)
        assert list(few_d[r]) == sorted(few_d[r])


def test_twostage_cascade_keeps_the_best_short_among_the_best_heads():
    codes = _clustered(900, seed=12)
    b = _make("twostage", short_bits=256, head_bits=64, candidates=50, rerank=7)
    b.build(codes, np.arange(900) + 1000)
    short = b.short_codes(codes)
    q = codes[[4, 450]] ^ np.packbits(np.random.default_rng(13).random((2, N_BITS)) < 0.05, axis=1)
    qs = b.short_codes(q)
    d_head = np.unpackbits(qs[:, None, :8] ^ short[None, :, :8], axis=2).sum(2)
    d_short = np.unpackbits(qs[:, None, :] ^ short[None], axis=2).sum(2)
    got_i, got_d = b.search(q, 7)
    for r in range(2):
        heads = np.lexsort((np.arange(900), d_head[r]))[:50]
        best = heads[np.lexsort((heads, d_short[r][heads]))[:7]]
        assert set(got_i[r] - 1000) == set(best)
    wider = b.search(q, 3, SearchParams(candidates=900, rerank=900))  # C = R = n: exact
    np.testing.assert_array_equal(wider[0], _naive(q, codes, np.arange(900) + 1000, 3, N_BITS)[0])
    with pytest.raises(HbvprError, match="candidates must be"):
        b.search(q, 3, SearchParams(candidates=0))


def test_variance_ranked_bits_picks_the_varying_bits():
    codes = np.zeros((8, 8), np.uint8)  # 64 bits
    codes[::2, 0] = 0b00000101  # bits 0 and 2 are 1 in half the codes: p = 0.5
    codes[:2, 1] = 0b00000001  # bit 8: p = 0.25
    codes[:, 2] = 0xFF  # bits 16..23 constant
    assert list(variance_ranked_bits(codes, 3, 100)) == [0, 2, 8]


@pytest.mark.parametrize("kind", LOCAL)
def test_save_and_load_give_the_same_answers(kind, tmp_path):
    codes = _clustered(500, seed=6)
    b = _make(kind)
    b.build(codes, np.arange(500) + 100)
    q = codes[[0, 250, 499]]
    before = b.search(q, 5)
    b.save(tmp_path / "b.bin")
    opts = {"short_bits": 128} if kind == "twostage" else {}
    loaded = backends.backend_class(kind).load(tmp_path / "b.bin", N_BITS, **opts)
    after = loaded.search(q, 5)
    np.testing.assert_array_equal(before[0], after[0])
    np.testing.assert_array_equal(before[1], after[1])


def test_hnsw_ef_is_per_call():
    pytest.importorskip("faiss")
    codes = _clustered(2000, seed=7, duplicates=False)  # (an HNSW graph degrades on many equal codes)
    b = _make("faiss-hnsw", M=16, ef_construction=64, ef_search=1)
    b.build(codes, np.arange(2000))
    q = codes[::40]  # stored places: the nearest is at distance 0
    wide = b.search(q, 1, SearchParams(ef=512))[1]
    exact = np.zeros((len(q), 1), np.int64)
    assert b.index.hnsw.efSearch == 512
    assert (wide[:, 0] == exact[:, 0]).mean() >= 0.95
    b.search(q, 1)
    assert b.index.hnsw.efSearch == 1  # the build-time default again when the call gives none


def test_map_stores_twostage_and_extends_it(tmp_path):
    m = synthetic_map(0)
    m.add_codes(_clustered(700, n_bits=9216, seed=9))
    m.build_index("twostage", short_bits=256, rerank=700)
    q = m.codes([3, 650])
    before = m.search(q, 4)
    np.testing.assert_array_equal(before[0], m.search(q, 4, backend="exact")[0])
    m.save(tmp_path / "a.hbmap")
    o = Map.open(tmp_path / "a.hbmap")
    assert o.backend.kind == "twostage" and o.backend.params["short_bits"] == 256 and o.info()["index"] == "twostage"
    np.testing.assert_array_equal(o.search(q, 4)[0], before[0])
    o.add_codes(_clustered(50, n_bits=9216, seed=10))
    ids, _ = o.search(o.codes([720]), 1, params=SearchParams(rerank=750))  # synced before the search
    assert ids[0, 0] == 720
    o.append_to()
    assert Map.open(tmp_path / "a.hbmap").backend.stats()["n"] == 750


def test_map_search_by_backend_name_and_stop():
    m = synthetic_map(0)
    m.add_codes(_clustered(300, n_bits=9216, seed=11))
    q = m.codes([299, 10])
    ids, _ = m.search(q, 1, stop=299, backend="twostage")
    assert ids[0, 0] != 299 and ids.max() < 299
    np.testing.assert_array_equal(ids, m.search(q, 1, stop=299, backend="exact")[0])


def test_order_results_sorts_by_distance_then_id_and_drops_missing():
    ids = np.array([[5, 2, -1, 9]])
    dist = np.array([[3, 3, 0, 1]])
    got_i, got_d = order_results(ids, dist, 5, 16)
    assert got_i.tolist() == [[9, 2, 5, -1, -1]] and got_d.tolist() == [[1, 3, 3, 17, 17]]


def test_bad_requests_are_clear_errors(monkeypatch):
    with pytest.raises(HbvprError, match="unknown map backend 'nope'"):
        get_backend("nope", 512)
    monkeypatch.setitem(backends.BACKENDS, "gone", "hbvpr.maps.backends.no_such_module:Gone")
    with pytest.raises(HbvprError, match="map backend 'gone' is not available"):
        get_backend("gone", 512)
    with pytest.raises(HbvprError, match="short_bits"):
        get_backend("twostage", 512, short_bits=100)
    with pytest.raises(HbvprError, match="head_bits"):
        get_backend("twostage", 512, short_bits=128, head_bits=192)
    b = _make("exact")
    with pytest.raises(HbvprError, match=r"uint8 \[n, 64\]"):
        b.build(np.zeros((3, 10), np.uint8), np.arange(3))
    with pytest.raises(HbvprError, match="k must be"):
        b.search(np.zeros((1, 64), np.uint8), 0)
    with pytest.raises(HbvprError, match="ids must be"):
        b.add(np.zeros((3, 64), np.uint8), np.arange(2))


def test_loop_closer_through_a_backend_gives_the_exact_events():
    """sequence 1, no contrast: twostage with R >= n is exact, so its events equal the whole-row path's."""
    rng = np.random.default_rng(12)
    base = _clustered(40, n_bits=9216, seed=13, duplicates=False)
    frames = np.concatenate([base, base[rng.integers(0, 40, 30)] ^ np.packbits(rng.random((30, 9216)) < 0.02,
                                                                                axis=1)])
    from hbvpr.maps.loop import LoopCloser

    def run(backend):
        m = synthetic_map(0)
        closer = LoopCloser(m, threshold=0.8, exclude_recent=5, backend=backend, params=SearchParams(rerank=500),
                            candidates=8)
        out = []
        for c in frames:
            ev = closer.step_codes(c)
            out.append((ev.status, ev.id, ev.score, *map(tuple, closer.last_candidates(8))))
        return out

    whole, through = run(None), run("twostage")
    assert [e[:3] for e in through] == [e[:3] for e in whole]
    assert [e[3] for e in through] == [e[3] for e in whole]  # the calibration's candidate lists too
    assert {e[0] for e in whole} >= {"loop", "new_place", "low_score"}
    with pytest.raises(HbvprError, match="whole"):
        LoopCloser(synthetic_map(0), threshold=0.8, sequence=3, backend="twostage")


class NaiveBackend:
    """A backend written the way docs/ARCHITECTURE.md "Add a map backend" says: one class, one registry entry."""

    kind = "naive-test"

    def __init__(self, n_bits: int):
        self.n_bits = n_bits
        self.codes, self.ids = np.zeros((0, n_bits // 8), np.uint8), np.zeros(0, np.int64)

    def build(self, codes_bits, ids):
        self.codes, self.ids = np.zeros((0, self.n_bits // 8), np.uint8), np.zeros(0, np.int64)
        self.add(codes_bits, ids)

    def add(self, codes_bits, ids):
        self.codes = np.concatenate([self.codes, codes_bits])
        self.ids = np.concatenate([self.ids, ids])

    def search(self, query_bits, k, params=None):
        return _naive(query_bits, self.codes, self.ids, k, self.n_bits)

    def save(self, path):
        np.savez(path, codes=self.codes, ids=self.ids)

    @classmethod
    def load(cls, path, n_bits):
        out = cls(n_bits)
        with np.load(path) as z:
            out.codes, out.ids = z["codes"], z["ids"]
        return out

    def stats(self):
        return {"kind": self.kind, "n": len(self.ids), "build_s": 0.0, "memory_bytes": self.codes.nbytes}


def test_a_new_backend_is_one_class_and_one_registry_entry(tmp_path, monkeypatch):
    monkeypatch.setitem(backends.BACKENDS, "naive-test", f"{NaiveBackend.__module__}:NaiveBackend")
    m = synthetic_map(0)
    m.add_codes(_clustered(120, n_bits=9216, seed=14))
    q = m.codes([7, 100])
    np.testing.assert_array_equal(m.search(q, 3, backend="naive-test")[0], m.search(q, 3, backend="exact")[0])
    m.build_index("naive-test")  # stored with the map through save/load (no to_bytes)
    m.save(tmp_path / "a.hbmap")
    o = Map.open(tmp_path / "a.hbmap")
    assert o.backend.kind == "naive-test" and o.backend.stats()["n"] == 120
    np.testing.assert_array_equal(o.search(q, 3)[0], m.search(q, 3, backend="exact")[0])


def test_twostage_learns_its_bits_from_every_segment(tmp_path):
    first, second = _clustered(300, n_bits=9216, seed=15), _clustered(200, n_bits=9216, seed=16, flip=0.3)
    m = synthetic_map(0)
    m.add_codes(first)
    m.save(tmp_path / "a.hbmap")
    o = Map.open(tmp_path / "a.hbmap")
    o.add_codes(second)
    o.append_to()
    o = Map.open(tmp_path / "a.hbmap")
    assert len(o.places.segments) == 2
    o.build_index("twostage", short_bits=256)
    both = np.concatenate([first, second])
    np.testing.assert_array_equal(o.backend.bits, variance_ranked_bits(both, 256, None))
    np.testing.assert_array_equal(o.search(both[[5, 450]], 2)[0], o.search(both[[5, 450]], 2, backend="exact")[0])
