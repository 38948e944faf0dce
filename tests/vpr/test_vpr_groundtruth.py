"""Ground truth: tolerance rule, the file formats, size checks and the restricted unpickler."""

from __future__ import annotations

import os

import numpy as np
import pytest

from hbvpr.errors import HbvprError
from hbvpr.vpr import groundtruth as g


def test_tolerance_is_inclusive_and_clipped():
    gt = g.from_tolerance([0, 5, 9], np.arange(10), 2)
    assert [gt.refs(q).tolist() for q in range(3)] == [[0, 1, 2], [3, 4, 5, 6, 7], [7, 8, 9]]


def test_frame_tolerance_with_gaps():
    gt = g.from_tolerance([17908], [17901, 17902, 17903, 17913, 17914], 5)
    assert gt.refs(0).tolist() == [2, 3]  # 17903 and 17913 are 5 frames away; 17902 is 6


def test_contains_and_dense_roundtrip():
    dense = np.array([[1, 0, 1], [0, 0, 0], [0, 1, 0]], bool)
    gt = g.GroundTruth.from_dense(dense)
    np.testing.assert_array_equal(gt.to_dense(), dense)
    assert gt.contains([0, 0, 1, 2], [0, 1, 2, 1]).tolist() == [True, False, False, True]
    assert gt.has_match().tolist() == [True, False, True]


def test_subset_reindexes():
    gt = g.from_tolerance(np.arange(4), np.arange(4), 1)
    sub = gt.subset(np.array([1, 0, 1, 1], bool), np.array([1, 1, 0, 1], bool))
    # kept refs 0,1,3 -> 0,1,2; kept queries 0,2,3
    assert [sub.refs(q).tolist() for q in range(3)] == [[0, 1], [1, 2], [2]]


def _vprbench_array(rows):
    arr = np.empty((len(rows), 2), dtype=object)
    for i, (q, refs) in enumerate(rows):
        arr[i, 0], arr[i, 1] = q, refs
    return arr


def test_vprbench_npy(tmp_path):
    path = tmp_path / "ground_truth_new.npy"
    rows = [(0, [0, 1]), (1, [np.int64(0), 1, 2]), (2, [-1]), (3, [2, 3, 4, 5])]  # 4, 5: unclipped top
    np.save(path, _vprbench_array(rows), allow_pickle=True)
    gt = g.load_vprbench_npy(path, 4, 4)
    assert [gt.refs(q).tolist() for q in range(4)] == [[0, 1], [0, 1, 2], [], [2, 3]]


def test_vprbench_size_mismatch(tmp_path):
    path = tmp_path / "ground_truth_new.npy"
    np.save(path, _vprbench_array([(0, [0]), (1, [1])]), allow_pickle=True)
    with pytest.raises(HbvprError, match="2 query rows but the query folder holds 3"):
        g.load_vprbench_npy(path, 3, 3)
    np.save(path, _vprbench_array([(0, [0]), (1, [500])]), allow_pickle=True)
    with pytest.raises(HbvprError, match="refers to reference 500"):
        g.load_vprbench_npy(path, 2, 3)


class _Evil:
    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_malicious_pickle_is_refused_without_running(tmp_path):
    marker = tmp_path / "pwned"
    evil = _Evil()
    evil.marker = marker
    arr = _vprbench_array([(0, [0])])
    arr[0, 1] = evil
    path = tmp_path / "ground_truth_new.npy"
    np.save(path, arr, allow_pickle=True)
    with pytest.raises(HbvprError, match="refused"):
        g.load_vprbench_npy(path, 1, 1)
    assert not marker.exists()


def test_raw_pickle_payload_is_refused(tmp_path):
    marker = tmp_path / "pwned2"
    header = np.lib.format.header_data_from_array_1_0(np.empty((1, 2), dtype=object))
    path = tmp_path / "gt.npy"
    code = f"__import__('os').system('touch {marker}')"
    payload = b"cbuiltins\neval\n(S'" + code.encode() + b"'\ntR."  # protocol-0 eval(code)
    with open(path, "wb") as fh:
        np.lib.format.write_array_header_1_0(fh, header)
        fh.write(payload)
    with pytest.raises(HbvprError, match="refused"):
        g.load_vprbench_npy(path, 1, 1)
    assert not marker.exists()


def test_tutorial_npz(tmp_path):
    hard = np.zeros((4, 3), bool)  # [n_ref, n_query]
    hard[0, 0] = hard[2, 1] = hard[3, 2] = True
    soft = hard.copy()
    soft[1, 0] = True
    path = tmp_path / "GT.npz"
    np.savez(path, GThard=hard, GTsoft=soft)
    gt = g.load_tutorial_npz(path, 3, 4)
    assert [gt.refs(q).tolist() for q in range(3)] == [[0], [2], [3]]
    with pytest.raises(HbvprError, match="GThard is 4 refs x 3 queries"):
        g.load_tutorial_npz(path, 4, 4)


def test_csv_pairs_by_index_and_name(tmp_path):
    path = tmp_path / "gt.csv"
    path.write_text("query,ref\n0,1\nb.png,a.png\n1,2\n")
    gt = g.load_csv(path, ["a.png", "b.png"], ["a.png", "b.png", "c.png"])
    assert [gt.refs(q).tolist() for q in range(2)] == [[1], [0, 2]]
    path.write_text("0,7\n")
    with pytest.raises(HbvprError, match="line 1: .7. is no reference file name, stem or index 0..1"):
        g.load_csv(path, ["a"], ["a", "b"])


def test_load_gt_file_errors(tmp_path):
    with pytest.raises(HbvprError, match="not found"):
        g.load_gt_file(tmp_path / "nope.npy", ["a"], ["a"])
    bad = tmp_path / "gt.npy"
    bad.write_bytes(b"not numpy at all")
    with pytest.raises(HbvprError, match="not a .npy"):
        g.load_gt_file(bad, ["a"], ["a"])
    dense = tmp_path / "dense.npy"
    np.save(dense, np.ones((2, 3), bool))
    with pytest.raises(HbvprError, match="2 queries x 3 references"):
        g.load_gt_file(dense, ["a"] * 3, ["a"] * 3)


@pytest.mark.parametrize("bad, found", [
    (np.array([[0.9, 0.1], [0.2, 0.8]], np.float32), "float32 .a similarity matrix"),
    (np.array([[1, 2], [0, 1]]), r"values in \[0, 2\]"),
    (np.array([[np.nan, 1.0], [0.0, 1.0]]), "float64"),
    (np.array([["a", "b"], ["c", "d"]]), "<U1"),
    (np.array([[1j, 0], [0, 1]]), "complex128"),
])
def test_dense_gt_must_be_bool_or_01_ints(tmp_path, bad, found):
    path = tmp_path / "dense.npy"
    np.save(path, bad)
    with pytest.raises(HbvprError, match=f"dense.npy.*must be boolean or 0/1 integers, found.*{found}"):
        g.load_gt_file(path, ["a", "b"], ["a", "b"])
    np.savez(tmp_path / "GT.npz", GThard=bad.T)
    with pytest.raises(HbvprError, match="GThard must be boolean or 0/1 integers"):
        g.load_tutorial_npz(tmp_path / "GT.npz", 2, 2)


def test_dense_gt_01_integers_are_accepted(tmp_path):
    path = tmp_path / "dense.npy"
    np.save(path, np.array([[0, 1], [1, 0]], np.uint8))
    gt = g.load_gt_file(path, ["a", "b"], ["a", "b"])
    assert [gt.refs(q).tolist() for q in range(2)] == [[1], [0]]


def test_csv_line_length_is_bounded(tmp_path):
    path = tmp_path / "gt.csv"
    path.write_text("0,0\n" + "1," + "9" * 200_000 + "\n")
    with pytest.raises(HbvprError, match="gt.csv line 2 is longer than 65536 characters"):
        g.load_csv(path, ["a", "b"], ["a"])
