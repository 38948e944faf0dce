"""`hbvpr map info --verify | add | query | repair` on damaged nordland_sample maps, and a full disk, end to end.

The map of issue 23: the summer map (86 places) plus two `map add` of 3 winter frames each (92 places).
"""

from __future__ import annotations

import json

import pytest
from maps_helpers import run_cli

from hbvpr.maps import store

_FULL_DISK = (
    "import errno, os, sys\n"
    "from hbvpr.maps import store\n"
    "def full(fh, data):\n"
    "    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))\n"
    "store.write_all = full\n"
    "from hbvpr.cli import main\n"
    "sys.exit(main(sys.argv[1:]))\n"
)


@pytest.fixture(scope="module")
def map92(summer_map, sample_dir, tmp_path_factory):
    """Bytes of the 92-place map, its winter lists and the top-1 answers of the intact map."""
    tmp = tmp_path_factory.mktemp("map92")
    path = tmp / "M.hbmap"
    path.write_bytes(summer_map.read_bytes())
    winter = sorted((sample_dir / "winter").iterdir(), key=lambda p: p.name)
    lists = []
    for k in range(3):
        lst = tmp / f"winter{k}.txt"
        lst.write_text("".join(f"{p}\n" for p in winter[3 * k : 3 * k + 3]))
        lists.append(lst)
    for lst in lists[:2]:
        run_cli("map", "add", path, lst, "-q")
    return path.read_bytes(), lists, _top1(path, sample_dir / "winter", tmp)


def _top1(path, source, tmp):
    out = tmp / "q.json"
    run_cli("map", "query", path, source, "--k", "1", "--json", out, "-q")
    return [(q["path"], q["hits"][0]["id"], q["hits"][0]["score"]) for q in json.loads(out.read_text())["queries"]]


def _fails(*args, needle: str) -> str:
    proc = run_cli(*args, check=False)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and lines[0].startswith("hbvpr: error: "), proc.stderr
    assert needle in lines[0], lines[0]
    return lines[0]


@pytest.mark.slow
def test_a_flip_in_the_newest_slot_is_reported_and_repaired_without_loss(map92, sample_dir, tmp_path):
    data, lists, intact = map92
    path = tmp_path / "M.hbmap"
    bad = bytearray(data)
    bad[200] ^= 1  # the newest publish slot (B)
    path.write_bytes(bytes(bad))
    needle = "the newest append (generation 3, publish slot B) is damaged (checksum mismatch in its publish slot)"
    _fails("map", "info", "--verify", path, needle=needle)
    _fails("map", "info", path, needle=needle)
    _fails("map", "query", path, sample_dir / "winter", needle="run `hbvpr map repair")
    _fails("map", "add", path, lists[2], "-q", needle="no places are dropped")
    assert path.read_bytes() == bytes(bad)  # nothing written on top
    out = run_cli("map", "repair", path, "--to-last-intact").stdout
    assert "repaired generation 3 (92 places): no places dropped; backup of the damaged file: " in out
    backup = out.strip().rsplit(": ", 1)[1]
    assert open(backup, "rb").read() == bytes(bad)
    assert "places             92" in run_cli("map", "info", "--verify", path).stdout
    assert _top1(path, sample_dir / "winter", tmp_path) == intact


@pytest.mark.slow
def test_a_flip_in_the_newest_manifest_rolls_back_only_when_asked(map92, sample_dir, tmp_path):
    data, lists, intact = map92
    path = tmp_path / "M.hbmap"
    bad = bytearray(data)
    bad[_offset(data) + 30] ^= 8
    path.write_bytes(bytes(bad))
    line = _fails("map", "info", "--verify", path, needle="the newest append (generation 3, place ids 89-91, "
                  "publish slot B) is damaged (checksum mismatch in its manifest); the last intact append "
                  "(generation 2) holds 89 places")
    assert f"run `hbvpr map repair {path} --to-last-intact` to roll back to it (a backup is written first)" in line
    _fails("map", "add", path, lists[2], "-q", needle="the last intact append (generation 2) holds 89 places")
    assert path.read_bytes() == bytes(bad)
    out = run_cli("map", "repair", path, "--to-last-intact").stdout
    assert "rolled back from generation 3 (92 places) to generation 2 (89 places): dropped generation 3 " \
           "(place ids 89-91)" in out
    assert "places             89" in run_cli("map", "info", "--verify", path).stdout
    assert "3 places added from" in run_cli("map", "add", path, lists[1], "-q").stdout  # the dropped frames again
    assert _top1(path, sample_dir / "winter", tmp_path) == intact


def _offset(data: bytes) -> int:
    """Return the newest manifest's offset, read from the commit record of the intact bytes."""
    import struct

    return struct.unpack("<Q", data[store.COMMIT_OFFSET + 24 : store.COMMIT_OFFSET + 32])[0]


@pytest.mark.slow
def test_damaged_metadata_is_found_by_verify_and_refused_by_add(map92, sample_dir, tmp_path):
    data, lists, _ = map92
    path = tmp_path / "M.hbmap"
    path.write_bytes(data)
    with open(path, "rb") as fh:
        from hbvpr.maps import commits

        seg = commits.read_published(fh, path).manifest["segments"][1]
    bad = bytearray(data)
    bad[seg["meta"]["offset"] + 7] ^= 2
    path.write_bytes(bytes(bad))
    needle = "metadata of segment 1 (place ids 86-88) is damaged (checksum mismatch); the last intact append " \
             "(generation 1) holds 86 places"
    _fails("map", "info", "--verify", path, needle=needle)
    _fails("map", "query", path, sample_dir / "winter", needle=needle)
    _fails("map", "add", path, lists[2], "-q", needle=needle)
    assert path.read_bytes() == bytes(bad)


@pytest.mark.slow
def test_a_full_disk_is_one_line_and_leaves_the_map(map92, sample_dir, tmp_path):
    import subprocess
    import sys

    data, lists, _ = map92
    path = tmp_path / "M.hbmap"
    path.write_bytes(data)
    for args, needle in [
        (["map", "add", path, lists[2], "-q"],
         f"hbvpr: error: cannot append to map {path}: No space left on device; the map is unchanged (92 places)"),
        (["map", "build", sample_dir / "winter", "-o", path, "-q"],
         f"hbvpr: error: cannot write map {str(path)!r}: No space left on device"),
    ]:
        proc = subprocess.run([sys.executable, "-c", _FULL_DISK, *map(str, args)], capture_output=True, text=True,
                              timeout=600)
        assert proc.returncode == 2 and proc.stderr.strip().splitlines() == [needle], proc.stderr
        assert path.read_bytes() == data
        assert sorted(p.name for p in tmp_path.iterdir()) == ["M.hbmap"]
