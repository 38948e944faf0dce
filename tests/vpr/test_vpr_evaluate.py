"""`hbvpr evaluate` and hbvpr.evaluate: precomputed scores, custom folders, errors, plots, JSON."""

from __future__ import annotations

import json
import os
import pickle

import numpy as np
import pytest

import hbvpr
from hbvpr.cli import main
from hbvpr.vpr.describers import BaseDescriber
from hbvpr.vpr.evaluate import evaluate

CORRIDOR = {  # spec section 1.5: TP%, AUC, EP, R@1, R@5
    "HOG": (47.7, 0.697, 0.519, 0.477, 0.721),
    "CoHOG": (62.2, 0.687, 0.522, 0.622, 0.892),
    "CALC": (32.4, 0.788, 0.611, 0.324, 0.486),
    "NetVLAD": (67.6, 0.822, 0.553, 0.676, 0.937),
}


@pytest.mark.parametrize("technique", sorted(CORRIDOR))
@pytest.mark.parametrize("gt_format", ["npy", "csv"])
def test_corridor_through_cli_similarity(data_dir, tmp_path, capsys, technique, gt_format):
    z = np.load(data_dir / "vprbench_corridor_scores" / f"{technique}.npz")
    s_path = tmp_path / "S.npy"
    np.save(s_path, z["similarity"])
    if gt_format == "npy":
        gt_path = tmp_path / "gt.npy"
        np.save(gt_path, z["gt"])
    else:
        gt_path = tmp_path / "gt.csv"
        q, r = np.nonzero(z["gt"])
        gt_path.write_text("query,ref\n" + "".join(f"{a},{b}\n" for a, b in zip(q, r)))
    out = tmp_path / "out.json"
    rc = main(["evaluate", "--similarity", str(s_path), "--gt", str(gt_path), "--method", technique,
               "--dataset", "corridor", "--json", str(out)])
    assert rc == 0
    (res,) = json.loads(out.read_text())["results"]
    tp, auc, ep, r1, r5 = CORRIDOR[technique]
    assert (res["method"], res["dataset"], res["n_query"], res["n_ref"]) == (technique, "corridor", 111, 111)
    assert round(res["tp_pct"], 1) == tp and round(res["auc"], 3) == auc and round(res["ep"], 3) == ep
    assert round(res["recall_at"]["1"], 3) == r1 and round(res["recall_at"]["5"], 3) == r5
    assert set(res["recall_at"]) == {"1", "5", "10", "20"}
    table = capsys.readouterr().out
    assert f"{ep:.3f}" in table and f"{tp:.1f}" in table


def _err(capsys, argv):
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.startswith("hbvpr: error: ") and "Traceback" not in err
    return err


def test_cli_errors_are_clean(tmp_path, capsys, small_folders):
    ref, query = small_folders
    s = tmp_path / "S.npy"
    np.save(s, np.zeros((3, 4)))
    gt = tmp_path / "gt.npy"
    np.save(gt, np.zeros((3, 5), bool))
    assert "3 queries x 5 references" in _err(capsys, ["evaluate", "--similarity", str(s), "--gt", str(gt)])
    assert "needs --gt" in _err(capsys, ["evaluate", "--similarity", str(s)])
    assert "not found" in _err(capsys, ["evaluate", "--similarity", str(tmp_path / "none.npy"), "--gt", str(gt)])
    assert "unknown method" in _err(capsys, ["evaluate", "-m", "NoSuchNet", "--ref", str(ref), "--query",
                                             str(query), "--tolerance", "1"])
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "holds no images" in _err(capsys, ["evaluate", "-m", "HOG", "--ref", str(empty), "--query", str(query),
                                              "--tolerance", "1"])
    assert "exactly one image source" in _err(capsys, ["evaluate", "-m", "HOG"])


def test_malicious_gt_through_cli(tmp_path, capsys, small_folders):
    ref, query = small_folders
    marker = tmp_path / "pwned"
    header = np.lib.format.header_data_from_array_1_0(np.empty((6, 2), dtype=object))
    gt = tmp_path / "ground_truth_new.npy"
    with open(gt, "wb") as fh:
        np.lib.format.write_array_header_1_0(fh, header)
        fh.write(b"cos\nsystem\n(S'touch " + str(marker).encode() + b"'\ntR.")
    err = _err(capsys, ["evaluate", "-m", "HOG", "--ref", str(ref), "--query", str(query), "--gt", str(gt)])
    assert "refused" in err and "os.system" in err
    assert not marker.exists()
    pickle.loads(b"cos\nsystem\n(S'touch " + str(marker).encode() + b"'\ntR.")  # plain pickle runs it
    assert marker.exists()


def test_api_with_custom_describer_cache_plot(tiny, pairwise, small_folders, cache_env, tmp_path):
    ref, query = small_folders
    plots = tmp_path / "plots"
    results = evaluate([tiny, pairwise], ref=ref, query=query, tolerance=1, plot_dir=plots, progress=False)
    assert [r["method"] for r in results] == ["tiny", "pairwise"]
    assert results[1]["similarity"] == "describer" and results[0]["similarity"] == "cosine"
    for r in results:
        assert (r["n_ref"], r["n_query"]) == (12, 6)
        assert 0 <= r["ep"] <= 1 and 0 <= r["auc"] <= 1 and r["describe_ms"] > 0 and r["total_s"] > 0
        assert r["recall_at"]["1"] == pytest.approx(r["tp_pct"] / 100)
        assert r["recall_at"]["20"] == 1.0  # n_ref = 12 < 20: every query has a match
    (png,) = plots.glob("pr_*.png")  # one figure for the one dataset, both methods
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    again = evaluate([tiny], ref=ref, query=query, tolerance=1, progress=False)
    assert again[0]["cache_hit"] and again[0]["tp_pct"] == results[0]["tp_pct"]
    assert hbvpr.evaluate is evaluate


def test_skip_bad_images_reindexes_gt(tiny, small_folders, cache_env):
    ref, query = small_folders
    names = sorted(p.name for p in ref.iterdir())
    # corrupt the reference frame at position 5: with tolerance 0 the query aligned with it loses its match
    (ref / names[5]).write_bytes((ref / names[5]).read_bytes()[:100])
    from hbvpr.errors import HbvprError

    with pytest.raises(HbvprError, match=names[5]):
        evaluate([tiny], ref=ref, query=query, tolerance=0, progress=False)
    with pytest.warns(UserWarning, match="skipping unreadable image"):
        (res,) = evaluate([tiny], ref=ref, query=query, tolerance=0, skip_bad_images=True, progress=False)
    assert (res["n_ref"], res["n_query"]) == (11, 6) and res["skipped_images"][0].endswith(names[5])
    assert res["recall_at"]["20"] == pytest.approx(5 / 6)  # query 5's only correct reference is gone


def test_binary_option_reports_packed_size(tiny, small_folders, cache_env):
    ref, query = small_folders
    (res,) = evaluate([tiny], ref=ref, query=query, tolerance=1, binary=True, progress=False)
    assert res["similarity"] == "hamming" and res["bytes_per_image"] == 128 // 8


def test_list_and_recall_denominator(capsys, data_dir, tmp_path):
    assert main(["evaluate", "--list"]) == 0
    out = capsys.readouterr().out
    assert "HB12-FN" in out and "CoHOG-vprbench" in out and "nordland_sample" in out and "combined" in out
    z = np.load(data_dir / "vprbench_corridor_scores" / "CALC.npz")
    np.save(tmp_path / "S.npy", z["similarity"])
    np.save(tmp_path / "gt.npy", z["gt"])
    (vb,) = evaluate(similarity=tmp_path / "S.npy", gt=tmp_path / "gt.npy")
    (tut,) = evaluate(similarity=tmp_path / "S.npy", gt=tmp_path / "gt.npy", recall_denominator="queries")
    assert vb["tp_pct"] == tut["tp_pct"] and vb["p_r0"] == tut["p_r0"]
    assert tut["r_p100"] == pytest.approx(vb["r_p100"] * vb["tp_pct"] / 100)  # max recall = TP%, not 1
    assert tut["auc"] < vb["auc"]


def test_binary_warns_when_signs_carry_nothing(small_folders, cache_env):
    ref, query = small_folders

    class Positive(BaseDescriber):
        name, kind = "positive", "trainless"

        def cache_key(self):
            return {"method": "positive"}

        def prepare(self, rgb):
            return rgb[:4, :4].astype(np.float32)

        def describe(self, batch):
            return batch.reshape(len(batch), -1) + 1.0

    with pytest.warns(UserWarning, match="sign bits of positive are the same"):
        evaluate([Positive()], ref=ref, query=query, tolerance=1, binary=True, progress=False)


def test_per_query_rows_and_pr_thresholds(small_folders, tiny, cache_env):
    from hbvpr.vpr.evaluate import evaluate

    ref, query = small_folders
    res = evaluate([tiny], ref=ref, query=query, tolerance=1, progress=False, per_query=True)[0]
    rows = res["per_query"]
    assert len(rows) == res["n_query"] == 6
    assert [r["query"] for r in rows] == sorted(p.name for p in query.iterdir())
    tp = sum(r["correct"] for r in rows)
    assert 100 * tp / len(rows) == pytest.approx(res["tp_pct"])
    for r in rows:
        assert (r["first_correct_rank"] == 1) == r["correct"]
        assert r["n_correct_refs"] >= 1
    curve = res["pr_curve"]
    assert curve["threshold"][0] is None and len(curve["threshold"]) == len(curve["recall"])
    # point i accepts the queries whose best score is >= threshold i: its precision is theirs
    for t, p in zip(curve["threshold"][1:], curve["precision"][1:]):
        accepted = [r for r in rows if r["score"] >= t]
        assert p == pytest.approx(sum(r["correct"] for r in accepted) / len(accepted))
    assert res["precision_at"]["1"] == pytest.approx(res["tp_pct"] / 100)


@pytest.mark.parametrize("bad", ["loop", "dangling", "huge_header"])
def test_symlink_loops_and_hostile_headers_are_named_or_skipped(tiny, small_folders, cache_env, bad):
    ref, query = small_folders
    if bad == "loop":  # a.png -> b.png -> a.png: the folder stays listable
        os.symlink(ref / "zz_b.png", ref / "zz_a.png")
        os.symlink(ref / "zz_a.png", ref / "zz_b.png")
        name, reason = "zz_a.png", "Too many levels of symbolic links"
    elif bad == "dangling":
        os.symlink(ref / "missing.png", ref / "zz_a.png")
        name, reason = "zz_a.png", "No such file"
    else:
        (ref / "zz_a.png").write_bytes(b"P6\n100000 100000\n255\n")  # a 21-byte PPM header
        name, reason = "zz_a.png", "declares 100000x100000 = 10,000,000,000 pixels, above the limit of 100,000,000"
    from hbvpr.errors import HbvprError

    with pytest.raises(HbvprError, match=f"{name}: {reason}"):
        evaluate([tiny], ref=ref, query=query, tolerance=0, progress=False)
    with pytest.warns(UserWarning, match="skipping unreadable image"):
        (res,) = evaluate([tiny], ref=ref, query=query, tolerance=0, skip_bad_images=True, progress=False)
    assert res["n_ref"] == 12 and any(s.endswith(name) for s in res["skipped_images"])
