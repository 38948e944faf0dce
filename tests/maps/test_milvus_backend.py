"""The Milvus backend against the embedded server: exact (hamming, id) order with ties, filters, padding,
model identity checks, errors that name the URI and never the token, BIN_IVF_FLAT recall."""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest
from maps_helpers import IDENTITY
from milvus_fixture import SECRET

from hbvpr.errors import HbvprError
from hbvpr.maps.backends import SearchParams
from hbvpr.maps.backends.milvus import (MilvusBackend, _complete, check_collection_name, check_uri, collection_for,
                                        scrub)

N_BITS = 9216
W = N_BITS // 8


def reference(codes, queries, k, stop=None):
    """Return (ids, hamming) int64 [q, k] by brute force: (hamming asc, id asc), padded -1 / N_BITS + 1."""
    n = len(codes) if stop is None else min(stop, len(codes))
    out_i = np.full((len(queries), k), -1, np.int64)
    out_d = np.full((len(queries), k), N_BITS + 1, np.int64)
    for q, query in enumerate(queries):
        d = np.bitwise_count(codes[:n] ^ query).sum(1, dtype=np.int64)
        order = np.lexsort((np.arange(n), d))[:k]
        out_i[q, : len(order)], out_d[q, : len(order)] = order, d[order]
    return out_i, out_d


def tie_codes(seed=0):
    """Return uint8 [400, W]: random codes, rows 100..139 one code (40-way tie), rows 200..204 one bit from it."""
    rng = np.random.default_rng(seed)
    codes = rng.integers(0, 256, (400, W), dtype=np.uint8)
    codes[100:140] = codes[100]
    for j, row in enumerate(range(200, 205)):
        codes[row] = codes[100]
        codes[row, j] ^= 1
    return codes


@pytest.fixture(scope="module")
def ties(milvus_server):
    codes = tie_codes()
    b = MilvusBackend(N_BITS, uri=milvus_server.uri, collection="test_ties", identity=dict(IDENTITY))
    b.build(codes, np.arange(len(codes)), [{"path": f"place_{i}.png", "x": float(i)} for i in range(len(codes))])
    return b, codes


# -- no server needed -------------------------------------------------------------------------------------
def test_uri_with_credentials_is_refused_without_echoing_them():
    with pytest.raises(HbvprError, match="HBVPR_MILVUS_TOKEN") as err:
        check_uri(f"http://fleet:{SECRET}@milvus.example:19530")
    assert SECRET not in str(err.value) and "milvus.example" in str(err.value)
    with pytest.raises(HbvprError, match="--milvus-uri is required"):
        check_uri("")


def test_collection_names():
    assert check_collection_name("summer_2024") == "summer_2024"
    for bad in ("1abc", "a-b", "", "x" * 256, None):
        with pytest.raises(HbvprError, match="collection"):
            check_collection_name(bad)
    assert collection_for("/maps/office-3.hbmap") == "office_3"
    assert collection_for("2024.hbmap") == "map_2024"


def test_scrub_removes_the_token_and_its_parts(monkeypatch):
    monkeypatch.setenv("HBVPR_MILVUS_TOKEN", f"fleetuser:{SECRET}")
    assert scrub(f"auth failed for fleetuser:{SECRET} (user fleetuser)") == "auth failed for *** (user ***)"


def test_complete_means_the_k_th_tie_group_was_all_returned():
    assert _complete(np.array([0, 0, 3]), 2, 3)  # 3 > 0: the group at distance 0 ended
    assert not _complete(np.array([0, 0, 0]), 2, 3)  # the tie group may go on
    assert _complete(np.array([0, 0]), 2, 3)  # fewer than asked: nothing more to return


# -- against the embedded server ------------------------------------------------------------------------------
@pytest.mark.parametrize("k", [1, 5, 40, 45, 60])
def test_search_equals_brute_force_with_ties(ties, k):
    b, codes = ties
    queries = np.concatenate([codes[[100, 203, 0, 399]], np.random.default_rng(1).integers(0, 256, (2, W), np.uint8)])
    ids, dist = b.search(queries, k)
    want_i, want_d = reference(codes, queries, k)
    np.testing.assert_array_equal(ids, want_i)
    np.testing.assert_array_equal(dist, want_d)
    assert ids.dtype == np.int64 and dist.dtype == np.int64
    if k == 5:
        assert ids[0].tolist() == [100, 101, 102, 103, 104]  # a 40-way tie: the lowest ids, in order


def test_a_batch_of_queries_in_several_requests(ties):
    b, codes = ties  # 400 queries: two search requests of at most 256; rows 100..139 retry for their ties
    ids, dist = b.search(codes, 3)
    want_i, want_d = reference(codes, codes, 3)
    np.testing.assert_array_equal(ids, want_i)
    np.testing.assert_array_equal(dist, want_d)


def test_stop_filter_and_padding(ties):
    b, codes = ties
    ids, dist = b.search(codes[[100, 5]], 30, stop=120)
    want_i, want_d = reference(codes, codes[[100, 5]], 30, stop=120)
    np.testing.assert_array_equal(ids, want_i)
    np.testing.assert_array_equal(dist, want_d)
    ids, dist = b.search(codes[[7]], 5, stop=3)  # only places 0, 1, 2
    assert ids[0].tolist() == [*reference(codes, codes[[7]], 3, stop=3)[0][0].tolist(), -1, -1]
    assert dist[0, 3:].tolist() == [N_BITS + 1] * 2


def test_start_and_stop_filter(ties):
    b, codes = ties
    ids, dist = b.search(codes[[100, 5]], 30, start=95, stop=150)
    want_i, want_d = reference(codes[95:150], codes[[100, 5]], 30)
    np.testing.assert_array_equal(ids, want_i + 95)
    np.testing.assert_array_equal(dist, want_d)


@pytest.mark.parametrize("page", [64, 400, 16384])
def test_whole_rows_are_read_in_pages_of_ids(ties, monkeypatch, page):
    """``RemoteMapView.hamming_row`` past Milvus's top-k cap (made small here): pages of ids give the exact row."""
    from hbvpr.maps.backends import milvus
    from hbvpr.maps.backends.remote_view import RemoteMapView
    from hbvpr.maps.map import Map

    b, codes = ties
    monkeypatch.setattr(milvus, "MAX_TOPK", page)
    local = Map(dict(IDENTITY), N_BITS)
    local.add_codes(codes)
    view = RemoteMapView(local, b, growing=True)
    extra = np.random.default_rng(3).integers(0, 256, (5, W), np.uint8)
    local.add_codes(extra)  # places a run adds after the published ones: scanned locally
    everything = np.concatenate([codes, extra])
    for q in (codes[100], codes[7] ^ 1, extra[2]):
        want = np.bitwise_count(everything ^ q).sum(1)
        np.testing.assert_array_equal(view.hamming_row(q), want)
        np.testing.assert_array_equal(view.hamming_row(q, stop=150), want[:150])  # a partial last page
    calls = []
    monkeypatch.setattr(b, "search", lambda *a, **kw: calls.append(kw) or MilvusBackend.search(b, *a, **kw))
    view.hamming_row(codes[0])
    assert [(c["start"], c["stop"]) for c in calls] == [(a, min(400, a + page)) for a in range(0, 400, page)]


def test_a_page_that_comes_back_short_is_an_error(ties, monkeypatch):
    from hbvpr.maps.backends.remote_view import RemoteMapView
    from hbvpr.maps.map import Map

    b, codes = ties
    local = Map(dict(IDENTITY), N_BITS)
    local.add_codes(codes)
    view = RemoteMapView(local, b)

    def drops_one(*args, **kwargs):  # as an approximate index would: one place of the page missing
        ids, dist = MilvusBackend.search(b, *args, **kwargs)
        ids[:, -1], dist[:, -1] = -1, N_BITS + 1
        return ids, dist

    monkeypatch.setattr(b, "search", drops_one)
    with pytest.raises(HbvprError, match="returned 399 of the 400 places with ids 0-399"):
        view.hamming_row(codes[0])


@pytest.mark.slow
def test_whole_rows_past_the_real_top_k_cap(milvus_server):
    """20,000 published places (Milvus caps a search at 16,384 hits): two pages give the exact row."""
    from hbvpr.maps.backends.remote_view import RemoteMapView
    from hbvpr.maps.map import Map

    rng = np.random.default_rng(4)
    codes = rng.integers(0, 256, (20000, W), dtype=np.uint8)
    codes[18000:18005] = codes[3]  # ties across the page boundary
    b = MilvusBackend(N_BITS, uri=milvus_server.uri, collection="test_rows_20k", identity=dict(IDENTITY))
    b.build(codes, np.arange(len(codes)))
    local = Map(dict(IDENTITY), N_BITS)
    local.add_codes(codes)
    view = RemoteMapView(local, b)
    for q in (codes[3], codes[19999] ^ 5):
        np.testing.assert_array_equal(view.hamming_row(q), np.bitwise_count(codes ^ q).sum(1))


def test_meta_stats_and_handle(ties, tmp_path):
    b, codes = ties
    assert b.meta([5, 399]) == [{"path": "place_5.png", "x": 5.0}, {"path": "place_399.png", "x": 399.0}]
    stats = b.stats()
    assert (stats["n"], stats["index_type"], stats["metric_type"]) == (400, "BIN_FLAT", "HAMMING")
    b.save(tmp_path / "handle.json")
    text = (tmp_path / "handle.json").read_text()
    assert SECRET not in text and json.loads(text)["collection"] == "test_ties"
    again = MilvusBackend.load(tmp_path / "handle.json", N_BITS)
    np.testing.assert_array_equal(again.search(codes[[100]], 3)[0], [[100, 101, 102]])
    assert again.identity == {**IDENTITY}


def test_another_network_is_refused(ties):
    b, codes = ties
    other = MilvusBackend(N_BITS, uri=b.uri, collection="test_ties", identity={**IDENTITY, "weights_sha256": "1" * 64})
    with pytest.raises(HbvprError, match="was built with model synthetic"):
        other.search(codes[:1], 1)
    with pytest.raises(HbvprError, match="no such collection"):
        MilvusBackend(N_BITS, uri=b.uri, collection="test_missing").search(codes[:1], 1)
    with pytest.raises(HbvprError, match="holds 9216-bit codes"):
        MilvusBackend(512, uri=b.uri, collection="test_ties").search(np.zeros((1, 64), np.uint8), 1)


def test_a_republished_collection_is_checked_on_every_search(milvus_server):
    codes = tie_codes(2)[:20]
    first = MilvusBackend(N_BITS, uri=milvus_server.uri, collection="test_swap", identity=dict(IDENTITY))
    first.build(codes, np.arange(20))
    assert first.search(codes[:1], 1)[0].tolist() == [[0]]
    other = {**IDENTITY, "model": "another", "name": "another"}
    MilvusBackend(N_BITS, uri=milvus_server.uri, collection="test_swap", identity=other).build(codes, np.arange(20))
    with pytest.raises(HbvprError, match="was built with model another"):
        first.search(codes[:1], 1)


def test_unreachable_server_and_wrong_token_name_the_uri_not_the_token(milvus_server, monkeypatch):
    t0 = time.perf_counter()
    dead = MilvusBackend(N_BITS, uri="http://127.0.0.1:1", collection="x", timeout_s=5)
    with pytest.raises(HbvprError, match=r"Milvus at http://127\.0\.0\.1:1") as err:
        dead.search(np.zeros((1, W), np.uint8), 1)
    assert SECRET not in str(err.value) and time.perf_counter() - t0 < 30
    monkeypatch.setenv("HBVPR_MILVUS_TOKEN", "hbvpr_fleet:wrongPassw0rdQ")
    with pytest.raises(HbvprError, match=milvus_server.uri) as err:
        MilvusBackend(N_BITS, uri=milvus_server.uri, collection="test_ties").search(np.zeros((1, W), np.uint8), 1)
    assert "wrongPassw0rdQ" not in str(err.value) and SECRET not in str(err.value)


def test_bin_ivf_flat_recall(milvus_server):
    """BIN_IVF_FLAT on 2,048 clustered codes: recall@1 against exact >= 0.95 visiting 4 of 32 lists, 1.0 all."""
    rng = np.random.default_rng(3)
    centres = rng.integers(0, 2, (64, N_BITS), dtype=np.uint8)
    labels = rng.integers(0, 64, 2048)
    bits = centres[labels] ^ (rng.random((2048, N_BITS)) < 0.2).astype(np.uint8)
    codes = np.packbits(bits, axis=1)
    queries = np.packbits(bits[:200] ^ (rng.random((200, N_BITS)) < 0.1).astype(np.uint8), axis=1)
    b = MilvusBackend(N_BITS, uri=milvus_server.uri, collection="test_ivf", index="ivf", nlist=32,
                      identity=dict(IDENTITY))
    t0 = time.perf_counter()
    b.build(codes, np.arange(len(codes)))
    print(f"BIN_IVF_FLAT build of {len(codes)} places: {time.perf_counter() - t0:.1f} s")
    assert b.stats()["index_type"] == "BIN_IVF_FLAT"
    want = reference(codes, queries, 1)[0][:, 0]
    few = b.search(queries, 1, SearchParams(nprobe=4))[0][:, 0]
    every = b.search(queries, 1, SearchParams(nprobe=32))[0][:, 0]
    recall_few = float((few == want).mean())
    assert recall_few >= 0.95, recall_few
    np.testing.assert_array_equal(every, want)
    fresh = MilvusBackend(N_BITS, uri=milvus_server.uri, collection="test_ivf")  # a query-side handle
    fresh.check()
    assert (fresh.index, fresh.nlist) == ("ivf", 32)


def test_the_token_is_in_the_environment_only(milvus_server):
    assert os.environ["HBVPR_MILVUS_TOKEN"].endswith(SECRET)  # the fixture's user: the server demands it
