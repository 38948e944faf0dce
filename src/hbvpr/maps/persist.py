"""Map <-> ``.hbmap`` file: the manifest (JSON) and the save / append / open steps (layout in ``store``).

Manifest: ``{"format": "hbmap", "version", "created", "model": {identity}, "n_bits", "code_bytes",
"float_dim", "places", "segments": [{"first_id", "n", "codes": blob, "floats": blob|null, "meta": blob}],
"threshold", "calibration", "index": {"kind", "params", "n", "blob"}|null}`` (blob = offset, length, crc32).
Metadata columns are JSON lists, one value per place (null where a place has none).
"""

from __future__ import annotations

import datetime
import os
from pathlib import Path

import numpy as np

from ..errors import HbvprError
from ..fileio import remove_stale_temps
from . import commits, store
from .segments import Segment

FORMAT_NAME = "hbmap"


def now_iso() -> str:
    """Return the current UTC time as ISO 8601 (for the manifest)."""
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _plain(value):
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    if isinstance(value, Path):
        return str(value)
    raise HbvprError(f"map metadata values must be numbers or strings, got {type(value).__name__}")


def _columns(rows: list[dict]) -> dict:
    names: dict = {}
    for row in rows:
        for k in row:
            names.setdefault(k, None)
    return {k: [_plain(row.get(k)) for row in rows] for k in names}


def _write_segment(writer: store.BlobWriter, first_id: int, codes, floats, rows) -> dict:
    return {"first_id": int(first_id), "n": int(len(codes)), "codes": writer.write(np.asarray(codes)).to_json(),
            "floats": writer.write(np.asarray(floats, np.float32)).to_json() if floats is not None else None,
            "meta": writer.write(store.encode_meta(_columns(rows))).to_json()}


def _manifest(m, segments: list[dict], index: dict | None) -> dict:
    return {"format": FORMAT_NAME, "version": store.FORMAT_VERSION, "created": now_iso(), "model": m.identity,
            "n_bits": m.n_bits, "code_bytes": m.code_bytes, "float_dim": m.n_bits if m.float_descriptors else None,
            "places": len(m), "segments": segments, "threshold": m.threshold, "calibration": m.calibration,
            "index": index}


def _index_entry(m, writer) -> dict | None:
    state = m.index_state()
    if state is None:
        return None
    kind, params, n, data = state
    return {"kind": kind, "params": params, "n": n, "blob": writer.write(np.frombuffer(data, np.uint8)).to_json()}


def save_map(m, path: Path) -> None:
    """Write map ``m`` whole to ``path`` (atomic replace); ``m`` then belongs to that file."""

    def build(writer):
        segments = []
        for seg in m.places.segments:
            segments.append(_write_segment(writer, seg.first_id, seg.codes, seg.floats, seg.rows()))
        pend = m.places.pending()
        if pend is not None:
            segments.append(_write_segment(writer, *pend))
        return _manifest(m, segments, _index_entry(m, writer))

    store.write_new(path, build)
    m.places.seal_pending()
    m.path, m.n_saved, m.settings_changed = path, len(m), False


def append_map(m, path: Path | None) -> None:
    """Append the places added since ``m`` was opened/saved to its file, with one atomic publish."""
    if path is None:
        raise HbvprError("this map was never saved: use save(path) first")
    if not path.is_file():
        save_map(m, path)
        return
    with commits.LockedAppend(path) as la:
        old = la.published.manifest
        if old.get("model") != m.identity:
            raise HbvprError(f"map {path} was built with another model than this map")
        if int(old.get("places", -1)) != m.n_saved:
            raise HbvprError(f"map {path} holds {old.get('places')} places, but this map expected "
                             f"{m.n_saved}: it was changed by someone else since it was opened")
        segments = list(old["segments"])
        pend = m.places.pending()
        if pend is None and not m.settings_changed:
            return
        if pend is not None:
            segments.append(_write_segment(la.writer, *pend))
        index = old.get("index") if (pend is None and not m.settings_changed) else _index_entry(m, la.writer)
        la.publish(_manifest(m, segments, index))
    m.places.seal_pending()
    m.path, m.n_saved, m.settings_changed = path, len(m), False


def open_map(cls, path: Path, threads: int, verify: bool | None):
    """Open a ``.hbmap`` file as a map of class ``cls``; MapFileError/HbvprError naming the problem.

    ``verify``: True checks every blob's crc32, False none (the index's when it is read), None every blob
    when codes and floats total at most ``store.VERIFY_CODES_BYTES``, else the metadata only.
    Stale temporary files of this map (killed builds) are removed first.
    """
    if not path.is_file():
        raise HbvprError(f"map not found: {path}" if not path.exists() else f"map {path} is not a file")
    remove_stale_temps(path)
    try:
        fh = open(path, "rb")  # noqa: SIM115
    except OSError as exc:
        raise HbvprError(f"cannot open map {path}: {exc.strerror or exc}") from None
    with fh:
        pub = commits.read_published(fh, path)
        man = pub.manifest
        if man.get("format") != FORMAT_NAME or "segments" not in man or "model" not in man:
            raise store.MapFileError(f"{path} is not an hbvpr map (manifest without format {FORMAT_NAME!r})")
        if verify is not False:
            large = sum(b.length for kind, _, b in store.manifest_blobs(man) if kind in ("codes", "floats"))
            kinds = ("codes", "floats", "meta") if verify or large <= store.VERIFY_CODES_BYTES else ("meta",)
            commits.verify_blobs(fh, path, pub, kinds + (("index",) if verify else ()))
        try:
            m = _segments_of(cls, man, path, threads)
            if man.get("index"):
                entry = man["index"]
                data = store.read_blob(fh, store.Blob.from_json(entry["blob"]), path, "the search index")
                m.restore_index(entry["kind"], entry["params"], int(entry["n"]), data)
        except store.BlobDamaged as exc:
            raise commits.blob_damaged_error(path, exc.what) from None
    m.threshold = man.get("threshold")
    m.calibration = man.get("calibration")
    m.n_saved = len(m)
    return m


def _segments_of(cls, man: dict, path: Path, threads: int):
    m = cls(man["model"], int(man["n_bits"]), threads=threads, float_descriptors=man.get("float_dim") is not None,
            path=path)
    if m.code_bytes != int(man["code_bytes"]):
        raise store.MapFileError(f"map {path}: code size {man['code_bytes']} does not fit {man['n_bits']} bits")
    expected_first = 0
    for k, seg in enumerate(man["segments"]):
        first, n = int(seg["first_id"]), int(seg["n"])
        if first != expected_first:
            raise store.MapFileError(f"map {path}: segment {k} starts at place {first}, expected {expected_first}")
        expected_first += n
        span = f"segment {k} (place ids {first}-{first + n - 1})"
        codes = np.asarray(store.memmap_codes(path, store.Blob.from_json(seg["codes"]), (n, m.code_bytes),
                                              np.uint8, f"codes of {span}"))
        floats = None
        if seg.get("floats"):
            floats = np.asarray(store.memmap_codes(path, store.Blob.from_json(seg["floats"]),
                                                   (n, int(man["float_dim"])), np.float32,
                                                   f"float descriptors of {span}"))
        m.places.append_segment(Segment(first, codes, floats, meta_loader=_meta_loader(path, seg["meta"], n,
                                                                                      f"metadata of {span}")))
    if expected_first != int(man.get("places", -1)):
        raise store.MapFileError(f"map {path}: segments hold {expected_first} places, manifest says {man.get('places')}")
    return m


def _meta_loader(path: Path, blob_json: dict, n: int, what: str):
    def load() -> dict:
        try:
            with open(path, "rb") as fh:
                return store.load_meta(fh, store.Blob.from_json(blob_json), n, path, what)
        except store.BlobDamaged as exc:
            raise commits.blob_damaged_error(path, exc.what) from None
        except OSError as exc:
            raise HbvprError(f"cannot read map {path}: {exc.strerror or exc}") from None

    return load


def file_size(path: Path) -> int:
    """Return the file size in bytes."""
    return os.stat(path).st_size
