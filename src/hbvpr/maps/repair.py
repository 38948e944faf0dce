"""Check a whole ``.hbmap`` (``verify_map``) and roll a damaged one back to its last intact append (``repair``).

Repair, under the map's exclusive flock: find the newest append whose manifest and every blob are intact
(``commits.last_intact``); write a backup copy of the file as it is (``<map>.bak-<UTC time>``); then
write, through ``fileio.atomic_write``, the file's bytes up to the end of that append's manifest and a fresh
trailer, under a fresh commit record, that append's slot and its previous append's slot (the rollback
point). The appends after it are dropped, and said so. Nothing is written when the map is intact.
"""

from __future__ import annotations

import datetime
import os
import shutil
from pathlib import Path

from ..errors import HbvprError
from ..fileio import atomic_write
from . import commits, store

COPY_CHUNK = 16 << 20


def verify_map(path) -> dict:
    """Check header, slots, commit record, manifests and every blob (metadata decoded too) of a map.

    The previous append's slot and manifest (the rollback point) count too. Returns ``{"generation",
    "places", "blobs", "bytes", "previous"}``; MapDamagedError naming the first damage otherwise.
    """
    path = Path(path)
    with open(path, "rb") as fh:
        pub, n_blobs, n_bytes, previous = _check(fh, path)
        first = 0
        for k, seg in enumerate(pub.manifest["segments"]):
            n = int(seg["n"])
            store.load_meta(fh, store.Blob.from_json(seg["meta"]), n, path,
                            f"metadata of segment {k} (place ids {first}-{first + n - 1})")
            first += n
    return {"generation": pub.seq, "places": int(pub.manifest.get("places", 0)), "blobs": n_blobs,
            "bytes": n_bytes, "previous": previous}


def _check(fh, path: Path):
    """Return (published, blobs, bytes, previous in words) when nothing is damaged; MapDamagedError otherwise."""
    pub = commits.read_published(fh, path)
    n_blobs, n_bytes = commits.verify_blobs(fh, path, pub)
    if pub.notes:
        raise commits.damage_error(fh, path, pub.head, pub.notes[0])
    commit = pub.head.commit
    if isinstance(commit, store.Commit) and commit.generation == pub.seq:  # written with a trailer: check it
        at = store.append_end(pub.ref) - store.SLOT_SIZE
        fh.seek(at)
        raw = fh.read(store.SLOT_SIZE)
        trailer = store.parse_slot(0, raw) if len(raw) == store.SLOT_SIZE else store.Slot(0, "missing (truncated)")
        if trailer.ref != pub.ref:
            raise commits.damage_error(fh, path, pub.head, f"the trailer of the newest append's manifest (bytes "
                                                           f"{at}-{at + store.SLOT_SIZE - 1}) is {trailer.status}")
    other = pub.head.slots[1 - pub.ref.generation % 2]
    if other.status != "valid":
        return pub, n_blobs, n_bytes, f"none (publish slot {other.name} is empty)"
    manifest, problem = store.read_manifest(fh, other.ref, pub.head.size)
    what = f"generation {other.ref.generation} in publish slot {other.name}"
    if manifest is None:
        raise commits.damage_error(fh, path, pub.head, f"the previous append ({what}, the rollback point) is "
                                                       f"damaged ({problem})")
    return pub, n_blobs, n_bytes, f"{what} ({manifest.get('places')} places)"


def repair(path) -> dict:
    """Roll a map back to its last intact append (see the module docstring); return what was done.

    ``{"changed", "reason", "from_generation", "from_places", "generation", "places", "backup"}``
    (``from_places`` None when the damaged append's place count is unknown). MapDamagedError when no
    append is intact.
    """
    path = Path(path)
    if not path.is_file():
        raise HbvprError(f"map not found: {path}" if not path.exists() else f"map {path} is not a file")
    with commits.open_locked(path, "rb") as fh:
        try:
            head = store.read_head(fh, path)
        except store.SignatureDamaged:
            head = store.read_head(fh, path, signature=False)
        reason = None
        try:
            pub = _check(fh, path)[0]
        except commits.MapDamagedError as exc:
            reason = str(exc)
        if reason is None:
            return {"changed": False, "reason": None, "generation": pub.seq,
                    "places": int(pub.manifest.get("places", 0)), "backup": None}
        intact = commits.last_intact(fh, path, head)
        if intact is None:
            raise commits.MapDamagedError(f"map {path}: no append is intact, nothing to roll back to "
                                          f"({reason}): rebuild the map or restore a backup")
        backup = _backup(fh, path)
        _rewrite(fh, path, head, intact)
    gens = [s.ref.generation for s in head.slots if s.status == "valid"]
    commit = head.commit if isinstance(head.commit, store.Commit) else None
    from_gen = max(gens + ([commit.generation] if commit else []), default=intact.ref.generation)
    from_places = commit.places if commit is not None and commit.generation == from_gen else None
    if from_places is None and from_gen == intact.ref.generation:
        from_places = intact.places
    return {"changed": True, "reason": reason,
            "from_generation": from_gen, "from_places": from_places, "generation": intact.ref.generation,
            "places": intact.places, "backup": str(backup)}


def _backup(fh, path: Path) -> Path:
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    backup = path.with_name(f"{path.name}.bak-{stamp}")
    k = 1
    while backup.exists():
        k += 1
        backup = path.with_name(f"{path.name}.bak-{stamp}-{k}")
    fh.seek(0)
    with atomic_write(backup, "map backup") as out:
        os.fchmod(out.fileno(), os.fstat(fh.fileno()).st_mode & 0o7777)  # as private as the map
        shutil.copyfileobj(fh, out, COPY_CHUNK)
    return backup


def _rewrite(fh, path: Path, head: store.HeadState, intact: commits.Intact) -> None:
    ref = intact.ref
    end = store.align(ref.offset + ref.length)
    fh.seek(ref.offset)
    manifest = fh.read(ref.length)
    slots = [bytes(store.SLOT_SIZE), bytes(store.SLOT_SIZE)]
    slots[ref.generation % 2] = store.slot_bytes(ref.generation, ref.offset, manifest)
    rollback = _rollback_slot(fh, head, intact)
    if rollback is not None:
        slots[rollback[0]] = rollback[1]
    with atomic_write(path, "map") as out:
        os.fchmod(out.fileno(), os.fstat(fh.fileno()).st_mode & 0o7777)  # keep the map's permissions
        out.write(store.file_header() + slots[0] + slots[1])
        out.write(store.commit_bytes(ref.generation, intact.places, ref.offset, manifest))
        fh.seek(store.HEAD_BYTES)
        left = end - store.HEAD_BYTES
        while left > 0:
            chunk = fh.read(min(COPY_CHUNK, left))
            if not chunk:
                break
            out.write(chunk)
            left -= len(chunk)
        out.write(bytes(max(0, left)) + store.slot_bytes(ref.generation, ref.offset, manifest))  # a fresh trailer


def _rollback_slot(fh, head: store.HeadState, intact: commits.Intact):
    """Return (slot index, slot bytes) for the append before ``intact`` when its manifest is intact, else None."""
    ref, candidates = intact.ref, []
    prev = intact.manifest.get("previous")
    if isinstance(prev, dict) and store.ManifestRef.from_json(prev) is not None:
        candidates.append(store.ManifestRef.from_json(prev))
    other = head.slots[1 - ref.generation % 2]
    if other.status == "valid":
        candidates.append(other.ref)  # maps without previous links: their older slot
    for cand in candidates:
        if cand.generation < ref.generation and cand.generation % 2 != ref.generation % 2 \
                and cand.offset + cand.length <= ref.offset and store.read_manifest(fh, cand, head.size)[0] is not None:
            fh.seek(cand.offset)
            return cand.generation % 2, store.slot_bytes(cand.generation, cand.offset, fh.read(cand.length))
    return None
