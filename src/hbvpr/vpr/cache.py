"""Descriptor cache under ``hbvpr.paths.cache_dir()/descriptors``: atomic writes, checksummed reads.

Key = sha256 of JSON ``{"version", "describer": describer.cache_key(), "files": [[abs path, size, mtime_ns]]}``,
so a change of method, weights, preprocessing or any file invalidates the entry. An entry is two files:
``<key>.npy`` (``descriptors`` [N_ok, D], read with ``allow_pickle=False``) and ``<key>.json``
(``keep`` [N] bools, False = unreadable image, only stored by ``--skip-bad-images`` runs; ``bad_files``;
``crc32`` of the descriptor bytes, dtype and shape: an integrity check against torn or corrupted files,
2x faster than sha256 here, which matters for a 264 MB warm read). Each file goes to a temporary file in the same
folder, is fsynced and moved into place with ``os.replace``; the JSON record is written last and names the
checksum of the array, so an interrupted run leaves either no entry or a complete one, and a stale or torn
array is caught by its checksum. An entry that fails to load or whose checksum does not match is deleted and
recomputed. Loaded descriptors are a read-only memory map of the array file (no copy: on a VM each fresh
page of a copied 132 MB array costs a page fault; the checksum pass maps the file's cached pages); the
map stays valid when the entry is later replaced or deleted, since entries are never written in place.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
import warnings
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import arrayio, paths
from ..errors import HbvprError
from ..fileio import atomic_write

CACHE_VERSION = 2  # 2: crc32 record checksum (was sha256)


@dataclass
class CacheEntry:
    """A cached extraction: descriptors of the kept images, the keep mask and the unreadable files."""

    descriptors: np.ndarray
    keep: np.ndarray
    bad_files: list[str]


def _checksum(desc: np.ndarray) -> str:
    """Return the hex CRC-32 of the array's dtype, shape and bytes (zlib)."""
    crc = zlib.crc32(f"{desc.dtype.str}{desc.shape}".encode())
    crc = zlib.crc32(memoryview(np.ascontiguousarray(desc)).cast("B"), crc)
    return f"{crc:08x}"


class DescriptorCache:
    """Descriptor cache rooted at ``root`` (default ``cache_dir()/descriptors``)."""

    def __init__(self, root: Path | None = None):
        self.root = Path(root) if root is not None else paths.cache_dir() / "descriptors"
        self._pending: list[threading.Thread] = []

    def key(self, describer_key: dict, files: list[Path]) -> str:
        """Return the hex key for a describer's ``cache_key()`` and the files' paths/sizes/mtimes."""
        stats = []
        folders: dict[str, str] = {}  # abspath(p) == join(abspath(dirname(p)), basename(p)), once per folder
        for p in files:
            head, tail = os.path.split(os.fspath(p))
            folder = folders.get(head)
            if folder is None:
                folder = folders[head] = os.path.abspath(head or os.curdir)
            full = os.path.join(folder, tail) if tail else os.path.abspath(p)
            try:
                st = os.stat(full)
            except OSError:
                stats.append([full, -1, -1])
                continue
            stats.append([full, st.st_size, st.st_mtime_ns])
        blob = json.dumps({"version": CACHE_VERSION, "describer": describer_key, "files": stats},
                          sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()

    def path(self, key: str) -> Path:
        """Return the descriptor array file of ``key`` (its record is the same path with ``.json``)."""
        return self.root / key[:2] / f"{key}.npy"

    def _drop(self, key: str) -> None:
        for p in (self.path(key).with_suffix(".json"), self.path(key)):
            try:
                p.unlink()
            except OSError:
                pass

    def load(self, key: str) -> CacheEntry | None:
        """Return the entry of ``key``, or None if absent or corrupt (a corrupt entry is deleted)."""
        path = self.path(key)
        record_path = path.with_suffix(".json")
        if not record_path.is_file():
            return None
        try:
            record = json.loads(record_path.read_text())
            desc = arrayio.memmap_npy(path, "descriptor cache entry")  # page cache mapped, not copied
            keep = np.asarray(record["keep"], dtype=bool)
            bad = [str(b) for b in record["bad_files"]]
            if record["crc32"] != _checksum(desc) or int(keep.sum()) != len(desc) or desc.ndim != 2:
                raise ValueError("checksum mismatch")
        except (HbvprError, OSError, ValueError, KeyError, TypeError, EOFError, RecursionError) as exc:
            warnings.warn(f"hbvpr: corrupt descriptor cache entry {path} ({exc}); recomputing", stacklevel=2)
            self._drop(key)
            return None
        return CacheEntry(desc, keep, bad)

    def store_in_background(self, key: str, entry: CacheEntry) -> None:
        """Start ``store(key, entry)`` in a thread (the write and fsync overlap the caller's work).

        ``flush()`` waits for it; a failed write is reported there as a warning. The entry stays
        atomic: a process killed mid-write leaves no entry (at most a stray temporary file).
        """
        thread = threading.Thread(target=self._store_or_warn, args=(key, entry), name="hbvpr-cache-store")
        thread.start()
        self._pending.append(thread)

    def _store_or_warn(self, key: str, entry: CacheEntry) -> None:
        try:
            self.store(key, entry)
        except OSError as exc:
            warnings.warn(f"hbvpr: could not write the descriptor cache under {self.root}: {exc}", stacklevel=2)

    def flush(self) -> None:
        """Wait until every ``store_in_background`` write has finished."""
        while self._pending:
            self._pending.pop().join()

    def store(self, key: str, entry: CacheEntry) -> Path:
        """Write ``entry`` atomically (array, then the JSON record; temp file + fsync + os.replace)."""
        path = self.path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        desc = np.ascontiguousarray(entry.descriptors)
        record = {"keep": np.asarray(entry.keep, bool).tolist(), "bad_files": list(entry.bad_files),
                  "crc32": _checksum(desc), "shape": list(desc.shape), "dtype": desc.dtype.str}
        with atomic_write(path, "descriptor cache entry") as fh:
            np.save(fh, desc, allow_pickle=False)
        with atomic_write(path.with_suffix(".json"), "descriptor cache record") as fh:
            fh.write(json.dumps(record).encode())
        return path
