"""Which append of an ``.hbmap`` is the map: the commit rules, damage reports, and the locked append.

Generations: the map as built is generation 1, each append publishes generation g + 1 in slot
``(g + 1) % 2`` and then records it (generation, places, manifest) in the commit record (layout: ``store``).

Rules on open (``read_published``), SQLite's: a damaged or torn *completed* append is reported, never
silently replaced by the older one in the other slot.

1. The commit record names the newest completed append G. If the newest valid slot is older than G, the
   slot of G is damaged: error. (A valid slot newer than G is fine: a process killed between writing the
   slot and the commit record.)
2. The newest valid slot's manifest must match its sha256, and every blob it lists must lie inside the
   file: else error, never a fall back to the other slot.
3. A map without a commit record (written before hbvpr kept one) with a damaged slot: error, since that
   slot may have held the newest append.
4. A damaged *older* slot (the rollback point) is not an error here: the map is intact, the next append
   overwrites that slot; ``repair.verify_map`` (``map info --verify``) reports it as damage.

An append killed before its slot was written leaves the slots and commit record as they were: the map
opens as before (that append never completed; its bytes past the published end are overwritten by the
next append). ``LockedAppend`` writes on top of nothing damaged: it checks every blob's crc32 first.
``MapDamagedError`` names what is damaged and the last intact append (found along the manifests'
``previous`` links and the commit record, every blob crc32-checked) and points to ``hbvpr map repair M
--to-last-intact`` (``repair``), which restores a newest append whose slot alone is damaged from the
commit record, dropping nothing.
"""

from __future__ import annotations

import fcntl
import os
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import HbvprError
from . import store
from .store import MapFileError


class MapDamagedError(MapFileError):
    """A map whose newest completed append, header or blob is damaged or torn (message: what, and the way out)."""


@dataclass
class Published:
    """The map of a file: its ``manifest``, generation ``seq``, ``end`` (bytes in use), ``ref``, head, notes.

    ``notes``: damage that does not change the map (a damaged older slot), for ``verify_map``.
    """

    manifest: dict
    seq: int
    end: int
    ref: store.ManifestRef
    head: store.HeadState
    notes: list = field(default_factory=list)


@dataclass
class Intact:
    """An append whose manifest and every blob are intact: ``ref`` and ``manifest``."""

    ref: store.ManifestRef
    manifest: dict

    @property
    def places(self) -> int:
        return int(self.manifest.get("places", 0))


def read_published(fh, path) -> Published:
    """Return the newest completed append of an open map file; MapDamagedError/MapFileError naming the problem."""
    try:
        head = store.read_head(fh, path)
    except store.SignatureDamaged as exc:
        raise damage_error(fh, path, store.read_head(fh, path, signature=False), str(exc).split(": ", 1)[1]) from None
    if head.commit == "damaged":
        raise damage_error(fh, path, head, "its commit record (bytes 320-447) is damaged (checksum mismatch)")
    commit = head.commit
    valid = sorted((s for s in head.slots if s.status == "valid"), key=lambda s: s.ref.generation, reverse=True)
    damaged = [s for s in head.slots if s.status == "damaged"]
    if commit is not None and (not valid or valid[0].ref.generation < commit.generation):
        slot = head.slots[commit.generation % 2]
        problem = "its publish slot is empty" if slot.status == "empty" else "checksum mismatch in its publish slot"
        raise _newest_damaged(fh, path, head, commit.generation, slot.index, problem)
    if not valid:
        raise damage_error(fh, path, head, "no publish slot is intact")
    if commit is None and damaged:
        raise damage_error(fh, path, head, f"publish slot {damaged[0].name} is damaged and the map has no commit "
                                           "record (written before hbvpr kept one), so that slot may have held "
                                           "the newest append")
    top = valid[0]
    if commit is not None and top.ref.generation == commit.generation and top.ref != commit.ref:
        raise damage_error(fh, path, head, f"publish slot {top.name} and the commit record name different "
                                           f"manifests for generation {commit.generation}")
    manifest, problem = store.read_manifest(fh, top.ref, head.size)
    if manifest is None:
        raise _newest_damaged(fh, path, head, top.ref.generation, top.index, problem)
    try:
        for _, what, blob in store.manifest_blobs(manifest):
            problem = store.blob_problem(path, blob, head.size, check_crc=False)
            if problem:
                raise _newest_damaged(fh, path, head, top.ref.generation, top.index, f"{what}: {problem}")
    except (KeyError, TypeError, ValueError, AttributeError):
        raise MapFileError(f"map {path}: its manifest (generation {top.ref.generation}) is malformed") from None
    notes = [f"publish slot {s.name} (the previous append, the rollback point) is damaged" for s in damaged]
    return Published(manifest, top.ref.generation, store.append_end(top.ref), top.ref, head, notes)


def verify_blobs(fh, path, pub: Published, kinds=("codes", "floats", "meta", "index")) -> tuple[int, int]:
    """Check the crc32 of every blob of ``kinds`` the map uses; return (blobs, bytes) checked.

    MapDamagedError names the first damaged blob and the last intact append.
    """
    n = nbytes = 0
    for kind, what, blob in store.manifest_blobs(pub.manifest):
        if kind not in kinds:
            continue
        problem = store.blob_problem(path, blob, pub.head.size, check_crc=True)
        if problem:
            raise damage_error(fh, path, pub.head, f"{what} {_verb(what)} damaged ({problem})")
        n, nbytes = n + 1, nbytes + blob.length
    return n, nbytes


def blob_damaged_error(path, what: str) -> MapDamagedError:
    """Return the MapDamagedError for a blob found damaged while reading it (``store.BlobDamaged``)."""
    try:
        with open(path, "rb") as fh:
            head = store.read_head(fh, path)
            return damage_error(fh, path, head, f"{what} {_verb(what)} damaged (checksum mismatch)")
    except OSError as exc:
        return MapDamagedError(f"map {path}: {what} {_verb(what)} damaged (checksum mismatch); cannot reread the "
                               f"map: {exc.strerror or exc}")


def _verb(what: str) -> str:
    return "are" if what.startswith(("codes", "float")) else "is"


def last_intact(fh, path, head: store.HeadState) -> Intact | None:
    """Return the newest completed append whose manifest and every blob are intact, or None.

    Candidates, newest first: the valid slots, the commit record, the ``previous`` links of every
    readable manifest, and the manifest trailers found in the file (``store.scan_trailers``); none newer
    than the newest completed append (a killed append's leftovers past the published end are no candidate).
    """
    refs: dict = {}  # generation -> candidate refs, the head's and the links' before the trailers'

    def add(ref, first: bool) -> None:
        known = refs.setdefault(ref.generation, [])
        if ref in known:
            return
        if first:
            known.insert(0, ref)
        else:
            known.append(ref)

    for slot in head.slots:
        if slot.status == "valid":
            add(slot.ref, True)
    if isinstance(head.commit, store.Commit):
        add(head.commit.ref, True)
    newest = max(refs, default=None)
    for ref in store.scan_trailers(path, head.size):
        if newest is None or ref.generation <= newest:
            add(ref, False)
    seen, checked = set(), {}
    while len(seen) < len(refs):
        gen = max(g for g in refs if g not in seen)
        seen.add(gen)
        for ref in refs[gen]:
            manifest, _ = store.read_manifest(fh, ref, head.size)
            if manifest is None:
                continue
            prev = manifest.get("previous")
            prev = store.ManifestRef.from_json(prev) if isinstance(prev, dict) else None
            if prev is not None and prev.generation < gen:
                add(prev, True)
            if _all_intact(path, manifest, head.size, checked):
                return Intact(ref, manifest)
    return None


def _all_intact(path, manifest: dict, size: int, checked: dict) -> bool:
    try:
        blobs = [blob for _, _, blob in store.manifest_blobs(manifest)]
    except (KeyError, TypeError, ValueError, AttributeError):
        return False
    for blob in blobs:
        key = (blob.offset, blob.length, blob.crc32)
        if key not in checked:
            checked[key] = store.blob_problem(path, blob, size, check_crc=True) is None
        if not checked[key]:
            return False
    return True


def _newest(head: store.HeadState) -> int:
    gens = [s.ref.generation for s in head.slots if s.status == "valid"]
    return max(gens + ([head.commit.generation] if isinstance(head.commit, store.Commit) else []), default=0)


def _newest_damaged(fh, path, head, generation: int, slot_index: int, problem: str) -> MapDamagedError:
    intact = last_intact(fh, path, head)
    commit = head.commit if isinstance(head.commit, store.Commit) else None
    places = commit.places if commit is not None and commit.generation == generation else None
    lo = intact.places if intact is not None else 0
    span = f", place ids {lo}-{places - 1}" if places is not None and places > lo else ""
    what = f"the newest append (generation {generation}{span}, publish slot {'AB'[slot_index]}) is damaged ({problem})"
    return _error(path, what, intact, _newest(head))


def damage_error(fh, path, head, what: str) -> MapDamagedError:
    """Return the MapDamagedError for ``what`` is damaged, naming the last intact append."""
    return _error(path, what, last_intact(fh, path, head), _newest(head))


def _error(path, what: str, intact: Intact | None, newest: int) -> MapDamagedError:
    run = f"run `hbvpr map repair {path} --to-last-intact`"
    if intact is None:
        return MapDamagedError(f"map {path}: {what}; no earlier append is intact: rebuild the map or restore a backup")
    if intact.ref.generation >= newest:
        return MapDamagedError(f"map {path}: {what}; its data is intact (generation {intact.ref.generation}, "
                               f"{intact.places} places): {run} to rewrite the damaged part (no places are "
                               "dropped; a backup is written first)")
    return MapDamagedError(f"map {path}: {what}; the last intact append (generation {intact.ref.generation}) holds "
                           f"{intact.places} places: {run} to roll back to it (a backup is written first)")


def open_locked(path: Path, mode: str, buffering: int = -1):
    """Return ``path`` opened in ``mode`` under an exclusive flock, re-opened if it was replaced meanwhile."""
    for _ in range(100):
        try:
            fh = open(path, mode, buffering=buffering)  # noqa: SIM115 - the caller closes it
        except OSError as exc:
            raise HbvprError(f"cannot open map {path}: {exc.strerror or exc}") from None
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        try:
            st, fst = os.stat(path), os.fstat(fh.fileno())
            if (st.st_ino, st.st_dev) == (fst.st_ino, fst.st_dev):
                return fh
        except OSError:
            pass
        fh.close()  # replaced (atomic rewrite) while we waited for the lock: take the new file
    raise HbvprError(f"map {path} keeps being replaced: cannot lock it")


class LockedAppend:
    """Context: the map opened for append under an exclusive flock, every blob checked; ``published`` its state.

    On any failure before the new slot is written the file is cut back to its old size (the map is
    unchanged); an OSError (a full disk, ...) becomes one HbvprError line saying so.
    """

    def __init__(self, path):
        self.path = Path(path)
        self.slot_written = self.committed = False

    def __enter__(self):
        self.fh = open_locked(self.path, "r+b", buffering=0)  # unbuffered: a failed write leaves nothing pending
        try:
            self.published = read_published(self.fh, self.path)
            verify_blobs(self.fh, self.path, self.published)
        except BaseException:
            self.fh.close()
            raise
        self.size_before = self.published.head.size
        self.writer = store.BlobWriter(self.fh, self.published.end)
        return self

    def publish(self, manifest: dict) -> None:
        """Write the manifest past the new blobs, then the other slot, then the commit record (fsync'ed each)."""
        pub, gen = self.published, self.published.seq + 1
        data = store.manifest_bytes(dict(manifest, generation=gen, previous=pub.ref.to_json()))
        blob = self.writer.write(data)
        self.writer.write(store.slot_bytes(gen, blob.offset, data))  # the trailer
        self._sync()
        self.slot_written = True
        self.fh.seek(store.SLOT_OFFSETS[gen % 2])
        store.write_all(self.fh, store.slot_bytes(gen, blob.offset, data))
        self._sync()
        self.committed, self.places = True, int(manifest["places"])
        self.fh.seek(store.COMMIT_OFFSET)
        store.write_all(self.fh, store.commit_bytes(gen, self.places, blob.offset, data))
        self._sync()

    def _sync(self) -> None:
        os.fsync(self.fh.fileno())

    def __exit__(self, exc_type, exc, tb):
        try:
            if exc_type is not None and not self.slot_written:
                self._cut_back()
        finally:
            self.fh.close()  # closing releases the flock
        if isinstance(exc, OSError):
            reason = exc.strerror or str(exc)
            places = int(self.published.manifest.get("places", 0))
            if not self.slot_written:
                raise HbvprError(f"cannot append to map {self.path}: {reason}; the map is unchanged "
                                 f"({places} places)") from None
            if self.committed:
                raise HbvprError(f"map {self.path}: the append was published ({self.places} places), but "
                                 f"writing its commit record failed: {reason}") from None
            raise HbvprError(f"cannot append to map {self.path}: writing its publish slot failed: {reason}; "
                             f"check the map with `hbvpr map info --verify {self.path}`") from None
        return False

    def _cut_back(self) -> None:
        try:
            os.ftruncate(self.fh.fileno(), self.size_before)  # free the space of the unpublished blobs
        except OSError:
            pass
