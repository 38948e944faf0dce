"""The ``.hbmap`` file layout: header, commit record, publish slots, checksummed blobs; codes memory-mapped.

Layout (little-endian; no pickle anywhere):

- bytes 0..63: file header ``MAGIC`` (8 bytes) + format version uint32 + zeros;
- bytes 64..319: two publish slots of 128 bytes, each
  ``SLOT_TAG | seq u64 | manifest offset u64 | manifest length u64 | manifest sha256 (32) | crc32 u32``
  (crc32 of the slot's preceding 64 bytes); ``seq`` is the append's generation (1 = the map as built),
  generation g lives in slot ``g % 2``; a slot of zeros is empty;
- bytes 320..447: the commit record, written after the slot of each completed append:
  ``COMMIT_TAG | generation u64 | places u64 | manifest offset u64 | manifest length u64 | manifest sha256 |
  crc32 u32`` (crc32 of the preceding 72 bytes). Zeros in maps written before hbvpr kept one; it lies in
  bytes that format version 1 always left unused, so the version is still 1 and older readers ignore it;
- from byte 4096: blobs, each aligned to 64 bytes: per segment the packed codes uint8 [n, code_bytes]
  (crc32), optionally float32 descriptors [n, dim] (crc32), the metadata (zlib-compressed JSON columns,
  crc32); an optional faiss index (crc32); the manifest (JSON, sha256) that lists them all, with its
  ``generation`` and a ``previous`` link (generation, offset, length, sha256) to the manifest it replaced;
  and right after it (aligned) a 128-byte trailer in the slot format pointing at that manifest, so that
  ``scan_trailers`` finds every generation's manifest even when the slots and links are lost.

Which generation is the map, what counts as damage, the append protocol and repair: ``commits``. A new
file is written whole to a temporary file and renamed (``fileio.atomic_write``).
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import zlib
from dataclasses import dataclass

import numpy as np

from .. import limits
from ..errors import HbvprError
from ..fileio import atomic_write, remove_stale_temps

MAGIC = b"HBVPRMAP"
FORMAT_VERSION = 1
SLOT_TAG = b"HBMSLOT1"
SLOT_OFFSETS = (64, 192)
SLOT_SIZE = 128
SLOT_STRUCT = struct.Struct("<8sQQQ32s")  # 64 bytes, then crc32
COMMIT_TAG = b"HBMCOMIT"
COMMIT_OFFSET = 320
COMMIT_STRUCT = struct.Struct("<8sQQQQ32s")  # 72 bytes, then crc32
HEAD_BYTES = 448  # header + both slots + commit record
DATA_START = 4096
ALIGN = 64
VERIFY_CODES_BYTES = 256 << 20
CRC_CHUNK = 64 << 20


class MapFileError(HbvprError):
    """A ``.hbmap`` file that cannot be used (foreign, truncated, corrupt, newer format)."""


class BlobDamaged(MapFileError):
    """A blob whose bytes are missing or whose crc32 does not match; ``what`` names it."""

    def __init__(self, message: str, what: str):
        super().__init__(message)
        self.what = what


class SignatureDamaged(MapFileError):
    """A map file (valid slots or commit record) whose 8-byte signature is damaged."""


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


@dataclass(frozen=True)
class ManifestRef:
    """Where one generation's manifest lies: ``generation``, ``offset``, ``length``, ``sha256`` (32 bytes)."""

    generation: int
    offset: int
    length: int
    sha256: bytes

    def to_json(self) -> dict:
        return {"generation": self.generation, "offset": self.offset, "length": self.length,
                "sha256": self.sha256.hex()}

    @classmethod
    def from_json(cls, d) -> "ManifestRef | None":
        try:
            return cls(int(d["generation"]), int(d["offset"]), int(d["length"]), bytes.fromhex(d["sha256"]))
        except (TypeError, KeyError, ValueError):
            return None


@dataclass
class Slot:
    """One publish slot as read: ``status`` "valid" | "empty" | "damaged", ``index`` 0/1, ``ref`` if valid."""

    index: int
    status: str
    ref: ManifestRef | None = None

    @property
    def name(self) -> str:
        return "AB"[self.index]


@dataclass
class Commit:
    """The commit record: the newest completed append's ``places`` and ``ref`` (generation, manifest)."""

    places: int
    ref: ManifestRef

    @property
    def generation(self) -> int:
        return self.ref.generation


@dataclass
class HeadState:
    """The parsed head of a map file: ``size`` bytes, ``commit`` (Commit | None = absent | "damaged"), slots."""

    size: int
    commit: Commit | str | None
    slots: list


def crc32_of(data) -> int:
    """Return the crc32 of a bytes-like object or array, in chunks (no full copy)."""
    view = memoryview(np.ascontiguousarray(data)).cast("B") if isinstance(data, np.ndarray) else memoryview(data)
    crc = 0
    for a in range(0, len(view), CRC_CHUNK):
        crc = zlib.crc32(view[a : a + CRC_CHUNK], crc)
    return crc & 0xFFFFFFFF


def align(n: int) -> int:
    """Return ``n`` rounded up to the blob alignment (64 bytes)."""
    return (n + ALIGN - 1) // ALIGN * ALIGN


def append_end(ref: ManifestRef) -> int:
    """Return where the blobs of the append after ``ref``'s start: past its manifest and its trailer."""
    return align(ref.offset + ref.length) + SLOT_SIZE


def commit_bytes(generation: int, places: int, manifest_offset: int, manifest: bytes) -> bytes:
    """Return the 128-byte commit record naming ``manifest`` (of ``generation``, holding ``places``)."""
    body = COMMIT_STRUCT.pack(COMMIT_TAG, generation, places, manifest_offset, len(manifest),
                              hashlib.sha256(manifest).digest())
    return (body + struct.pack("<I", zlib.crc32(body) & 0xFFFFFFFF)).ljust(128, b"\0")


def file_header() -> bytes:
    """Return the 64-byte file header."""
    return MAGIC + struct.pack("<I", FORMAT_VERSION) + bytes(52)


def slot_bytes(seq: int, manifest_offset: int, manifest: bytes) -> bytes:
    """Return one 128-byte publish slot pointing at ``manifest``."""
    body = SLOT_STRUCT.pack(SLOT_TAG, seq, manifest_offset, len(manifest), hashlib.sha256(manifest).digest())
    return (body + struct.pack("<I", zlib.crc32(body) & 0xFFFFFFFF)).ljust(SLOT_SIZE, b"\0")


def _parse_commit(raw: bytes):
    if not any(raw):
        return None
    body, (crc,) = raw[:72], struct.unpack("<I", raw[72:76])
    if body[:8] != COMMIT_TAG or zlib.crc32(body) & 0xFFFFFFFF != crc:
        return "damaged"
    _, generation, places, offset, length, digest = COMMIT_STRUCT.unpack(body)
    return Commit(places, ManifestRef(generation, offset, length, digest))


def scan_trailers(path, size: int) -> list:
    """Return the ManifestRef of every valid manifest trailer in the file (slot-format records past byte 4096)."""
    import mmap

    refs = []
    if size <= DATA_START:
        return refs
    with open(path, "rb") as fh, mmap.mmap(fh.fileno(), size, access=mmap.ACCESS_READ) as mm:
        pos = mm.find(SLOT_TAG, DATA_START)
        while pos >= 0:
            if pos % ALIGN == 0 and pos + SLOT_SIZE <= size:
                slot = parse_slot(0, mm[pos : pos + SLOT_SIZE])
                if slot.status == "valid" and slot.ref.offset + slot.ref.length <= pos:
                    refs.append(slot.ref)
            pos = mm.find(SLOT_TAG, pos + 1)
    return refs


def parse_slot(index: int, raw: bytes) -> Slot:
    """Return a publish slot (or manifest trailer) parsed from its 128 bytes."""
    if not any(raw):
        return Slot(index, "empty")
    body, (crc,) = raw[:64], struct.unpack("<I", raw[64:68])
    if body[:8] != SLOT_TAG or zlib.crc32(body) & 0xFFFFFFFF != crc:
        return Slot(index, "damaged")
    _, seq, offset, length, digest = SLOT_STRUCT.unpack(body)
    return Slot(index, "valid", ManifestRef(seq, offset, length, digest))


def read_head(fh, path, signature: bool = True) -> HeadState:
    """Return the parsed header, slots and commit record of an open map file.

    MapFileError for a foreign, truncated or newer file; ``SignatureDamaged`` when the signature is wrong
    but a valid slot or commit record shows the file is a map (``signature=False``: do not check it).
    """
    size = os_size(fh)
    fh.seek(0)
    head = fh.read(HEAD_BYTES)
    if len(head) >= HEAD_BYTES:
        state = HeadState(size, _parse_commit(head[COMMIT_OFFSET:HEAD_BYTES]),
                          [parse_slot(i, head[o : o + SLOT_SIZE]) for i, o in enumerate(SLOT_OFFSETS)])
    if signature and head[:8] != MAGIC:
        if len(head) >= HEAD_BYTES and (isinstance(state.commit, Commit) or any(s.ref for s in state.slots)):
            raise SignatureDamaged(f"map {path}: its file signature (bytes 0-7) is damaged")
        raise MapFileError(f"{path} is not an hbvpr map (.hbmap): wrong file signature")
    if len(head) < HEAD_BYTES:
        raise MapFileError(f"map {path} is truncated ({size} bytes): its header is incomplete")
    (version,) = struct.unpack("<I", head[8:12])
    if version != FORMAT_VERSION:
        raise MapFileError(f"map {path} has format version {version}; this hbvpr reads version {FORMAT_VERSION}")
    return state


def os_size(fh) -> int:
    """Return the size in bytes of an open file."""
    return os.fstat(fh.fileno()).st_size


def read_manifest(fh, ref: ManifestRef, size: int):
    """Return (manifest dict, None) for a generation's manifest, or (None, the problem in words)."""
    if ref.offset < DATA_START or ref.offset + ref.length > size:
        return None, f"its manifest lies past the end of the file ({size} bytes): truncated"
    fh.seek(ref.offset)
    data = fh.read(ref.length)
    if hashlib.sha256(data).digest() != ref.sha256:
        return None, "checksum mismatch in its manifest"
    try:
        manifest = json.loads(data.decode())
    except (UnicodeDecodeError, ValueError, RecursionError):
        return None, "its manifest does not parse"
    if not isinstance(manifest, dict) or not isinstance(manifest.get("segments"), list):
        return None, "its manifest lists no segments"
    return manifest, None


def manifest_blobs(manifest: dict):
    """Yield (kind, what, Blob) for every blob a manifest uses; kind is codes|floats|meta|index.

    ``what`` names it for messages, e.g. "metadata of segment 2 (place ids 89-91)".
    """
    first = 0
    for k, seg in enumerate(manifest.get("segments", [])):
        n = int(seg.get("n", 0))
        span = f"segment {k} (place ids {first}-{first + n - 1})" if n else f"segment {k}"
        for kind, what in (("codes", "codes"), ("floats", "float descriptors"), ("meta", "metadata")):
            if seg.get(kind):
                yield kind, f"{what} of {span}", Blob.from_json(seg[kind])
        first += n
    if manifest.get("index"):
        yield "index", "the search index", Blob.from_json(manifest["index"]["blob"])


def blob_problem(path, blob: Blob, size: int, check_crc: bool) -> str | None:
    """Return why a blob is unusable ("missing: truncated", "checksum mismatch") or None when it is intact."""
    if blob.offset < DATA_START or blob.offset + blob.length > size:
        return f"missing: the file ends at byte {size} (truncated)"
    if check_crc and blob.length:
        if crc32_of(np.memmap(path, np.uint8, "r", blob.offset, (blob.length,))) != blob.crc32:
            return "checksum mismatch"
    return None


class BlobWriter:
    """Write aligned blobs into an open binary file from ``pos`` on; ``end`` is the next free byte."""

    def __init__(self, fh, pos: int):
        self.fh, self.end = fh, align(pos)

    def write(self, data) -> Blob:
        """Write bytes or an array at the next aligned offset; return its Blob."""
        view = memoryview(np.ascontiguousarray(data)).cast("B") if isinstance(data, np.ndarray) else memoryview(data)
        offset = self.end
        self.fh.seek(offset)
        write_all(self.fh, view)
        self.end = align(offset + len(view))
        return Blob(offset, len(view), crc32_of(view))


def write_all(fh, data) -> None:
    """Write all of ``data`` to ``fh`` (buffered or raw: a raw file may take fewer bytes per call)."""
    view, done = memoryview(data).cast("B"), 0
    while done < len(view):
        n = fh.write(view[done:])
        if not n:
            raise OSError(f"write returned {n}")
        done += n


def manifest_bytes(manifest: dict) -> bytes:
    """Return the manifest as compact JSON bytes."""
    return json.dumps(manifest, separators=(",", ":")).encode()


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


def load_meta(fh, blob: Blob, n: int, path, what: str) -> dict:
    """Return a segment's metadata columns ``{name: [n values]}`` (crc32-checked, decoded, row count checked)."""
    columns = decode_meta(read_blob(fh, blob, path, what), path)
    if not isinstance(columns, dict) or any(not isinstance(v, list) or len(v) != n for v in columns.values()):
        raise MapFileError(f"map {path}: {what} does not have {n} rows")
    return columns


def write_new(path, build) -> None:
    """Write a new map file atomically; ``build(writer) -> manifest dict`` writes the blobs first.

    Stale temporary files of earlier killed writes of this map are removed first (``fileio``).
    """
    remove_stale_temps(path)
    with atomic_write(path, "map") as fh:
        fh.write(bytes(DATA_START))
        writer = BlobWriter(fh, DATA_START)
        manifest = dict(build(writer), generation=1, previous=None)
        data = manifest_bytes(manifest)
        blob = writer.write(data)
        writer.write(slot_bytes(1, blob.offset, data))  # the trailer
        fh.seek(0)
        fh.write(file_header())
        fh.seek(SLOT_OFFSETS[1])
        fh.write(slot_bytes(1, blob.offset, data))
        fh.seek(COMMIT_OFFSET)
        fh.write(commit_bytes(1, int(manifest["places"]), blob.offset, data))


def read_blob(fh, blob: Blob, path, what: str) -> bytes:
    """Return a blob's bytes after checking its crc32; BlobDamaged if it is missing or differs."""
    fh.seek(blob.offset)
    data = fh.read(blob.length)
    if len(data) != blob.length or crc32_of(data) != blob.crc32:
        raise BlobDamaged(f"map {path}: {what} is damaged (checksum mismatch)", what)
    return data


def memmap_codes(path, blob: Blob, shape: tuple, dtype, what: str) -> np.ndarray:
    """Return a read-only memory map of a blob as an array of ``shape`` (checksums: ``commits``)."""
    if int(np.prod(shape)) * np.dtype(dtype).itemsize != blob.length:
        raise MapFileError(f"map {path}: {what} has {blob.length} bytes, expected shape {shape}")
    if blob.length == 0:
        return np.zeros(shape, dtype)
    return np.memmap(path, dtype=dtype, mode="r", offset=blob.offset, shape=shape)
