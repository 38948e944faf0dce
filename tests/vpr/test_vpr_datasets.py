"""Datasets: built-ins, missing layouts, custom folders, bad folders."""

from __future__ import annotations

import numpy as np
import pytest

from hbvpr.errors import HbvprError
from hbvpr.vpr import datasets as d
from hbvpr.vpr.images import BadImageError, list_images, natural_key, read_rgb


@pytest.fixture
def data_env(data_dir, monkeypatch):
    monkeypatch.setenv("HBVPR_DATA", str(data_dir))
    return data_dir


def test_nordland_sample(data_env):
    ds = d.load_dataset("nordland_sample")
    assert (ds.n_ref, ds.n_query) == (86, 33)
    frames_r = [int(p.stem) for p in ds.ref_paths]
    frames_q = [int(p.stem) for p in ds.query_paths]
    assert frames_r == sorted(frames_r)
    for q in range(ds.n_query):
        expected = [r for r in range(ds.n_ref) if abs(frames_r[r] - frames_q[q]) <= 5]
        assert ds.gt.refs(q).tolist() == expected


def test_nordland_64x32(data_env):
    ds = d.load_dataset("nordland_64x32")
    assert (ds.n_ref, ds.n_query) == (3576, 3576)
    assert [p.name for p in ds.ref_paths] == [p.name for p in ds.query_paths]
    assert ds.gt.refs(0).tolist() == [0, 1]
    assert ds.gt.refs(100).tolist() == [99, 100, 101]


@pytest.mark.parametrize("name", ["gardens_point", "sped", "robotcar_seasons", "nordland", "old_city", "combined"])
def test_paper_datasets_absent_explain_layout(tmp_path, monkeypatch, name):
    monkeypatch.setenv("HBVPR_DATA", str(tmp_path))
    with pytest.raises(HbvprError, match="not found under .*Expected layout: .*Obtain it from"):
        d.load_dataset(name)


def test_paper_dataset_layout_is_read(tmp_path, monkeypatch, small_folders):
    ref, query = small_folders
    root = tmp_path / "data"
    (root / "gardens_point").mkdir(parents=True)
    ref.rename(root / "gardens_point" / "day_left")
    query.rename(root / "gardens_point" / "night_right")
    monkeypatch.setenv("HBVPR_DATA", str(root))
    ds = d.load_dataset("gardens_point")
    assert (ds.n_ref, ds.n_query) == (12, 6)
    assert ds.gt.refs(3).tolist() == [1, 2, 3, 4, 5]


def test_combined_is_union_with_fixed_seed(tmp_path, monkeypatch, small_folders):
    ref, query = small_folders
    root = tmp_path / "data"
    monkeypatch.setenv("HBVPR_DATA", str(root))
    monkeypatch.setattr(d, "COMBINED_QUERIES_PER_DATASET", 4)
    monkeypatch.setattr(d, "COMBINED_PARTS", ("gardens_point", "nordland"))
    import shutil

    for name, (r, q) in {"gardens_point": ("day_left", "night_right"), "nordland": ("summer", "winter")}.items():
        shutil.copytree(ref, root / name / r)
        shutil.copytree(query, root / name / q)
    a, b = d.load_dataset("combined"), d.load_dataset("combined")
    assert (a.n_ref, a.n_query) == (24, 8)
    assert a.query_paths == b.query_paths
    # second part's GT is offset by the first part's 12 references
    for q in range(4, 8):
        assert a.gt.refs(q).min() >= 12


def test_unknown_dataset():
    with pytest.raises(HbvprError, match="unknown dataset 'nope'"):
        d.load_dataset("nope")


def test_custom_needs_tolerance_or_gt(small_folders):
    ref, query = small_folders
    with pytest.raises(HbvprError, match="tolerance N"):
        d.custom_dataset(ref, query)
    ds = d.custom_dataset(ref, query, tolerance=0)
    assert ds.gt.refs(2).tolist() == [2]


def test_empty_folder(tmp_path, small_folders):
    ref, _ = small_folders
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("not an image")
    with pytest.raises(HbvprError, match="holds no images"):
        d.custom_dataset(ref, empty, tolerance=1)
    with pytest.raises(HbvprError, match="not found"):
        d.custom_dataset(ref, tmp_path / "missing", tolerance=1)


def test_gt_size_mismatch_names_the_file(small_folders, tmp_path):
    ref, query = small_folders
    path = tmp_path / "GT.npz"
    np.savez(path, GThard=np.eye(5, dtype=bool))
    with pytest.raises(HbvprError, match="GT.npz.*5 refs x 5 queries.*12 references and 6 queries"):
        d.custom_dataset(ref, query, gt=path)


def test_listing_ignores_non_images_and_sorts_naturally(tmp_path, small_folders):
    ref, _ = small_folders
    (ref / "README.txt").write_text("hello")
    (ref / ".hidden.png").write_bytes(b"x")
    assert all(p.suffix == ".png" and not p.name.startswith(".") for p in list_images(ref))
    assert sorted(["img10.png", "img2.png", "img1.png"], key=natural_key) == ["img1.png", "img2.png", "img10.png"]


def test_read_rgb_bad_files(tmp_path, data_dir):
    good = data_dir / "nordland_64x32" / "summer" / "images-00010.png"
    img = read_rgb(good)
    assert img.shape == (32, 64, 3) and img.dtype == np.uint8
    text = tmp_path / "fake.jpg"
    text.write_text("this is not a jpeg")
    trunc = tmp_path / "trunc.png"
    data = good.read_bytes()
    trunc.write_bytes(data[: len(data) - 20])
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    for path in (text, trunc, empty, tmp_path / "gone.png"):
        with pytest.raises(BadImageError, match=path.name):
            read_rgb(path)


def test_vprbench_folder(tmp_path, small_folders):
    ref, query = small_folders
    root = tmp_path / "corridor"
    root.mkdir()
    ref.rename(root / "ref")
    query.rename(root / "query")
    with pytest.raises(HbvprError, match="ground_truth_new.npy"):
        d.vprbench_dataset(root)
    arr = np.empty((6, 2), dtype=object)
    for q in range(6):
        arr[q, 0], arr[q, 1] = q, [max(0, 2 * q - 1), 2 * q, 2 * q + 1]
    np.save(root / "ground_truth_new.npy", arr, allow_pickle=True)
    ds = d.vprbench_dataset(root)
    assert (ds.n_ref, ds.n_query, ds.name) == (12, 6, "corridor")
    assert ds.gt.refs(5).tolist() == [9, 10, 11]
