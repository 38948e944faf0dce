"""``--meta CSV`` (maps/meta.py): BOM, one row per frame, refused values, reserved names, size bound."""

from __future__ import annotations

import pytest

from hbvpr import limits
from hbvpr.errors import HbvprError
from hbvpr.maps.meta import MEMORY_PER_FILE_BYTE, MetaTable


def _table(tmp_path, text: str, encoding="utf-8") -> MetaTable:
    path = tmp_path / "poses.csv"
    path.write_bytes(text.encode(encoding))
    return MetaTable(path)


def test_bom_header_keeps_the_path_column(tmp_path):
    # rows deliberately not in frame order: with the BOM read as part of "path", 17901 got row 0 (x=20)
    t = _table(tmp_path, "path,x,y\n17902.jpg,20,1.5\n17901.jpg,10,-2\n", encoding="utf-8-sig")
    assert t.path_key == "path" and t.columns == ("x", "y")
    assert t.row_for({"path": "/data/summer/17901.jpg"}, 0) == {"x": 10, "y": -2.0}
    assert t.row_for({"path": "/data/summer/17902.jpg"}, 1) == {"x": 20, "y": 1.5}
    t.finish(2)


def test_row_order_needs_equal_counts(tmp_path):
    t = _table(tmp_path, "x,y\n1,2\n3,4\n5,6\n")
    assert t.row_for({"path": "a.jpg"}, 0) == {"x": 1, "y": 2}
    assert t.row_for({"path": "b.jpg"}, 1) == {"x": 3, "y": 4}
    with pytest.raises(HbvprError, match=r"has 3 rows for 2 frames .*counts must agree"):
        t.finish(2)
    t = _table(tmp_path, "x\n1\n")
    t.row_for({}, 0)
    with pytest.raises(HbvprError, match="1 rows, fewer than the frames"):
        t.row_for({}, 1)


def test_one_row_per_frame_by_key(tmp_path):
    with pytest.raises(HbvprError, match=r"line 3: file '17901' is also on line 2"):
        _table(tmp_path, "file,x\n17901,1\n17901,2\n")
    t = _table(tmp_path, "name,x\n17901,1\n17902,2\n17903,3\n")
    assert t.row_for({"path": "s/17901.jpg"}, 0) == {"x": 1}
    with pytest.raises(HbvprError, match=r"line 2 matches two frames: s/17901.jpg and w/17901.jpg"):
        t.row_for({"path": "w/17901.jpg"}, 1)
    with pytest.raises(HbvprError, match="no row for s/9.jpg"):
        t.row_for({"path": "s/9.jpg"}, 2)
    t.finish(1)  # by key, rows of frames a selection skipped (--every) are allowed
    v = _table(tmp_path, "frame,yaw\n0,0.5\n1,0.25\n")
    assert v.row_for({"video": "r.mp4", "frame": 1}, 0) == {"yaw": 0.25}


@pytest.mark.parametrize("cell, needle", [("nan", "'nan' is not a finite number"), ("inf", "is not a finite"),
                                          ("1e999", "'1e999' is not a finite"), ("-Infinity", "not a finite"),
                                          ("9223372036854775808", "out of range"), ("9" * 5000, "not a finite")])
def test_non_finite_and_out_of_range_numbers_are_refused(tmp_path, cell, needle):
    with pytest.raises(HbvprError, match=rf"line 3, column 'x': .*{needle}"):
        _table(tmp_path, f"path,x,y\na.jpg,1,2\nb.jpg,{cell},2\n")


def test_int64_edges_and_text_are_kept(tmp_path):
    t = _table(tmp_path, "path,x,label\na.jpg,9223372036854775807,north\nb.jpg,-9223372036854775808, 1e3 \n")
    assert t.row_for({"path": "a.jpg"}, 0) == {"x": 2**63 - 1, "label": "north"}
    assert t.row_for({"path": "b.jpg"}, 1) == {"x": -(2**63), "label": 1000.0}


@pytest.mark.parametrize("column", ["video", "frame", "timestamp_s", "Timestamp_S", "id", "score", "stamp_ns"])
def test_reserved_columns_are_refused(tmp_path, column):
    with pytest.raises(HbvprError, match=rf"column {column!r} is reserved"):
        _table(tmp_path, f"path,x,{column}\na.jpg,1,2\n")


def test_key_column_may_be_a_reserved_name(tmp_path):
    t = _table(tmp_path, "frame,x\n0,1\n")
    assert t.index_key == "frame" and t.row_for({"video": "v.mp4", "frame": 0}, 0) == {"x": 1}


@pytest.mark.parametrize("text, needle", [("path,x\na.jpg,1\x00\n", r"line 2, column 'x': control character"),
                                          ('path,x\na.jpg,"1\n2"\n', r"line 3, column 'x': control character"),
                                          ("path,x\x01\na.jpg,1\n", "column 2 has no printable name"),
                                          ("path,x,x\na.jpg,1,2\n", "column 'x' is given twice"),
                                          ("path,x\na.jpg,1,2\n", "line 2: 3 cells, the header has 2"),
                                          ("", "no header row")])
def test_control_characters_and_malformed_rows_are_refused(tmp_path, text, needle):
    with pytest.raises(HbvprError, match=needle):
        _table(tmp_path, text)


def test_size_is_bounded_by_max_array_bytes(tmp_path):
    path = tmp_path / "big.csv"
    path.write_text("path,x\n" + "".join(f"{i}.jpg,{i}\n" for i in range(2000)))
    size = path.stat().st_size
    try:
        limits.set_limits(max_array_bytes=size * MEMORY_PER_FILE_BYTE - 1)
        with pytest.raises(HbvprError, match=r"big.csv is .*above the limit of .*--max-array-bytes"):
            MetaTable(path)
        limits.set_limits(max_array_bytes=size * MEMORY_PER_FILE_BYTE)
        assert len(MetaTable(path).rows) == 2000
    finally:
        limits.reset_limits()
