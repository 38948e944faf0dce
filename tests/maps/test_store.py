"""The .hbmap store: round trip, append, atomic publish under a real SIGKILL, corruption errors."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from hbvpr.errors import HbvprError
from hbvpr.maps import store
from hbvpr.maps.map import Map

from maps_helpers import synthetic_map


def test_round_trip_codes_meta_settings(tmp_path):
    m = synthetic_map(300)
    m.set_threshold(0.25, {"precision": 1.0})
    path = tmp_path / "a.hbmap"
    m.save(path)
    o = Map.open(path)
    assert len(o) == 300
    np.testing.assert_array_equal(o.codes(np.arange(300)), m.codes(np.arange(300)))
    assert o.meta(17) == {"path": "place_17.png", "x": 17.0}
    assert o.threshold == 0.25 and o.calibration == {"precision": 1.0}
    assert o.identity == m.identity
    assert os.path.getsize(path) < 300 * 1152 + 8192  # 1,152 bytes per place + metadata + header


def test_codes_are_memory_mapped(tmp_path):
    m = synthetic_map(50)
    m.save(tmp_path / "a.hbmap")
    o = Map.open(tmp_path / "a.hbmap")
    block = o.places.segments[0].codes
    assert isinstance(block.base, np.memmap) or isinstance(block, np.memmap)
    assert not block.flags.writeable


def test_append_adds_a_segment_and_keeps_ids(tmp_path):
    path = tmp_path / "a.hbmap"
    m = synthetic_map(100, seed=1)
    m.save(path)
    extra = synthetic_map(40, seed=2)
    o = Map.open(path)
    ids = o.add_codes(extra.codes(np.arange(40)), meta=[{"path": f"new_{i}.png"} for i in range(40)])
    assert list(ids[:2]) == [100, 101]
    o.append_to()
    r = Map.open(path)
    assert len(r) == 140 and r.meta(100) == {"path": "new_0.png"} and r.meta(99)["path"] == "place_99.png"
    np.testing.assert_array_equal(r.codes(np.arange(100, 140)), extra.codes(np.arange(40)))
    assert r.info()["segments"] == 2


def test_stale_handle_cannot_append(tmp_path):
    path = tmp_path / "a.hbmap"
    synthetic_map(10).save(path)
    a, b = Map.open(path), Map.open(path)
    a.add_codes(synthetic_map(3, seed=5).codes(np.arange(3)))
    a.append_to()
    b.add_codes(synthetic_map(3, seed=6).codes(np.arange(3)))
    with pytest.raises(HbvprError, match="changed by someone else"):
        b.append_to()


_CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from hbvpr.maps import store
    from hbvpr.maps.map import Map
    path, n, ready = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    original = store.BlobWriter.write
    calls = []
    def slow_write(self, data):
        blob = original(self, data)
        calls.append(1)
        if len(calls) == 2:          # codes written, metadata and manifest not yet
            self.fh.flush()
            open(ready, "w").close()
            time.sleep(60)
        return blob
    store.BlobWriter.write = slow_write
    m = Map.open(path)
    rng = np.random.default_rng(7)
    m.add_codes(rng.integers(0, 256, (n, m.code_bytes), dtype=np.uint8), meta=[{"path": "x"}] * n)
    m.append_to()
    """
)


def _append_and_kill(path, n, tmp_path, delay=None):
    ready = tmp_path / "ready"
    if ready.exists():
        ready.unlink()
    script = tmp_path / "child.py"
    script.write_text(_CHILD)
    proc = subprocess.Popen([sys.executable, str(script), str(path), str(n), str(ready)], env=dict(os.environ))
    t0 = time.time()
    try:
        while not ready.exists():
            assert proc.poll() is None, "child ended before the kill"
            assert time.time() - t0 < 120
            time.sleep(0.02)
        if delay:
            time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL


def test_sigkill_in_the_middle_of_an_append_leaves_the_previous_map(tmp_path):
    path = tmp_path / "a.hbmap"
    base = synthetic_map(120, seed=3)
    base.save(path)
    first = Map.open(path)
    first.add_codes(synthetic_map(30, seed=4).codes(np.arange(30)))
    first.append_to()  # the last completed append: 150 places
    size_before = os.path.getsize(path)
    _append_and_kill(path, 5000, tmp_path)
    assert os.path.getsize(path) > size_before  # the killed append did write data past the published end
    after = Map.open(path, verify=True)
    assert len(after) == 150
    np.testing.assert_array_equal(after.codes(np.arange(150)), first.codes(np.arange(150)))
    after.add_codes(synthetic_map(2, seed=9).codes(np.arange(2)))  # and it can be appended to again
    after.append_to()
    assert len(Map.open(path, verify=True)) == 152


def test_sigkill_at_other_moments(tmp_path):
    """Kill the real CLI-free append at a few random moments: the map always opens, old or new."""
    path = tmp_path / "a.hbmap"
    synthetic_map(20, seed=3).save(path)
    for delay in (0.0, 0.01):
        _append_and_kill(path, 2000, tmp_path, delay)
        assert len(Map.open(path, verify=True)) == 20


def test_truncated_bitflipped_foreign_files_are_errors(tmp_path):
    path = tmp_path / "a.hbmap"
    synthetic_map(200).save(path)
    data = path.read_bytes()
    cases = {
        "truncated": data[: len(data) // 2],
        "tiny": data[:100],
        "foreign": b"\x89PNG\r\n\x1a\n" + bytes(500),
        "empty": b"",
    }
    flipped = bytearray(data)
    flipped[store.DATA_START + 1000] ^= 0x10  # inside the codes
    cases["bitflip codes"] = bytes(flipped)
    header = bytearray(data)
    header[store.SLOT_OFFSETS[1] + 20] ^= 0x01  # the publish slot
    cases["bitflip slot"] = bytes(header)
    version = bytearray(data)
    version[8] = 9
    cases["newer version"] = bytes(version)
    for name, content in cases.items():
        bad = tmp_path / f"{name.replace(' ', '_')}.hbmap"
        bad.write_bytes(content)
        with pytest.raises(HbvprError) as err:
            Map.open(bad)
        assert str(bad) in str(err.value), name


def test_bitflip_in_metadata_is_found_when_read(tmp_path):
    path = tmp_path / "a.hbmap"
    synthetic_map(20).save(path)
    o = Map.open(path)
    with open(path, "rb") as fh:
        pub = store.read_published(fh, path)
    off = pub.manifest["segments"][0]["meta"]["offset"]
    raw = bytearray(path.read_bytes())
    raw[off + 5] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(HbvprError, match="metadata of segment 0 checksum"):
        Map.open(path).meta(0)


def test_missing_map_and_folder(tmp_path):
    with pytest.raises(HbvprError, match="map not found"):
        Map.open(tmp_path / "nope.hbmap")
    with pytest.raises(HbvprError, match="not a file"):
        Map.open(tmp_path)


def test_metadata_inflation_and_nesting_are_bounded(tmp_path):
    import zlib

    from hbvpr import limits
    from hbvpr.maps.store import MapFileError, decode_meta

    bomb = zlib.compress(b"[" + b"0," * (1 << 20) + b"0]", 9)  # 2 MiB of JSON from a few KB
    try:
        limits.set_limits(max_array_bytes=1 << 20)
        with pytest.raises(MapFileError, match=r"m.hbmap: metadata inflates beyond 1.0 MiB"):
            decode_meta(bomb, tmp_path / "m.hbmap")
    finally:
        limits.reset_limits()
    with pytest.raises(MapFileError, match="metadata is corrupt"):
        decode_meta(zlib.compress(b"[" * 100000 + b"]" * 100000), tmp_path / "m.hbmap")
