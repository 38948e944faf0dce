"""Atomic writers (hbvpr.fileio): contents, permissions from the umask, no torn or stray files."""

from __future__ import annotations

import json
import os
import stat

import pytest

from hbvpr.errors import HbvprError
from hbvpr.fileio import atomic_write, current_umask, json_text, save_figure, write_json, write_text


@pytest.fixture
def umask_027():
    old = os.umask(0o027)
    try:
        yield 0o027
    finally:
        os.umask(old)


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_files_get_the_umask_permissions_not_0600(tmp_path, umask_027):
    assert current_umask() == 0o027
    plain = tmp_path / "plain.txt"
    with open(plain, "w") as fh:  # what a non-atomic writer would give
        fh.write("x")
    for path in (write_text(tmp_path / "a.txt", "x"), write_json(tmp_path / "a.json", {"a": 1})):
        assert _mode(path) == _mode(plain) == 0o640
    os.umask(0o002)
    with atomic_write(tmp_path / "b.bin") as fh:
        fh.write(b"x")
    assert _mode(tmp_path / "b.bin") == 0o664


def test_write_json_text_and_failures_leave_the_old_file(tmp_path):
    path = write_json(tmp_path / "r.json", {"pr": [0.0, 0.5, 1.0], "rows": [{"a": 1}]})
    text = path.read_text()
    assert '"pr": [0.0, 0.5, 1.0]' in text and text.endswith("}\n")
    assert json.loads(text) == {"pr": [0.0, 0.5, 1.0], "rows": [{"a": 1}]}
    assert json.loads(json_text({"x": [[1, 2], [3]]})) == {"x": [[1, 2], [3]]}
    with pytest.raises(HbvprError, match="cannot write results .*r.json"):
        write_json(path, {"bad": {1, 2}}, "results")  # a set is not JSON
    assert path.read_text() == text
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]  # no temporary left behind
    with pytest.raises(HbvprError, match="does not exist"):
        write_text(tmp_path / "missing" / "x.txt", "x")
    assert write_text(tmp_path / "made" / "x.txt", "x", parents=True).read_text() == "x"


def test_save_figure_is_atomic_png(tmp_path, umask_027):
    plt = pytest.importorskip("matplotlib.pyplot")
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    path = save_figure(fig, tmp_path / "f.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and _mode(path) == 0o640
    assert not plt.fignum_exists(fig.number)
