"""The ``.hbmap`` file: versioned, checksummed, appendable with an atomic publish; codes memory-mapped.

Layout (little-endian; no pickle anywhere):

- bytes 0..63: file header ``MAGIC`` (8 bytes) + format version uint32 + zeros;
- bytes 64..319: two publish slots of 128 bytes, each
  ``SLOT_TAG | seq u64 | manifest offset u64 | manifest length u64 | manifest sha256 (32) | crc32 u32``
  (crc32 of the slot's preceding 64 bytes); the valid slot with the highest ``seq`` is the map;
- from byte 4096: blobs, each aligned to 64 bytes: per segment the packed codes uint8 [n, code_bytes]
  (crc32), optionally float32 descriptors [n, dim] (crc32), the metadata (zlib-compressed JSON columns,
  crc32); an optional faiss index (crc32); and the manifest (JSON, sha256) that lists them all.

Append (``append``): new blobs and a new manifest are written past the published end, fsync'ed, then the
*other* slot is written with ``seq + 1`` and fsync'ed. A process killed at any point before that slot is
complete leaves the previous slot the newest valid one, i.e. the map exactly as before the append
(bytes past the published end are ignored and overwritten by the next append). A new file is written
whole to a temporary file and renamed (``fileio.atomic_write``). Appends take an exclusive ``flock``.

Verification on open: header, slot crc, manifest sha256, every blob inside the file (truncation), the
metadata crc32 when it is read; the codes' crc32 when the codes total at most ``VERIFY_CODES_BYTES``
(``verify=True`` always, ``False`` never): a 1M-place map (1.15 GB) opens without reading its codes.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import limits
from ..errors import HbvprError
from ..fileio import atomic_write

MAGIC = b"HBVPRMAP"
FORMAT_VERSION = 1
SLOT_TAG = b"HBMSLOT1"
SLOT_OFFSETS = (64, 192)
SLOT_STRUCT = struct.Struct("<8sQQQ32s")  # 64 bytes, then crc32
DATA_START = 4096
ALIGN = 64
VERIFY_CODES_BYTES = 256 << 20
CRC_CHUNK = 64 << 20


class MapFileError(HbvprError):
    """A ``.hbmap`` file that cannot be used (foreign, truncated, corrupt, newer format)."""


@dataclass
class Blob:
    """A byte range of the file: ``offset``, ``length`` and its ``crc32``."""

    offset: int
    length: int
    crc32: int

    def to_json(self) -> dict:
        return {"offset": self.offset, "length": self.length, "crc32": self.crc32}

    @classmethod
    def from_json(cls, d: dict) -> "Blob":
        return cls(int(d["offset"]), int(d["length"]), int(d["crc32"]))


def crc32_of(data) -> int:
    """Return the crc32 of a bytes-like object or array, in chunks (no full copy)."""
    view = memoryview(np.ascontiguousarray(data)).cast("B") if isinstance(data, np.ndarray) else memoryview(data)
    crc = 0
    for a in range(0, len(view), CRC_CHUNK):
        crc = zlib.crc32(view[a : a + CRC_CHUNK], crc)
    return crc & 0xFFFFFFFF


def _align(n: int) -> int:
    return (n + ALIGN - 1) // ALIGN * ALIGN


def file_header() -> bytes:
    """Return the 64-byte file header."""
    return MAGIC + struct.pack("<I", FORMAT_VERSION) + bytes(52)


def slot_bytes(seq: int, manifest_offset: int, manifest: bytes) -> bytes:
    """Return one 128-byte publish slot pointing at ``manifest``."""
    body = SLOT_STRUCT.pack(SLOT_TAG, seq, manifest_offset, len(manifest), hashlib.sha256(manifest).digest())
    return (body + struct.pack("<I", zlib.crc32(body) & 0xFFFFFFFF)).ljust(128, b"\0")


class BlobWriter:
    """Write aligned blobs into an open binary file from ``pos`` on; ``end`` is the next free byte."""

    def __init__(self, fh, pos: int):
        self.fh, self.end = fh, _align(pos)

    def write(self, data) -> Blob:
        """Write bytes or an array at the next aligned offset; return its Blob."""
        view = memoryview(np.ascontiguousarray(data)).cast("B") if isinstance(data, np.ndarray) else memoryview(data)
        offset = self.end
        self.fh.seek(offset)
        self.fh.write(view)
        self.end = _align(offset + len(view))
        return Blob(offset, len(view), crc32_of(view))


def encode_meta(columns: dict) -> bytes:
    """Return zlib-compressed JSON of metadata columns ``{name: [value per place]}``."""
    return zlib.compress(json.dumps(columns, separators=(",", ":"), allow_nan=True).encode(), 6)


def decode_meta(data: bytes, path) -> dict:
    """Return metadata columns from ``encode_meta`` bytes; MapFileError if they do not decode."""
    lim = limits.current().max_array_bytes
    try:
        inflater = zlib.decompressobj()
        raw = inflater.decompress(data, lim + 1)  # bounded: a crafted blob cannot inflate to gigabytes
        if len(raw) > lim or inflater.unconsumed_tail:
            raise MapFileError(f"map {path}: metadata inflates beyond {limits.format_bytes(lim)} "
                               "(max_array_bytes; --max-array-bytes)")
        return json.loads(raw.decode())
    except (zlib.error, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise MapFileError(f"map {path}: metadata is corrupt ({type(exc).__name__})") from None


def write_new(path, build) -> None:
    """Write a new map file atomically; ``build(writer) -> manifest dict`` writes the blobs first."""
    with atomic_write(path, "map") as fh:
        fh.write(file_header().ljust(DATA_START, b"\0"))
        writer = BlobWriter(fh, DATA_START)
        manifest = build(writer)
        _publish(fh, writer, manifest, seq=1, slot=1)


def _publish(fh, writer: BlobWriter, manifest: dict, seq: int, slot: int) -> None:
    data = json.dumps(manifest, separators=(",", ":")).encode()
    blob = writer.write(data)
    fh.flush()
    os.fsync(fh.fileno())
    fh.seek(SLOT_OFFSETS[slot])
    fh.write(slot_bytes(seq, blob.offset, data))
    fh.flush()
    os.fsync(fh.fileno())


class Published:
    """The newest published state of a map file: ``manifest`` dict, ``seq``, ``end`` (bytes in use)."""

    def __init__(self, manifest: dict, seq: int, end: int):
        self.manifest, self.seq, self.end = manifest, seq, end


def _read_slot(raw: bytes):
    body, (crc,) = raw[:64], struct.unpack("<I", raw[64:68])
    if body[:8] != SLOT_TAG or zlib.crc32(body) & 0xFFFFFFFF != crc:
        return None
    _, seq, offset, length, digest = SLOT_STRUCT.unpack(body)
    return seq, offset, length, digest


def read_published(fh, path) -> Published:
    """Return the newest valid published state of an open map file; MapFileError naming the problem."""
    size = os.fstat(fh.fileno()).st_size
    fh.seek(0)
    head = fh.read(DATA_START)
    if len(head) < 8 or head[:8] != MAGIC:
        raise MapFileError(f"{path} is not an hbvpr map (.hbmap): wrong file signature")
    if len(head) < 320:
        raise MapFileError(f"map {path} is truncated ({size} bytes)")
    (version,) = struct.unpack("<I", head[8:12])
    if version != FORMAT_VERSION:
        raise MapFileError(f"map {path} has format version {version}; this hbvpr reads version {FORMAT_VERSION}")
    slots = [s for s in (_read_slot(head[o : o + 128]) for o in SLOT_OFFSETS) if s is not None]
    problems = []
    for seq, offset, length, digest in sorted(slots, reverse=True):
        if offset + length > size:
            problems.append(f"its manifest lies past the end of the file ({size} bytes): truncated")
            continue
        fh.seek(offset)
        data = fh.read(length)
        if hashlib.sha256(data).digest() != digest:
            problems.append("its manifest checksum does not match (corrupt)")
            continue
        try:
            manifest = json.loads(data.decode())
        except (UnicodeDecodeError, ValueError, RecursionError):
            problems.append("its manifest does not parse")
            continue
        _check_extent(manifest, size, path)
        return Published(manifest, seq, _align(offset + length))
    detail = "; ".join(dict.fromkeys(problems)) or "no valid publish slot (corrupt header)"
    raise MapFileError(f"map {path} cannot be read: {detail}")


def _blobs(manifest: dict):
    for seg in manifest.get("segments", []):
        for key in ("codes", "floats", "meta"):
            if seg.get(key):
                yield seg[key]
    if manifest.get("index"):
        yield manifest["index"]["blob"]


def _check_extent(manifest: dict, size: int, path) -> None:
    for b in _blobs(manifest):
        if int(b["offset"]) + int(b["length"]) > size:
            raise MapFileError(f"map {path} is truncated: data up to byte {int(b['offset']) + int(b['length'])} "
                               f"is missing (file has {size} bytes)")


def read_blob(fh, blob: Blob, path, what: str) -> bytes:
    """Return a blob's bytes after checking its crc32; MapFileError if it differs."""
    fh.seek(blob.offset)
    data = fh.read(blob.length)
    if len(data) != blob.length or crc32_of(data) != blob.crc32:
        raise MapFileError(f"map {path}: {what} checksum does not match (the file is corrupt)")
    return data


def memmap_codes(path, blob: Blob, shape: tuple, dtype, verify: bool, what: str) -> np.ndarray:
    """Return a read-only memory map of a blob as an array of ``shape``; crc32-checked when ``verify``."""
    if int(np.prod(shape)) * np.dtype(dtype).itemsize != blob.length:
        raise MapFileError(f"map {path}: {what} has {blob.length} bytes, expected shape {shape}")
    if blob.length == 0:
        return np.zeros(shape, dtype)
    arr = np.memmap(path, dtype=dtype, mode="r", offset=blob.offset, shape=shape)
    if verify and crc32_of(arr) != blob.crc32:
        raise MapFileError(f"map {path}: {what} checksum does not match (the file is corrupt)")
    return arr


class LockedAppend:
    """Context: the map file opened for append under an exclusive flock; ``published`` its current state."""

    def __init__(self, path):
        self.path = Path(path)

    def __enter__(self):
        try:
            self.fh = open(self.path, "r+b")  # noqa: SIM115 - closed in __exit__
        except OSError as exc:
            raise HbvprError(f"cannot open map {self.path} for appending: {exc.strerror or exc}") from None
        fcntl.flock(self.fh.fileno(), fcntl.LOCK_EX)
        self.published = read_published(self.fh, self.path)
        self.writer = BlobWriter(self.fh, self.published.end)
        return self

    def publish(self, manifest: dict) -> None:
        """Write the manifest past the new blobs and publish it in the other slot (see module docstring)."""
        seq = self.published.seq + 1
        _publish(self.fh, self.writer, manifest, seq=seq, slot=seq % 2)

    def __exit__(self, *exc):
        fcntl.flock(self.fh.fileno(), fcntl.LOCK_UN)
        self.fh.close()
        return False
