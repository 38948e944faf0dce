"""Check a whole ``.hbmap`` (``verify_map``) and roll a damaged one back to its last intact append (``repair``).

Repair, under the map's exclusive flock: find the newest append whose manifest and every blob are intact
(``commits.last_intact``); write a backup copy of the file as it is (``<map>.bak-<UTC time>``); then
write, through ``fileio.atomic_write``, the file's bytes up to the end of that append's manifest with a
fresh header commit record, that append's slot, and its previous append's slot (the rollback point). The
appends after it are dropped, and said so. Nothing is written when the map is intact.
"""

from __future__ import annotations

import datetime
import shutil
from pathlib import Path

from ..errors import HbvprError
from ..fileio import atomic_write
from . import commits, store

COPY_CHUNK = 16 << 20


def verify_map(path) -> dict:
    """Check header, slots, manifest and every blob (codes, floats, metadata decoded, index) of a map.

    Returns ``{"generation", "places", "blobs", "bytes", "previous", "notes"}``; MapDamagedError otherwise.
    """
    path = Path(path)
    with open(path, "rb") as fh:
        pub = commits.read_published(fh, path)
        n_blobs, n_bytes = commits.verify_blobs(fh, path, pub)
        first = 0
        for k, seg in enumerate(pub.manifest["segments"]):
            n = int(seg["n"])
            store.load_meta(fh, store.Blob.from_json(seg["meta"]), n, path,
                            f"metadata of segment {k} (place ids {first}-{first + n - 1})")
            first += n
        previous = _previous(fh, pub)
    return {"generation": pub.seq, "places": int(pub.manifest.get("places", 0)), "blobs": n_blobs,
            "bytes": n_bytes, "previous": previous, "notes": list(pub.notes)}


def _previous(fh, pub: commits.Published) -> str:
    other = pub.head.slots[1 - pub.ref.generation % 2]
    if other.status != "valid" or other.ref.generation >= pub.seq:
        return f"publish slot {other.name} is {other.status}"
    manifest, problem = store.read_manifest(fh, other.ref, pub.head.size)
    if manifest is None:
        return f"generation {other.ref.generation} in publish slot {other.name}: {problem}"
    return f"generation {other.ref.generation} ({manifest.get('places')} places) in publish slot {other.name}"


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
        head = store.read_head(fh, path)
        reason = None
        try:
            pub = commits.read_published(fh, path)
            commits.verify_blobs(fh, path, pub)
        except commits.MapDamagedError as exc:
            reason = str(exc)
        if reason is None and not pub.notes:
            return {"changed": False, "reason": None, "generation": pub.seq,
                    "places": int(pub.manifest.get("places", 0)), "backup": None}
        intact = commits.last_intact(fh, path, head)
        if intact is None:
            raise commits.MapDamagedError(f"map {path}: no append is intact, nothing to roll back to "
                                          f"({reason}): rebuild the map or restore a backup")
        backup = _backup(fh, path)
        _rewrite(fh, path, head, intact)
    gens = [s.ref.generation for s in head.slots if s.status == "valid"]
    gens += [head.commit[0]] if isinstance(head.commit, tuple) else []
    from_gen = max(gens, default=intact.ref.generation)
    from_places = head.commit[1] if isinstance(head.commit, tuple) and head.commit[0] == from_gen else None
    if from_places is None and from_gen == intact.ref.generation:
        from_places = intact.places
    return {"changed": True, "reason": reason or "; ".join(pub.notes),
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
        shutil.copyfileobj(fh, out, COPY_CHUNK)
    return backup


def _rewrite(fh, path: Path, head: store.HeadState, intact: commits.Intact) -> None:
    ref = intact.ref
    end = ref.offset + ref.length
    fh.seek(ref.offset)
    manifest = fh.read(ref.length)
    slots = [bytes(store.SLOT_SIZE), bytes(store.SLOT_SIZE)]
    slots[ref.generation % 2] = store.slot_bytes(ref.generation, ref.offset, manifest)
    prev = intact.manifest.get("previous")
    prev = store.ManifestRef.from_json(prev) if isinstance(prev, dict) else None
    if prev is not None and prev.generation == ref.generation - 1 and prev.offset + prev.length <= ref.offset:
        if store.read_manifest(fh, prev, head.size)[0] is not None:  # keep a rollback point in the other slot
            fh.seek(prev.offset)
            slots[prev.generation % 2] = store.slot_bytes(prev.generation, prev.offset, fh.read(prev.length))
    other = head.slots[1 - ref.generation % 2]
    if not any(slots[other.index]) and other.status == "valid" and other.ref.generation < ref.generation:
        fh.seek(store.SLOT_OFFSETS[other.index])  # a map without previous links: keep its older slot as it is
        slots[other.index] = fh.read(store.SLOT_SIZE)
    with atomic_write(path, "map") as out:
        out.write(store.file_header(ref.generation, intact.places))
        out.write(slots[0] + slots[1])
        fh.seek(store.HEAD_BYTES)
        left = end - store.HEAD_BYTES
        while left > 0:
            chunk = fh.read(min(COPY_CHUNK, left))
            if not chunk:
                break
            out.write(chunk)
            left -= len(chunk)
