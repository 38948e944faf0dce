"""Bounded .npy/.npz reading: declared sizes refused before allocation, restricted unpickling."""

from __future__ import annotations

import pickle
import zipfile

import numpy as np
import pytest

from hbvpr import arrayio, limits
from hbvpr.errors import HbvprError

try:
    from numpy._core.multiarray import _reconstruct
except ImportError:  # numpy < 2
    from numpy.core.multiarray import _reconstruct


class _Reduce:
    """Pickles as ``(func, args, state)`` exactly as given (to craft hostile pickles)."""

    def __init__(self, *reduce_value):
        self.value = reduce_value

    def __reduce__(self):
        return self.value


def _object_npy(path, payload_obj, shape=(1, 2)):
    header = np.lib.format.header_data_from_array_1_0(np.empty(shape, dtype=object))
    with open(path, "wb") as fh:
        np.lib.format.write_array_header_1_0(fh, header)
        fh.write(pickle.dumps(payload_obj, protocol=3))
    return path


def test_plain_and_object_arrays_roundtrip(tmp_path):
    a = np.arange(12, dtype=np.int32).reshape(3, 4)
    np.save(tmp_path / "a.npy", a)
    np.testing.assert_array_equal(arrayio.read_npy(tmp_path / "a.npy", "test"), a)
    f = np.asfortranarray(np.arange(6.0).reshape(2, 3))
    np.save(tmp_path / "f.npy", f)
    np.testing.assert_array_equal(arrayio.read_npy(tmp_path / "f.npy", "test"), f)
    obj = np.empty((2, 2), dtype=object)
    obj[0, 0], obj[0, 1], obj[1, 0], obj[1, 1] = 0, np.array([1, 2]), np.int64(1), [3]
    np.save(tmp_path / "o.npy", obj, allow_pickle=True)
    back = arrayio.read_npy(tmp_path / "o.npy", "test", allow_object=True)
    assert back[0, 0] == 0 and back[0, 1].tolist() == [1, 2] and back[1, 0] == 1 and back[1, 1] == [3]
    with pytest.raises(HbvprError, match="Python objects"):
        arrayio.read_npy(tmp_path / "o.npy", "test")


def test_declared_size_is_refused_before_allocating(tmp_path):
    path = tmp_path / "huge.npy"
    header = {"descr": "<f8", "fortran_order": False, "shape": (1 << 20, 1 << 20)}
    with open(path, "wb") as fh:
        np.lib.format.write_array_header_1_0(fh, header)
        fh.write(b"\0" * 64)
    with pytest.raises(HbvprError, match=r"huge.npy.*8\.0 TiB declared, above the limit of 1\.0 GiB"):
        arrayio.read_npy(path, "test")
    header["shape"] = (100,)  # 800 bytes declared, 64 present
    with open(path, "wb") as fh:
        np.lib.format.write_array_header_1_0(fh, header)
        fh.write(b"\0" * 64)
    with pytest.raises(HbvprError, match="truncated: the header declares 800 bytes of data, 64 are present"):
        arrayio.read_npy(path, "test")


def test_limit_setting_env_and_override(tmp_path, monkeypatch):
    np.save(tmp_path / "a.npy", np.zeros(1000, np.uint8))
    monkeypatch.setenv("HBVPR_MAX_ARRAY_BYTES", "999")
    assert limits.current().max_array_bytes == 999
    with pytest.raises(HbvprError, match="above the limit of 999 bytes"):
        arrayio.read_npy(tmp_path / "a.npy", "test")
    try:
        limits.set_limits(max_array_bytes=1000)
        assert arrayio.read_npy(tmp_path / "a.npy", "test").shape == (1000,)
    finally:
        limits.reset_limits()
    monkeypatch.setenv("HBVPR_MAX_ARRAY_BYTES", "lots")
    with pytest.raises(HbvprError, match="HBVPR_MAX_ARRAY_BYTES must be a positive integer"):
        limits.current()


def test_npz_member_sizes_checked_from_the_zip_directory(tmp_path):
    path = tmp_path / "z.npz"
    np.savez_compressed(path, big=np.zeros((2048, 1024), np.uint8), small=np.arange(3))
    with arrayio.NpzArchive(path, "test") as z:
        assert sorted(z.files) == ["big", "small"] and z.read("small").tolist() == [0, 1, 2]
    try:
        limits.set_limits(max_array_bytes=1 << 20)
        with arrayio.NpzArchive(path, "test") as z, pytest.raises(HbvprError, match="member 'big'.*2.0 MiB"):
            z.read("big")
    finally:
        limits.reset_limits()


def test_npz_member_lying_header_and_bad_crc(tmp_path):
    path = tmp_path / "lie.npz"
    with zipfile.ZipFile(path, "w") as zf:
        with zf.open("x.npy", "w") as fh:
            np.lib.format.write_array_header_1_0(fh, {"descr": "<f4", "fortran_order": False, "shape": (1 << 40,)})
            fh.write(b"\0" * 16)
    with arrayio.NpzArchive(path, "test") as z, pytest.raises(HbvprError, match="member 'x'"):
        z.read("x")
    good = tmp_path / "good.npz"
    np.savez(good, x=np.arange(1000, dtype=np.int64))
    data = bytearray(good.read_bytes())
    data[data.index(b"\x93NUMPY") + 500] ^= 0xFF  # stored member: the CRC-32 catches the flip
    good.write_bytes(bytes(data))
    with arrayio.NpzArchive(good, "test") as z, pytest.raises(HbvprError, match="CRC"):
        z.read("x")


def test_unpickler_bounds_array_state_shapes(tmp_path):
    state = (1, (100000, 100000), np.dtype("O"), False, [])
    path = _object_npy(tmp_path / "gt.npy", _Reduce(_reconstruct, (np.ndarray, (0,), b"b"), state))
    with pytest.raises(HbvprError, match=r"refused.*shape \[100000, 100000\].*above the limit"):
        arrayio.read_npy(path, "test", allow_object=True)
    path = _object_npy(tmp_path / "gt.npy", _Reduce(_reconstruct, (np.ndarray, (1 << 40,), b"b")))
    with pytest.raises(HbvprError, match="refused.*above the limit"):
        arrayio.read_npy(path, "test", allow_object=True)


def test_unpickler_refuses_crafted_dtype_state(tmp_path):
    crafted = (3, "|", None, ("a",), {"a": (np.dtype("i8"), 0)}, 8, 1, 16)
    path = _object_npy(tmp_path / "gt.npy", _Reduce(np.dtype, ("O8", False, True), crafted))
    with pytest.raises(HbvprError, match="refused.*crafted state for dtype"):
        arrayio.read_npy(path, "test", allow_object=True)
    path = _object_npy(tmp_path / "gt.npy", _Reduce(np.dtype, ("V8", False, True)))
    with pytest.raises(HbvprError, match="refusing dtype 'V8'"):
        arrayio.read_npy(path, "test", allow_object=True)


def test_npy_header_length_is_checked_before_reading(tmp_path):
    path = tmp_path / "hdr.npy"
    path.write_bytes(b"\x93NUMPY\x02\x00" + (0xFFFFFFF0).to_bytes(4, "little") + b"{'descr'")  # 4 GiB header
    with pytest.raises(HbvprError, match=r"hdr.npy.*header length 4294967280"):
        arrayio.read_npy(path, "test")


def test_memmap_checks_header_and_size_first(tmp_path):
    good = tmp_path / "s.npy"
    np.save(good, np.arange(6, dtype=np.float32).reshape(2, 3))
    assert arrayio.memmap_npy(good, "similarity").tolist() == [[0, 1, 2], [3, 4, 5]]
    big = tmp_path / "big.npy"
    with open(big, "wb") as fh:
        np.lib.format.write_array_header_1_0(fh, {"descr": "<f4", "fortran_order": False, "shape": (1 << 20, 1 << 20)})
    with pytest.raises(HbvprError, match="big.npy.*truncated"):
        arrayio.memmap_npy(big, "similarity")
    hdr = tmp_path / "hdr.npy"
    hdr.write_bytes(b"\x93NUMPY\x02\x00" + (0xFFFFFFF0).to_bytes(4, "little"))
    with pytest.raises(HbvprError, match="hdr.npy.*header length"):
        arrayio.memmap_npy(hdr, "similarity")


def test_unpickler_refuses_bytearray8_length_bomb(tmp_path):
    path = tmp_path / "gt.npy"
    header = np.lib.format.header_data_from_array_1_0(np.empty((1, 2), dtype=object))
    with open(path, "wb") as fh:
        np.lib.format.write_array_header_1_0(fh, header)
        fh.write(b"\x80\x05\x96" + (1 << 40).to_bytes(8, "little") + b".")  # BYTEARRAY8 of 1 TiB
    with pytest.raises(HbvprError, match="refused.*bytearray"):
        arrayio.read_npy(path, "test", allow_object=True)


def test_python2_str_typecode_and_data_are_read(tmp_path):
    """A Python 2 pickle holds ``str`` where Python 3 has ``bytes`` (typecode ``'b'``, raw array data);
    latin1 decoding makes them one char a byte, and the reader turns them back into bytes."""
    inner = np.array([5, -1, 7], dtype="<i8")
    arr_state = (1, (3,), np.dtype("<i8"), False, inner.tobytes().decode("latin1"))
    obj_state = (1, (1, 2), np.dtype("O"), False, [0, _Reduce(_reconstruct, (np.ndarray, (0,), "b"), arr_state)])
    path = _object_npy(tmp_path / "gt.npy", _Reduce(_reconstruct, (np.ndarray, (0,), "b"), obj_state))
    back = arrayio.read_npy(path, "test", allow_object=True)
    assert back.shape == (1, 2) and back[0, 0] == 0 and back[0, 1].tolist() == [5, -1, 7]
    bad = _object_npy(tmp_path / "bad.npy", _Reduce(_reconstruct, (np.ndarray, (0,), "B"), obj_state))
    with pytest.raises(HbvprError, match="malformed array typecode 'B'"):
        arrayio.read_npy(bad, "test", allow_object=True)
    short = (1, (3,), np.dtype("<i8"), False, "\x00" * 5)  # 5 bytes for 3 int64: refused, not read past
    path = _object_npy(tmp_path / "s.npy", _Reduce(_reconstruct, (np.ndarray, (0,), "b"), short), shape=(3,))
    with pytest.raises(HbvprError, match="wrong size"):
        arrayio.read_npy(path, "test", allow_object=True)
