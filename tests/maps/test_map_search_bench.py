"""`hbvpr benchmark --map-search`: the records it writes, on small maps of nordland_sample codes."""

from __future__ import annotations

import pytest

from hbvpr.bench.map_search import padded_map, run_map_search

pytest.importorskip("faiss")


def test_padded_map_keeps_the_real_codes_first():
    import numpy as np

    real = np.arange(3 * 1152, dtype=np.uint64).astype(np.uint8).reshape(3, 1152)
    m = padded_map(real, 10)
    assert len(m) == 10
    np.testing.assert_array_equal(m.codes([0, 1, 2]), real)


@pytest.mark.slow
def test_map_search_records(sample_dir, models_dir):
    records = run_map_search([200, 3000], threads=(1, 2), repeats=3, dataset="nordland_sample")
    timed = [r for r in records if r["backend"] in ("map-exact", "map-faiss-hnsw")]
    steps = [r for r in records if r["backend"] == "loop-step"]
    assert {(r["map_size"], r["sequence"]) for r in steps} == {(200, 1), (200, 20), (3000, 1), (3000, 20)}
    assert all(r["median_ms"] > 0 and r["threads"] == 1 for r in steps)
    assert {(r["backend"], r["map_size"], r["threads"]) for r in timed} == {
        (b, n, t) for b in ("map-exact", "map-faiss-hnsw") for n in (200, 3000) for t in (1, 2)}
    for r in timed:
        assert r["median_ms"] > 0 and r["batch"] in (1, 64) and r["repeats"] == (3 if r["batch"] == 1 else 5)
        if r["backend"] == "map-faiss-hnsw":
            assert 0.95 <= r["recall_at_1"] <= 1.0
        else:
            assert r["recall_at_1"] == 1.0  # exact against itself
    kinds = {r["backend"] for r in records if "batch" in r}
    assert kinds == {"map-exact", "map-twostage", "map-faiss-ivf", "map-faiss-hnsw"}  # the default list
    two = [r for r in records if r["backend"] == "map-twostage"]
    assert {r["batch"] for r in two} == {1, 64}
    curve = two[0]["rerank_curve"]
    assert [c["rerank"] for c in curve] == [16, 64, 256, 1024, 4096]
    assert curve[-1]["recall_at_1"] == 1.0  # R = 4096 > 3000 places: C = R = n, exact
    assert [c["candidates"] for c in two[0]["candidates_curve"]] == [2048, 4096, 8192, 16384, 32768]
    assert all(0 <= c["recall_at_1"] <= 1 and c["median_ms"] > 0 for c in two[0]["candidates_curve"])
    (mem,) = [r for r in records if r["backend"] == "map-open"]
    assert mem["map_size"] == 3000 and mem["after_query_rss_mb"] >= mem["opened_rss_mb"] > 0


def test_opening_does_not_read_the_codes(tmp_path):
    """A memory-mapped open (no checksum pass) adds far less resident memory than the codes' size."""
    import numpy as np

    from hbvpr.bench.map_search import opened_rss_mb

    rng = np.random.default_rng(0)
    m = padded_map(rng.integers(0, 256, (10, 1152), dtype=np.uint8), 60000)  # 66 MB of codes
    m.save(tmp_path / "big.hbmap")
    mem = opened_rss_mb(tmp_path / "big.hbmap", m.codes([5])[0], verify=False)
    assert mem["opened_rss_mb"] - mem["rss_before_mb"] < 10, mem
    assert mem["after_query_rss_mb"] - mem["rss_before_mb"] > 50, mem  # the probe sees reads: a query reads all
    verified = opened_rss_mb(tmp_path / "big.hbmap", m.codes([5])[0], verify=True)
    assert verified["opened_rss_mb"] - verified["rss_before_mb"] < 10, verified  # checksums unmap what they read


def test_disk_map_equals_the_padded_map_and_is_memory_mapped(tmp_path):
    import mmap

    import numpy as np

    from hbvpr.bench.map_search import disk_map

    rng = np.random.default_rng(1)
    real = rng.integers(0, 256, (7, 1152), dtype=np.uint8)
    m = disk_map(real, 5000, tmp_path)
    assert len(m) == 5000 and m.path == tmp_path / "padded.hbmap"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["padded.hbmap"]  # the scratch codes are gone
    (first, block), = list(m.places.code_blocks(0, 5000))
    owner = block
    while isinstance(owner, np.ndarray) and owner.base is not None:
        owner = owner.base
    assert isinstance(owner, mmap.mmap)  # the codes are read from the file, not held in memory
    ids = np.array([0, 6, 7, 4999])
    np.testing.assert_array_equal(m.codes(ids), padded_map(real, 5000).codes(ids))


def test_large_maps_are_benchmarked_from_disk(tmp_path, monkeypatch):
    """Above DISK_MAP_PLACES the map is searched memory-mapped; records say so and carry resident memory."""
    import numpy as np

    from hbvpr.bench import map_search

    rng = np.random.default_rng(2)
    real = rng.integers(0, 256, (40, 1152), dtype=np.uint8)
    qry = real[:5] ^ np.packbits(rng.random((5, 9216)) < 0.1, axis=1)
    monkeypatch.setattr(map_search, "real_codes", lambda *a, **k: (real, qry, "synthetic"))
    monkeypatch.setattr(map_search, "loop_step_records", lambda *a, **k: [])
    monkeypatch.setattr(map_search, "DISK_MAP_PLACES", 2000)
    records = map_search.run_map_search([1000, 3000], threads=(1,), repeats=2, backends=["exact"])
    timed = {(r["map_size"], r["batch"]): r for r in records if r["backend"] == "map-exact"}
    assert set(timed) == {(1000, 1), (1000, 64), (3000, 1), (3000, 64)}
    assert not timed[1000, 1]["on_disk"] and timed[3000, 1]["on_disk"]
    for r in timed.values():
        assert r["recall_at_1"] == 1.0 and r["rss_anon_mb"] > 0 and r["rss_file_mb"] >= 0
    (opened,) = [r for r in records if r["backend"] == "map-open"]
    assert opened["map_size"] == 3000 and opened["after_query_rss_mb"] > opened["opened_rss_mb"] > 0


def test_disk_map_needs_room_for_the_codes_twice(tmp_path, monkeypatch):
    import shutil
    from collections import namedtuple

    import numpy as np

    from hbvpr.bench.map_search import disk_map
    from hbvpr.errors import HbvprError

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(10 << 30, 0, 1 << 30))  # 1 GiB free
    with pytest.raises(HbvprError, match=r"needs 2\.2 GiB free there, 1\.0 GiB are \(set TMPDIR"):
        disk_map(np.zeros((3, 1152), np.uint8), 1_000_000, tmp_path)
    assert list(tmp_path.iterdir()) == []  # nothing written
