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
from . import store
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
    with store.LockedAppend(path) as la:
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
    """Open a ``.hbmap`` file as a map of class ``cls``; MapFileError/HbvprError naming the problem."""
    if not path.is_file():
        raise HbvprError(f"map not found: {path}" if not path.exists() else f"map {path} is not a file")
    try:
        fh = open(path, "rb")  # noqa: SIM115
    except OSError as exc:
        raise HbvprError(f"cannot open map {path}: {exc.strerror or exc}") from None
    with fh:
        pub = store.read_published(fh, path)
        man = pub.manifest
        if man.get("format") != FORMAT_NAME or "segments" not in man or "model" not in man:
            raise store.MapFileError(f"{path} is not an hbvpr map (manifest without format {FORMAT_NAME!r})")
        m = cls(man["model"], int(man["n_bits"]), threads=threads, float_descriptors=man.get("float_dim") is not None,
                path=path)
        if m.code_bytes != int(man["code_bytes"]):
            raise store.MapFileError(f"map {path}: code size {man['code_bytes']} does not fit {man['n_bits']} bits")
        total = sum(int(s["codes"]["length"]) for s in man["segments"])
        check = (total <= store.VERIFY_CODES_BYTES) if verify is None else bool(verify)
        expected_first = 0
        for k, seg in enumerate(man["segments"]):
            first, n = int(seg["first_id"]), int(seg["n"])
            if first != expected_first:
                raise store.MapFileError(f"map {path}: segment {k} starts at place {first}, expected {expected_first}")
            expected_first += n
            codes = np.asarray(store.memmap_codes(path, store.Blob.from_json(seg["codes"]), (n, m.code_bytes),
                                                  np.uint8, check, f"codes of segment {k}"))
            floats = None
            if seg.get("floats"):
                floats = np.asarray(store.memmap_codes(path, store.Blob.from_json(seg["floats"]),
                                                       (n, int(man["float_dim"])), np.float32, check,
                                                       f"float descriptors of segment {k}"))
            m.places.append_segment(Segment(first, codes, floats, meta_loader=_meta_loader(path, seg["meta"], n, k)))
        if expected_first != int(man.get("places", -1)):
            raise store.MapFileError(f"map {path}: segments hold {expected_first} places, manifest says {man.get('places')}")
        if man.get("index"):
            entry = man["index"]
            data = store.read_blob(fh, store.Blob.from_json(entry["blob"]), path, "index")
            m.restore_index(entry["kind"], entry["params"], int(entry["n"]), data)
        m.threshold = man.get("threshold")
        m.calibration = man.get("calibration")
        m.n_saved = len(m)
    return m


def _meta_loader(path: Path, blob_json: dict, n: int, k: int):
    def load() -> dict:
        with open(path, "rb") as fh:
            data = store.read_blob(fh, store.Blob.from_json(blob_json), path, f"metadata of segment {k}")
        columns = store.decode_meta(data, path)
        if not isinstance(columns, dict) or any(not isinstance(v, list) or len(v) != n for v in columns.values()):
            raise store.MapFileError(f"map {path}: metadata of segment {k} does not have {n} rows")
        return columns

    return load


def file_size(path: Path) -> int:
    """Return the file size in bytes."""
    return os.stat(path).st_size
