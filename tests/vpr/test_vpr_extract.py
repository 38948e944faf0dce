"""Extraction and the descriptor cache: batching, cache hits, invalidation, corruption, bad images."""

from __future__ import annotations

import os
import warnings

import numpy as np
import pytest

from hbvpr.errors import HbvprError
from hbvpr.vpr.cache import CacheEntry, DescriptorCache
from hbvpr.vpr.extract import extract, measure_describe_ms
from hbvpr.vpr.images import BadImageError, list_images, read_rgb


def _direct(describer, files):
    return describer.describe(np.stack([describer.prepare(read_rgb(p)) for p in files]))


@pytest.mark.parametrize("batch_size,threads", [(1, 1), (5, 2), (64, 3)])
def test_batched_threaded_equals_direct(tiny, small_folders, batch_size, threads):
    files = list_images(small_folders[0])
    out = extract(tiny, files, batch_size=batch_size, threads=threads, progress=False)
    assert tiny.describe_calls == -(-len(files) // batch_size)
    np.testing.assert_array_equal(out.descriptors, _direct(tiny, files))
    assert out.keep.all() and not out.cache_hit


def test_cache_hit_and_invalidation(tiny, small_folders, cache_env):
    files = list_images(small_folders[0])
    cache = DescriptorCache()
    first = extract(tiny, files, cache=cache, progress=False)
    calls = tiny.described_images
    second = extract(tiny, files, cache=cache, progress=False)
    assert second.cache_hit and tiny.described_images == calls
    np.testing.assert_array_equal(first.descriptors, second.descriptors)
    assert str(cache.root).startswith(str(cache_env))
    # touching a file (new mtime) invalidates the entry
    st = os.stat(files[3])
    os.utime(files[3], ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    third = extract(tiny, files, cache=cache, progress=False)
    assert not third.cache_hit and tiny.described_images == 2 * calls


def test_corrupt_cache_entry_is_recomputed(tiny, small_folders, cache_env):
    files = list_images(small_folders[0])
    cache = DescriptorCache()
    good = extract(tiny, files, cache=cache, progress=False).descriptors
    key = cache.key(tiny.cache_key(), files)
    path = cache.path(key)
    for corrupt in (lambda b: b[: len(b) // 2], lambda b: b[:-200] + bytes(200), lambda b: b"garbage"):
        path.write_bytes(corrupt(path.read_bytes()))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            out = extract(tiny, files, cache=cache, progress=False)
        assert not out.cache_hit
        assert any("corrupt descriptor cache" in str(w.message) for w in caught)
        np.testing.assert_array_equal(out.descriptors, good)
        assert cache.load(key) is not None  # rewritten, whole
    record = path.with_suffix(".json")
    record.write_text(record.read_text()[:10])  # torn JSON record
    with pytest.warns(UserWarning, match="corrupt descriptor cache"):
        out = extract(tiny, files, cache=cache, progress=False)
    assert not out.cache_hit and cache.load(key) is not None


def test_checksum_mismatch_detected(tiny, small_folders, cache_env):
    files = list_images(small_folders[0])
    cache = DescriptorCache()
    extract(tiny, files, cache=cache, progress=False)
    key = cache.key(tiny.cache_key(), files)
    entry = cache.load(key)
    tampered = entry.descriptors.copy()
    tampered[0, 0] += 1
    np.save(cache.path(key), tampered)  # same shape, valid .npy, wrong content
    with pytest.warns(UserWarning, match="corrupt"):
        assert cache.load(key) is None
    assert not cache.path(key).exists()


def test_interrupted_write_leaves_no_entry(tiny, small_folders, cache_env, monkeypatch):
    files = list_images(small_folders[0])
    cache = DescriptorCache()
    key = cache.key(tiny.cache_key(), files)

    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(KeyboardInterrupt):
        cache.store(key, CacheEntry(np.ones((len(files), 4), np.float32), np.ones(len(files), bool), []))
    monkeypatch.undo()
    assert not cache.path(key).with_suffix(".json").exists()
    assert not any(cache.path(key).parent.glob("*.tmp"))  # temp files removed
    assert cache.load(key) is None


def test_interrupted_extraction_leaves_cache_clean(tiny, small_folders, cache_env):
    files = list_images(small_folders[0])

    class Interrupted(type(tiny)):
        def describe(self, batch):
            if self.describe_calls == 1:
                raise KeyboardInterrupt
            return super().describe(batch)

    d = Interrupted("tiny")
    cache = DescriptorCache()
    with pytest.raises(KeyboardInterrupt):
        extract(d, files, batch_size=4, cache=cache, progress=False)
    assert not cache.root.exists() or not any(cache.root.rglob("*.json"))


def _with_bad_images(folder):
    (folder / "0a_text.jpg").write_text("not an image")
    data = next(folder.glob("*.png")).read_bytes()
    (folder / "zz_trunc.png").write_bytes(data[: len(data) // 2])
    return list_images(folder)


def test_bad_images_fail_by_name_or_skip(tiny, small_folders, cache_env):
    files = _with_bad_images(small_folders[0])
    cache = DescriptorCache()
    with pytest.raises(BadImageError, match="0a_text.jpg.*--skip-bad-images"):
        extract(tiny, files, cache=cache, progress=False)
    with pytest.warns(UserWarning, match="skipping unreadable image"):
        out = extract(tiny, files, cache=cache, skip_bad_images=True, progress=False)
    names = [p.name for p in files]
    assert [os.path.basename(b) for b in out.bad_files] == ["0a_text.jpg", "zz_trunc.png"]
    assert out.keep.tolist() == [n not in ("0a_text.jpg", "zz_trunc.png") for n in names]
    good = [p for p, k in zip(files, out.keep) if k]
    np.testing.assert_array_equal(out.descriptors, _direct(tiny, good))
    # the cached entry remembers the bad files: a strict run still fails, a skipping run hits the cache
    with pytest.raises(BadImageError, match="0a_text.jpg"):
        extract(tiny, files, cache=cache, progress=False)
    assert extract(tiny, files, cache=cache, skip_bad_images=True, progress=False).cache_hit


def test_bad_options_and_outputs(tiny, small_folders):
    files = list_images(small_folders[0])
    with pytest.raises(HbvprError, match="batch_size"):
        extract(tiny, files, batch_size=0)
    with pytest.raises(HbvprError, match="threads must"):
        extract(tiny, files, threads=0)

    class Broken(type(tiny)):
        def describe(self, batch):
            return np.zeros((len(batch) + 1, 3))

    with pytest.raises(HbvprError, match="returned shape"):
        extract(Broken("broken"), files, progress=False)


def test_describe_ms_is_batch_one_median(tiny, small_folders):
    files = list_images(small_folders[0])
    ms = measure_describe_ms(tiny, files, samples=5)
    assert 0 < ms < 100
    assert tiny.describe_calls == 6  # one warm-up + 5 timed, each a single image
    assert tiny.described_images == 6
