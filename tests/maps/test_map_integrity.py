"""The .hbmap commit rules by hand: old maps, full disks, killed builds' temporary files, replaced files."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest
from maps_helpers import synthetic_map

from hbvpr import fileio
from hbvpr.errors import HbvprError
from hbvpr.maps import commits, repair, store
from hbvpr.maps.map import Map


def _legacy(path, n=30):
    """Write a map as hbvpr wrote them before commit records: no commit record, trailer or manifest links.

    Generation 1 in slot B, then generation 2 (a threshold) in slot A, as the old append did.
    """
    synthetic_map(n, seed=4).save(path)
    raw = bytearray(path.read_bytes())
    with open(path, "rb") as fh:
        pub = commits.read_published(fh, path)
    man = {k: v for k, v in pub.manifest.items() if k not in ("generation", "previous")}
    raw[store.COMMIT_OFFSET : store.HEAD_BYTES] = bytes(128)
    end = pub.ref.offset + pub.ref.length
    del raw[end:]  # drops the trailer
    for seq, threshold in ((1, None), (2, 0.3)):
        data = store.manifest_bytes(dict(man, threshold=threshold))
        at = store.align(len(raw))
        raw += bytes(at - len(raw)) + data
        slot = store.SLOT_OFFSETS[seq % 2]
        raw[slot : slot + 128] = store.slot_bytes(seq, at, data)
    path.write_bytes(bytes(raw))


def test_a_map_without_commit_record_opens_and_its_first_append_adds_one(tmp_path):
    path = tmp_path / "old.hbmap"
    _legacy(path)
    m = Map.open(path, verify=True)
    assert len(m) == 30 and m.threshold == 0.3 and m.meta(3)["path"] == "place_3.png"
    assert repair.verify_map(path)["generation"] == 2
    m.add_codes(synthetic_map(2, seed=8).codes(np.arange(2)))
    m.append_to()
    with open(path, "rb") as fh:
        head = store.read_head(fh, path)
    assert head.commit.generation == 3 and head.commit.places == 32
    assert len(Map.open(path, verify=True)) == 32 and repair.verify_map(path)["generation"] == 3


@pytest.mark.parametrize("slot", [0, 1])
def test_a_damaged_slot_of_a_map_without_commit_record_is_an_error(tmp_path, slot):
    """Without a commit record a damaged slot may have held the newest append: refuse, and repair."""
    path = tmp_path / "old.hbmap"
    _legacy(path)
    raw = bytearray(path.read_bytes())
    raw[store.SLOT_OFFSETS[slot] + 17] ^= 4
    path.write_bytes(bytes(raw))
    with pytest.raises(HbvprError, match=f"publish slot {'AB'[slot]} is damaged and the map has no commit record"):
        Map.open(path)
    done = repair.repair(path)
    assert done["changed"] and done["generation"] == (1 if slot == 0 else 2)
    assert Map.open(path, verify=True).threshold == (None if slot == 0 else 0.3)
    assert repair.verify_map(path)["generation"] == done["generation"]


def _fail_writes(monkeypatch, after: int, err=errno.ENOSPC):
    """Make ``store.write_all`` fail with ``err`` from its ``after``-th call on (0 = the first)."""
    calls, original = [], store.write_all

    def write_all(fh, data):
        calls.append(1)
        if len(calls) > after:
            raise OSError(err, os.strerror(err))
        return original(fh, data)

    monkeypatch.setattr(store, "write_all", write_all)


@pytest.mark.parametrize("after", [0, 2])  # the first new blob; the manifest
def test_full_disk_during_append_leaves_the_map_as_it_was(tmp_path, monkeypatch, after):
    path = tmp_path / "a.hbmap"
    synthetic_map(40).save(path)
    before = path.read_bytes()
    m = Map.open(path)
    m.add_codes(synthetic_map(500, seed=2).codes(np.arange(500)))
    _fail_writes(monkeypatch, after)
    with pytest.raises(HbvprError) as err:
        m.append_to()
    assert str(err.value) == (f"cannot append to map {path}: No space left on device; the map is unchanged "
                              "(40 places)")
    assert path.read_bytes() == before  # cut back to its old size: the space is freed
    monkeypatch.undo()
    m2 = Map.open(path, verify=True)
    m2.add_codes(synthetic_map(3, seed=3).codes(np.arange(3)))
    m2.append_to()
    assert len(Map.open(path, verify=True)) == 43


def test_a_failed_commit_record_write_after_the_slot_keeps_the_append(tmp_path, monkeypatch):
    """The slot is the commit point: the append is published even if the commit record write fails."""
    path = tmp_path / "a.hbmap"
    synthetic_map(10).save(path)
    m = Map.open(path)
    m.add_codes(synthetic_map(2, seed=2).codes(np.arange(2)))
    _fail_writes(monkeypatch, 5, errno.EIO)  # codes, metadata, manifest, trailer, slot: then the record fails
    with pytest.raises(HbvprError, match="the append was published \\(12 places\\), but writing its commit record"):
        m.append_to()
    monkeypatch.undo()
    assert len(Map.open(path, verify=True)) == 12  # a commit record one generation behind is allowed


def test_full_disk_during_build_is_one_line_and_writes_nothing(tmp_path, monkeypatch):
    path = tmp_path / "a.hbmap"
    synthetic_map(5, seed=9).save(path)
    before = path.read_bytes()
    _fail_writes(monkeypatch, 1)
    with pytest.raises(HbvprError) as err:
        synthetic_map(300).save(path)
    assert str(err.value) == f"cannot write map {str(path)!r}: No space left on device"
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["a.hbmap"]


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_only_certainly_stale_temporary_files_are_removed(tmp_path):
    path = tmp_path / "m.hbmap"
    synthetic_map(5).save(path)
    dead = _dead_pid()
    stale = tmp_path / f".m.hbmap.{dead}.abc_1234.tmp"
    mine = tmp_path / f".m.hbmap.{os.getpid()}.def_5678.tmp"  # a live process (this one)
    locked = tmp_path / f".m.hbmap.{dead}.ghi_9012.tmp"  # a dead pid, but someone holds its lock
    old_style = tmp_path / ".m.hbmap.jkl_3456.tmp"  # no pid: cannot tell
    other = tmp_path / f".n.hbmap.{dead}.mno_7890.tmp"  # another map's
    for p in (stale, mine, locked, old_style, other):
        p.write_bytes(b"partial")
    with open(locked, "rb") as held:
        import fcntl

        fcntl.flock(held.fileno(), fcntl.LOCK_EX)
        Map.open(path)
    assert not stale.exists()
    assert mine.exists() and locked.exists() and old_style.exists() and other.exists()
    assert fileio.remove_stale_temps(path) == [locked]  # its lock is gone now
    synthetic_map(5).save(tmp_path / "n.hbmap")  # a build of n removes n's
    assert not other.exists()


_SLOW_BUILD = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from hbvpr.maps import store
    sys.path.insert(0, sys.argv[3])
    from maps_helpers import synthetic_map
    path, ready, go = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[2] + ".go")
    original = store.BlobWriter.write
    def slow_write(self, data):
        if not ready.exists():
            self.fh.flush()
            ready.write_text("")
            while not go.exists():
                time.sleep(0.01)
        return original(self, data)
    store.BlobWriter.write = slow_write
    synthetic_map(200).save(path)
    """
)


def _start_build(tmp_path, path):
    ready = tmp_path / "ready"
    script = tmp_path / "child.py"
    script.write_text(_SLOW_BUILD)
    proc = subprocess.Popen([sys.executable, str(script), str(path), str(ready), os.path.dirname(__file__)],
                            env=dict(os.environ))
    t0 = time.time()
    while not ready.exists():
        assert proc.poll() is None and time.time() - t0 < 120, "the build ended early"
        time.sleep(0.02)
    return proc, ready


def test_a_killed_build_leaves_a_temporary_file_the_next_build_removes(tmp_path):
    path = tmp_path / "m.hbmap"
    proc, _ = _start_build(tmp_path, path)
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    temps = [p for p in tmp_path.iterdir() if p.name.startswith(".m.hbmap.") and p.name.endswith(".tmp")]
    assert len(temps) == 1 and not path.exists()
    synthetic_map(7).save(path)
    assert not temps[0].exists() and len(Map.open(path)) == 7


def test_a_live_build_keeps_its_temporary_file(tmp_path):
    """Another process opening or building the same map meanwhile does not touch a live writer's file."""
    path = tmp_path / "m.hbmap"
    proc, ready = _start_build(tmp_path, path)
    try:
        temps = [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
        assert fileio.remove_stale_temps(path) == [] and all(p.exists() for p in temps)
        (tmp_path / "ready.go").write_text("")
        assert proc.wait(60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert len(Map.open(path, verify=True)) == 200 and not any(p.exists() for p in temps)


def test_an_append_waiting_for_the_lock_appends_to_the_file_that_replaced_it(tmp_path):
    """``open_locked`` re-opens a map that repair (or a rebuild) replaced while it waited."""
    import fcntl

    path = tmp_path / "m.hbmap"
    synthetic_map(10).save(path)
    holder = open(path, "rb")
    fcntl.flock(holder.fileno(), fcntl.LOCK_EX)
    got = {}
    waiter = threading.Thread(target=lambda: got.setdefault("fh", commits.open_locked(path, "rb")))
    waiter.start()
    time.sleep(0.2)
    synthetic_map(12, seed=3).save(path)  # atomic replace: a new inode
    holder.close()
    waiter.join(10)
    with got["fh"] as fh:
        assert os.fstat(fh.fileno()).st_ino == os.stat(path).st_ino
        assert int(commits.read_published(fh, path).manifest["places"]) == 12


def test_repair_of_an_intact_map_writes_nothing(tmp_path):
    path = tmp_path / "m.hbmap"
    synthetic_map(10).save(path)
    before = path.read_bytes()
    assert repair.repair(path) == {"changed": False, "reason": None, "generation": 1, "places": 10, "backup": None}
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["m.hbmap"]


def _unpublished_append(path, m: Map, generation: int) -> None:
    """Write an append's blobs, manifest and trailer but not its slot: what a kill before the slot leaves."""
    from hbvpr.maps import persist

    with commits.LockedAppend(path) as la:
        seg = persist._write_segment(la.writer, *m.places.pending())
        manifest = persist._manifest(m, [*la.published.manifest["segments"], seg], None)
        data = store.manifest_bytes(dict(manifest, generation=generation, previous=la.published.ref.to_json()))
        blob = la.writer.write(data)
        la.writer.write(store.slot_bytes(generation, blob.offset, data))


def test_a_killed_append_is_not_a_damage_and_is_never_rolled_forward(tmp_path):
    """Bytes an append left before its slot was written (killed) are no generation, even for repair."""
    path = tmp_path / "m.hbmap"
    synthetic_map(20).save(path)
    m = Map.open(path)
    m.add_codes(synthetic_map(5, seed=1).codes(np.arange(5)))
    _unpublished_append(path, m, 2)
    assert len(Map.open(path, verify=True)) == 20 and repair.verify_map(path)["generation"] == 1
    raw = bytearray(path.read_bytes())
    raw[store.COMMIT_OFFSET + 3] ^= 1  # now damage the commit record: repair must restore generation 1
    path.write_bytes(bytes(raw))
    assert repair.repair(path)["generation"] == 1 and len(Map.open(path, verify=True)) == 20


def test_repair_prefers_the_real_generation_to_a_killed_attempt_of_the_same_number(tmp_path):
    """A killed append of generation 2 (long) left a trailer behind the real, shorter generation 2.

    With generation 3's codes and the real generation 2's trailer damaged, repair must find the real
    generation 2 along the manifests' links, not the killed attempt's trailer (whose codes were overwritten).
    """
    path = tmp_path / "m.hbmap"
    synthetic_map(20).save(path)
    killed = Map.open(path)
    killed.add_codes(synthetic_map(60, seed=1).codes(np.arange(60)))
    _unpublished_append(path, killed, 2)
    for n, seed in ((1, 2), (2, 3), (1, 4)):  # the real generations 2, 3 and 4
        m = Map.open(path)
        m.add_codes(synthetic_map(n, seed=seed).codes(np.arange(n)))
        m.append_to()
    with open(path, "rb") as fh:
        pub = commits.read_published(fh, path)
        gen3 = store.ManifestRef.from_json(pub.manifest["previous"])
        gen2 = store.ManifestRef.from_json(store.read_manifest(fh, gen3, pub.head.size)[0]["previous"])
    trailers = store.scan_trailers(path, pub.head.size)
    assert pub.seq == 4 and sorted(r.generation for r in trailers) == [1, 2, 2, 3, 4]
    raw = bytearray(path.read_bytes())
    raw[pub.manifest["segments"][2]["codes"]["offset"]] ^= 1  # generation 3's codes (in 3 and 4)
    raw[store.append_end(gen2) - 100] ^= 1  # the real generation 2's trailer
    path.write_bytes(bytes(raw))
    done = repair.repair(path)
    assert (done["generation"], done["places"]) == (2, 21)
    assert len(Map.open(path, verify=True)) == 21


def test_repair_keeps_the_permissions_and_the_backup_is_the_damaged_file(tmp_path):
    path = tmp_path / "m.hbmap"
    synthetic_map(10).save(path)
    m = Map.open(path)
    m.add_codes(synthetic_map(2, seed=1).codes(np.arange(2)))
    m.append_to()
    os.chmod(path, 0o600)
    raw = bytearray(path.read_bytes())
    with open(path, "rb") as fh:
        raw[store.read_head(fh, path).commit.ref.offset + 5] ^= 1  # the newest manifest
    path.write_bytes(bytes(raw))
    done = repair.repair(path)
    assert (done["from_generation"], done["from_places"], done["generation"], done["places"]) == (2, 12, 1, 10)
    assert open(done["backup"], "rb").read() == bytes(raw)
    assert os.stat(path).st_mode & 0o777 == 0o600 and os.stat(done["backup"]).st_mode & 0o777 == 0o600
    assert "checksum mismatch in its manifest" in done["reason"]
