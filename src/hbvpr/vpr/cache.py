"""Descriptor cache under ``hbvpr.paths.cache_dir()/descriptors``: atomic writes, checksummed reads.

Key = sha256 of JSON ``{"version", "describer": describer.cache_key(), "files": [[abs path, size, mtime_ns]]}``,
so a change of method, weights, preprocessing or any file invalidates the entry. An entry is one ``.npz``
(``allow_pickle=False``) holding ``descriptors`` [N_ok, D], ``keep`` bool [N] (False = unreadable image,
only stored by ``--skip-bad-images`` runs), ``bad_files`` str [N_bad] and ``checksum`` (sha256 of the
descriptor bytes, dtype and shape). Writes go to a temporary file in the same folder, are fsynced and moved in
place with ``os.replace``, so an interrupted run leaves either the old state or the complete entry. An entry
that fails to load or whose checksum does not match is deleted and recomputed.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import paths

CACHE_VERSION = 1


@dataclass
class CacheEntry:
    """A cached extraction: descriptors of the kept images, the keep mask and the unreadable files."""

    descriptors: np.ndarray
    keep: np.ndarray
    bad_files: list[str]


def _checksum(desc: np.ndarray) -> str:
    h = hashlib.sha256()
    h.update(f"{desc.dtype.str}{desc.shape}".encode())
    h.update(np.ascontiguousarray(desc).data)
    return h.hexdigest()


class DescriptorCache:
    """Descriptor cache rooted at ``root`` (default ``cache_dir()/descriptors``)."""

    def __init__(self, root: Path | None = None):
        self.root = Path(root) if root is not None else paths.cache_dir() / "descriptors"

    def key(self, describer_key: dict, files: list[Path]) -> str:
        """Return the hex key for a describer's ``cache_key()`` and the files' paths/sizes/mtimes."""
        stats = []
        for p in files:
            try:
                st = os.stat(p)
            except OSError:
                stats.append([str(Path(p).resolve()), -1, -1])
                continue
            stats.append([str(Path(p).resolve()), st.st_size, st.st_mtime_ns])
        blob = json.dumps({"version": CACHE_VERSION, "describer": describer_key, "files": stats},
                          sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()

    def path(self, key: str) -> Path:
        """Return the entry file of ``key``."""
        return self.root / f"{key[:2]}" / f"{key}.npz"

    def load(self, key: str) -> CacheEntry | None:
        """Return the entry of ``key``, or None if absent or corrupt (a corrupt entry is deleted)."""
        path = self.path(key)
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                desc = z["descriptors"]
                keep = z["keep"].astype(bool)
                bad = [str(b) for b in z["bad_files"]]
                checksum = str(z["checksum"])
            if checksum != _checksum(desc) or int(keep.sum()) != len(desc):
                raise ValueError("checksum mismatch")
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            warnings.warn(f"hbvpr: corrupt descriptor cache entry {path} ({exc}); recomputing", stacklevel=2)
            try:
                path.unlink()
            except OSError:
                pass
            return None
        return CacheEntry(desc, keep, bad)

    def store(self, key: str, entry: CacheEntry) -> Path:
        """Write ``entry`` atomically (temp file + fsync + os.replace); return its path."""
        path = self.path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{key[:16]}-", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, descriptors=entry.descriptors, keep=np.asarray(entry.keep, bool),
                         bad_files=np.asarray(entry.bad_files, dtype=str),
                         checksum=np.asarray(_checksum(entry.descriptors)))
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        except BaseException:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise
        return path
