"""The fast paths of extraction and evaluation give the same numbers as the plain ones.

Replica workers vs the decode-pool pipeline, ``prepare_into`` vs ``prepare``, memory-mapped cache reads,
background cache writes, the background warm-up, and the PR-curve points in the results / JSON.
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from hbvpr.vpr.cache import DescriptorCache
from hbvpr.fileio import json_text
from hbvpr.vpr.evaluate import _WarmUp, evaluate
from hbvpr.vpr.extract import extract
from hbvpr.vpr.images import list_images, read_rgb
from hbvpr.vpr.metrics import pr_curve, pr_summary



def _replicated_class(tiny_class):
    class ReplicatedTiny(tiny_class):
        """The conftest's TinyDescriber offering ``replicas(n)``; can fail on a given call."""

        hooks = frozenset({"replicas"})

        def __init__(self, name: str = "tiny", fail_on_call: int | None = None):
            super().__init__(name)
            self.fail_on_call = fail_on_call
            self._copies: list = []

        def replicas(self, n: int):
            while len(self._copies) < n:
                self._copies.append(ReplicatedTiny(self.name, self.fail_on_call))
            return self._copies[:n]

        def describe(self, batch):
            if self.fail_on_call is not None and self.describe_calls == self.fail_on_call:
                raise RuntimeError("describer failed")
            time.sleep(0.02)  # slow enough that both workers get batches
            return super().describe(batch)

    return ReplicatedTiny


@pytest.fixture
def tiny_class(tiny):
    return type(tiny)


@pytest.fixture
def replicated(tiny_class):
    return _replicated_class(tiny_class)


def _files(small_folders):
    ref, _ = small_folders
    return list_images(ref)


def test_replica_schedule_equals_pipeline_and_uses_every_worker(small_folders, tiny, replicated):
    files = _files(small_folders)
    plain = extract(tiny, files, batch_size=2, threads=2, progress=False)
    rep = replicated()
    fast = extract(rep, files, batch_size=2, threads=2, progress=False)
    assert np.array_equal(fast.descriptors, plain.descriptors) and fast.keep.all()
    copies = rep.replicas(2)
    assert rep.describe_calls == 0  # only the replicas work
    assert sum(c.described_images for c in copies) == len(files)
    assert sum(c.describe_calls for c in copies) == -(-len(files) // 2)
    assert all(c.described_images > 0 for c in copies), "one worker did nothing"


def test_replica_schedule_skips_bad_images_in_order(small_folders, tiny_class, replicated):
    ref, _ = small_folders
    (ref / "0000a.png").write_bytes(b"not an image")  # sorts first
    (ref / "zzzz.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 20)
    files = list_images(ref)
    plain = extract(tiny_class(), files, batch_size=3, threads=2, skip_bad_images=True, progress=False)
    with pytest.warns(UserWarning, match="skipping unreadable image"):
        fast = extract(replicated(), files, batch_size=3, threads=2, skip_bad_images=True, progress=False)
    assert np.array_equal(fast.keep, plain.keep) and not fast.keep[0] and not fast.keep[-1]
    assert fast.bad_files == plain.bad_files == [str(files[0]), str(files[-1])]
    assert np.array_equal(fast.descriptors, plain.descriptors)
    with pytest.raises(Exception, match="0000a.png"):
        extract(replicated(), files, batch_size=3, threads=2, progress=False)


def test_replica_worker_error_reaches_the_caller(small_folders, replicated):
    files = _files(small_folders)
    with pytest.raises(RuntimeError, match="describer failed"):
        extract(replicated(fail_on_call=1), files, batch_size=1, threads=2, progress=False)


def test_engine_replicas_and_prepare_into_are_exact(small_folders, models_dir, monkeypatch, lce_model_path):
    lce_model_path("HB12-FN")
    monkeypatch.setenv("HBVPR_MODELS", str(models_dir))
    from hbvpr.vpr.describers import get_describer

    d = get_describer("HB12-FN", threads=2)
    files = _files(small_folders)[:6]
    images = [read_rgb(p) for p in files]
    rng = np.random.default_rng(0)
    images.append(rng.integers(0, 256, (50, 70, 3), dtype=np.uint8))
    images.append(np.arange(256, dtype=np.uint8).reshape(16, 16, 1).repeat(3, axis=2))  # every pixel value
    out = np.empty((227, 227, 3), np.float32)
    for img in images + [images[0][:, :, 0]]:  # the gray image goes through prepare()
        d.prepare_into(img, out)
        assert np.array_equal(out, d.prepare(img))
    direct = d.describe(np.stack([d.prepare(read_rgb(p)) for p in files]))
    fast = extract(d, files, batch_size=4, threads=2, progress=False)
    assert np.array_equal(fast.descriptors, direct)
    assert len(d.replicas(2)) == 2 and all(r.model.threads == 1 for r in d.replicas(2))
    assert d.replicas(2)[0].cache_key() == d.cache_key()


def test_cache_reads_are_read_only_maps_and_background_writes_complete(small_folders, cache_env, tiny_class):
    files = _files(small_folders)
    cache = DescriptorCache()
    first = extract(tiny_class(), files, cache=cache, progress=False, store_in_background=True)
    cache.flush()
    assert not cache._pending
    again = extract(tiny_class(), files, cache=DescriptorCache(), progress=False)
    assert again.cache_hit and np.array_equal(again.descriptors, first.descriptors)
    assert isinstance(again.descriptors, np.memmap) and not again.descriptors.flags.writeable


def test_warm_up_runs_in_background_and_ignores_errors(tiny_class):
    calls = []

    class Warm(tiny_class):
        hooks = frozenset({"warm_up"})

        def warm_up(self):
            calls.append(threading.current_thread().name)

    class Broken(tiny_class):
        hooks = frozenset({"warm_up"})

        def warm_up(self):
            raise RuntimeError("no kernels")

    class Undeclared(tiny_class):
        def warm_up(self):  # not in hooks: never called
            calls.append("undeclared")

    w = _WarmUp(Warm())
    assert calls == []  # started by start() (or wait()), not on construction
    w.start()
    w.start()
    w.wait()
    assert calls == ["hbvpr-warm-up"]
    _WarmUp(Broken()).wait()  # the real describe call reports such errors
    _WarmUp(tiny_class()).wait()  # no warm_up hook: nothing to do
    _WarmUp(Undeclared()).wait()
    assert calls == ["hbvpr-warm-up"]


def test_results_carry_the_pr_curve_the_auc_integrates(small_folders, cache_env, tiny):
    ref, query = small_folders
    (res,) = evaluate([tiny], ref=ref, query=query, tolerance=1, progress=False)
    curve = res["pr_curve"]
    assert len(curve["recall"]) == len(curve["precision"]) <= res["n_query"] + 1
    assert (curve["recall"][0], curve["precision"][0]) == (0.0, 1.0)
    assert np.trapezoid(curve["precision"], curve["recall"]) == pytest.approx(res["auc"], abs=1e-12)
    assert all(isinstance(v, float) for v in curve["recall"] + curve["precision"])


def test_pr_curve_points_hand_worked():
    # scores 0.9 (correct), 0.8 and 0.8 tied (one correct), 0.5 (wrong): thresholds 0.9, 0.8, 0.5
    c = pr_curve(np.array([0.9, 0.8, 0.8, 0.5]), np.array([True, False, True, False]))
    from hbvpr.vpr.evaluate import pr_curve_points

    pts = pr_curve_points(c)
    assert pts == {"recall": [0.0, 0.5, 1.0, 1.0], "precision": [1.0, 1.0, 2 / 3, 0.5],
                   "threshold": [None, 0.9, 0.8, 0.5]}  # each point's score threshold; none for the end point
    assert pr_summary(c)[3] == pytest.approx(0.5 * 1.0 + 0.5 * (1.0 + 2 / 3) / 2)


def test_json_text_round_trips_with_number_lists_on_one_line():
    obj = {"results": [{"method": "m", "recall_at": {"1": 0.5}, "pr_curve": {"recall": [0.0, 0.25, 1.0],
                                                                             "precision": [1.0, 1.0, 0.5]},
                        "skipped_images": [], "describe_ms": None, "cache_hit": True}], "empty": {}}
    text = json_text(obj)
    assert json.loads(text) == obj
    assert '"recall": [0.0, 0.25, 1.0]' in text and '"skipped_images": []' in text
    assert text.count("\n") == 17


def test_cli_json_has_the_curve_on_two_lines(small_folders, cache_env, tmp_path, monkeypatch, tiny_class):
    from hbvpr.cli import main
    from hbvpr.vpr.describers import registry as methods

    ref, query = small_folders
    monkeypatch.setattr(methods, "get_describer", lambda name, **_: tiny_class(name))
    monkeypatch.setattr(methods, "method_kind", lambda name: "trainless")
    out = tmp_path / "o.json"
    assert main(["evaluate", "-m", "tiny", "--ref", str(ref), "--query", str(query), "--tolerance", "1",
                 "--quiet", "--json", str(out)]) == 0
    text = out.read_text()
    (res,) = json.loads(text)["results"]
    recall_line = next(line for line in text.splitlines() if '"recall": [' in line)
    assert json.loads(recall_line.split(": ", 1)[1].rstrip(",")) == res["pr_curve"]["recall"]
    assert res["auc"] == pytest.approx(np.trapezoid(res["pr_curve"]["precision"], res["pr_curve"]["recall"]))


@pytest.mark.parametrize("metric", ["cosine", "hamming"])
def test_banded_dense_matching_equals_one_gemm(metric):
    from hbvpr.vpr.matching import PARALLEL_MIN_ROWS, _Similarity, dense_similarity, match, pack_signs

    rng = np.random.default_rng(1)
    q = rng.standard_normal((2 * PARALLEL_MIN_ROWS + 37, 96)).astype(np.float32)
    r = rng.standard_normal((300, 96)).astype(np.float32)
    if metric == "hamming":
        q, r, n_bits = pack_signs(q), pack_signs(r), 96
    else:
        n_bits = None
    sim = _Similarity(q, r, metric, n_bits)
    one = sim.block(0, len(q), 0, len(r), sim.ref_block(0, len(r)))
    banded = dense_similarity(sim, threads=2)
    # the bands depend on n_q only, so every thread count makes the same BLAS calls: bit-identical
    assert banded.dtype == one.dtype and np.array_equal(dense_similarity(sim, threads=1), banded)
    assert np.array_equal(dense_similarity(sim, threads=5), banded)
    if metric == "hamming":  # integer dot products below 2**24: exact whatever the blocking
        assert np.array_equal(banded, one)
    else:  # one GEMM of another height may be blocked differently by BLAS: equal to float32 rounding
        np.testing.assert_allclose(banded, one, rtol=0, atol=96 * np.finfo(np.float32).eps)
    m = match(q, r, metric=metric, n_bits=n_bits, matcher="dense", threads=3)
    assert np.array_equal(m.best_index, np.argmax(banded, axis=1))
    if metric == "hamming":  # exact: S = 1 - 2 * hamming / D
        ham = np.array([[np.count_nonzero(np.unpackbits(a ^ b)) for b in r] for a in q[:5]])
        assert np.array_equal(banded[:5], (1 - 2 * ham / 96).astype(np.float32))
