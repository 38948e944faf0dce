"""Ground truth from positions (25 m rule, UTM file names, positions CSV) and CSV pair ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from hbvpr.errors import HbvprError
from hbvpr.vpr import groundtruth as g
from hbvpr.vpr.datasets import custom_dataset
from hbvpr.vpr.positions import image_positions, utm_from_names


def test_gt_from_positions_hand_worked_25_m():
    # refs: (0,0) (10,0) (30,0) (15,20); query (0,0): distances 0, 10, 30, 25 (the bound is inclusive)
    # query (40,0): distances 40, 30, 10, hypot(25, 20) = 32.02
    ref_xy = [(0, 0), (10, 0), (30, 0), (15, 20)]
    query_xy = [(0, 0), (40, 0)]
    gt = g.gt_from_positions(query_xy, ref_xy, 25)
    assert gt.dtype == bool and gt.shape == (2, 4)
    assert gt.tolist() == [[True, True, False, True], [False, False, True, False]]
    assert g.gt_from_positions(query_xy, ref_xy, 24.999).tolist() == [[True, True, False, False],
                                                                     [False, False, True, False]]
    # blocked computation gives the same matrix
    rng = np.random.default_rng(0)
    q, r = rng.uniform(0, 200, (37, 2)), rng.uniform(0, 200, (23, 2))
    dense = np.linalg.norm(q[:, None] - r[None], axis=2) <= 25
    assert np.array_equal(g.gt_from_positions(q, r, 25, block_rows=5), dense)


@pytest.mark.parametrize("bad", [-1, float("nan"), float("inf")])
def test_gt_from_positions_refuses_bad_radius(bad):
    with pytest.raises(HbvprError, match="^gt_meters must be a finite distance"):
        g.gt_from_positions([(0, 0)], [(0, 0)], bad)


def test_gt_from_positions_refuses_bad_shapes():
    with pytest.raises(HbvprError, match=r"\[n, 2\]"):
        g.gt_from_positions([(0, 0, 0)], [(0, 0)], 25)
    with pytest.raises(HbvprError, match="NaN"):
        g.gt_from_positions([(0, float("nan"))], [(0, 0)], 25)


def test_utm_from_vpr_methods_evaluation_names():
    names = ["@0543256.96@4178906.12@10@S@37.75@-122.51@@@@@@@@.jpg", "x/@543280.00@4178906.12@10@S@.jpg"]
    xy = utm_from_names(names)
    assert xy.tolist() == [[543256.96, 4178906.12], [543280.0, 4178906.12]]
    with pytest.raises(HbvprError, match="no UTM position in the file name"):
        utm_from_names(["frame_0001.jpg"])


def _touch(folder, names):
    folder.mkdir()
    for n in names:
        (folder / n).write_bytes(b"")
    return folder


def test_custom_dataset_from_utm_names(tmp_path):
    ref = _touch(tmp_path / "database", ["@100.0@200.0@.jpg", "@120.0@200.0@.jpg", "@126.0@200.0@.jpg"])
    query = _touch(tmp_path / "queries", ["@101.0@200.0@.jpg"])
    ds = custom_dataset(ref, query, gt_meters=25)
    # distances 1, 19, 25 -> all three; at 20 m only the first two
    assert ds.gt.refs(0).tolist() == [0, 1, 2]
    assert "25 m" in ds.gt_rule and "UTM" in ds.gt_rule
    assert custom_dataset(ref, query, gt_meters=20).gt.refs(0).tolist() == [0, 1]


def test_custom_dataset_from_positions_csv(tmp_path):
    ref = _touch(tmp_path / "summer", ["1.jpg", "2.jpg", "3.jpg"])
    query = _touch(tmp_path / "winter", ["1.jpg", "2.jpg"])
    pos = tmp_path / "pos.csv"
    # header in another order; summer/ and winter/ rows qualified by folder, "3" by stem
    pos.write_text("east,north,image\n0,0,summer/1.jpg\n30,0,summer/2.jpg\n60,0,3\n"
                   "5,0,winter/1.jpg\n55,0,winter/2.jpg\n")
    ds = custom_dataset(ref, query, gt_meters=25, gt_positions=pos)
    assert [ds.gt.refs(q).tolist() for q in range(2)] == [[0, 1], [1, 2]]
    assert str(pos) in ds.gt_rule
    qxy, rxy = image_positions(ds.query_paths, ds.ref_paths, pos)
    assert qxy.tolist() == [[5, 0], [55, 0]] and rxy[2].tolist() == [60, 0]
    pos.write_text("name,x,y\nsummer/1.jpg,0,0\n")
    with pytest.raises(HbvprError, match="no row for image winter/1.jpg"):
        custom_dataset(ref, query, gt_meters=25, gt_positions=pos)
    with pytest.raises(HbvprError, match="gt_positions needs gt_meters"):
        custom_dataset(ref, query, gt_positions=pos)
    with pytest.raises(HbvprError, match="one ground-truth rule"):
        custom_dataset(ref, query, gt_meters=25, tolerance=2)


def test_csv_gt_either_column_order_with_header_names_stems_indices(tmp_path):
    path = tmp_path / "gt.csv"
    queries, refs = ["a.png", "b.png"], ["a.png", "b.png", "c.png"]
    path.write_text("ref,query\n1,0\na.png,b\nc,1\n")  # ref first: index, file name, stems
    gt = g.load_csv(path, queries, refs)
    assert [gt.refs(q).tolist() for q in range(2)] == [[1], [0, 2]]
    path.write_text("database,extra,query\n2,x,a.png\n")  # any order, extra columns ignored
    assert g.load_csv(path, queries, refs).refs(0).tolist() == [2]
    # stems that are numbers are stems first; *_index columns are positions only
    nums_q, nums_r = ["10.jpg", "20.jpg"], ["20.jpg", "10.jpg", "0.jpg"]
    path.write_text("query,ref\n10,20\n")
    assert g.load_csv(path, nums_q, nums_r).refs(0).tolist() == [0]
    path.write_text("query_index,ref_index\n1,0\n")
    assert g.load_csv(path, nums_q, nums_r).refs(1).tolist() == [0]
    path.write_text("query,ref\n0,zzz\n")
    with pytest.raises(HbvprError, match="line 2: 'zzz' is no reference file name, stem or index 0..2"):
        g.load_csv(path, queries, refs)
    path.write_text("query,foo\n0,1\n")
    with pytest.raises(HbvprError, match="header needs a query column"):
        g.load_csv(path, queries, refs)


def test_evaluate_with_gt_meters_on_utm_named_images(tmp_path, small_folders, tiny, cache_env):
    from hbvpr.vpr.evaluate import evaluate

    ref_src, query_src = small_folders
    # frame k of the route at east = 10 * k metres: query k's references within 25 m are frames k-2..k+2
    ref, query = tmp_path / "db", tmp_path / "q"
    ref.mkdir()
    query.mkdir()
    frames = sorted(p.stem for p in ref_src.iterdir())
    for k, stem in enumerate(frames):
        (ref / f"@{10.0 * k:.1f}@0.0@.png").write_bytes((ref_src / f"{stem}.png").read_bytes())
        if (query_src / f"{stem}.png").exists():
            (query / f"@{10.0 * k:.1f}@0.0@.png").write_bytes((query_src / f"{stem}.png").read_bytes())
    by_meters = evaluate([tiny], ref=ref, query=query, gt_meters=25, progress=False)[0]
    by_frames = evaluate([tiny], ref=ref_src, query=query_src, gt=_pairs_csv(tmp_path, ref_src, query_src, 2),
                         progress=False)[0]
    assert "25 m" in by_meters["gt_rule"]
    for key in ("tp_pct", "ep", "auc", "recall_at"):
        assert by_meters[key] == by_frames[key]


def _pairs_csv(tmp_path, ref, query, tolerance):
    refs = sorted(p.name for p in ref.iterdir())
    lines = ["query,ref"]
    for q in sorted(p.name for p in query.iterdir()):
        k = refs.index(q)
        lines += [f"{q},{refs[j]}" for j in range(max(0, k - tolerance), min(len(refs), k + tolerance + 1))]
    path = tmp_path / "pairs.csv"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_positions_csv_line_length_is_bounded(tmp_path):
    from hbvpr.errors import HbvprError
    from hbvpr.vpr.positions import read_positions_csv

    path = tmp_path / "pos.csv"
    path.write_text("a.jpg,1,2\n" + "b.jpg,1," + "9" * 100_000)  # no newline: csv would read it whole
    with pytest.raises(HbvprError, match="pos.csv line 2 is longer than 65536 characters"):
        read_positions_csv(path)
