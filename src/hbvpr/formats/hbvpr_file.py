"""The engine's own model file (``.hbvpr``): numpy arrays + a JSON graph, no pickle, checksummed.

A ``.hbvpr`` file is a zip written by ``numpy.savez`` (readable with
``numpy.load(path, allow_pickle=False)``) holding:

- ``a0``, ``a1``, ...: the graph's constant arrays (float32 / int32, C order);
- ``graph_json``: uint8 array, the UTF-8 JSON document
  ``{"format": "hbvpr", "format_version": 1, "graph": EngineGraph.to_spec()[0],
  "arrays": [{"key": "<op index>/<array name>", "member": "a<i>", "dtype": "<f4", "shape": [...]}],
  "payload_sha256": "<hex>"}``. The graph's ``metadata.source`` is stored as the source file's name only,
  with its sha256 as ``metadata.source_sha256`` (:func:`portable_metadata`), never an absolute path.

``payload_sha256`` is the SHA-256 over the arrays in the listed order, each contributing
``key + NUL + dtype + NUL + shape (JSON) + NUL`` followed by its raw little-endian bytes. Reading
checks the format name, the version, every array's dtype/shape and the checksum, then validates
the graph; any mismatch, truncation or corruption raises ``HbvprError`` naming the file.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from .. import arrayio, limits
from ..ir.graph import EngineGraph
from ..errors import HbvprError
from ..fileio import atomic_write

FORMAT_NAME = "hbvpr"
FORMAT_VERSION = 1
SUFFIX = ".hbvpr"
_GRAPH_MEMBER = "graph_json"
_ALLOWED_DTYPES = ("<f4", "<i4")


def _canonical(arr: np.ndarray) -> np.ndarray:
    arr = np.ascontiguousarray(arr)
    if arr.dtype.str not in _ALLOWED_DTYPES:
        little = arr.dtype.newbyteorder("<")
        if little.str not in _ALLOWED_DTYPES:
            raise HbvprError(f"array dtype {arr.dtype} cannot be stored (float32/int32 only)")
        arr = arr.astype(little)
    return arr


def payload_sha256(entries: list[tuple[str, np.ndarray]]) -> str:
    """Return the hex SHA-256 of ``[(key, array), ...]`` as defined in the module docstring."""
    digest = hashlib.sha256()
    for key, arr in entries:
        digest.update(key.encode("utf-8") + b"\0" + arr.dtype.str.encode("ascii") + b"\0"
                      + json.dumps([int(s) for s in arr.shape]).encode("ascii") + b"\0")
        digest.update(np.ascontiguousarray(arr).tobytes())
    return digest.hexdigest()


def write_hbvpr(graph: EngineGraph, path: str | os.PathLike) -> Path:
    """Write ``graph`` to ``path`` (``.hbvpr``) atomically; return the path written."""
    path = Path(path)
    graph.validate()
    spec, arrays = graph.to_spec()
    spec["metadata"] = portable_metadata(spec.get("metadata") or {})
    entries = [(key, _canonical(arr)) for key, arr in arrays.items()]
    members = {f"a{i}": arr for i, (_, arr) in enumerate(entries)}
    document = {
        "format": FORMAT_NAME, "format_version": FORMAT_VERSION, "graph": spec,
        "arrays": [{"key": key, "member": f"a{i}", "dtype": arr.dtype.str,
                    "shape": [int(s) for s in arr.shape]} for i, (key, arr) in enumerate(entries)],
        "payload_sha256": payload_sha256(entries),
    }
    try:
        text = json.dumps(document, sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise HbvprError(f"model {graph.name}: graph metadata is not JSON-serializable: {exc}") from None
    members[_GRAPH_MEMBER] = np.frombuffer(text.encode("utf-8"), dtype=np.uint8)
    with atomic_write(path, "model file") as fh:
        np.savez(fh, **members)
    return path


def portable_metadata(metadata: dict) -> dict:
    """Return graph metadata to store: ``source`` cut to its file name, with ``source_sha256`` beside it.

    The exporting machine's absolute path (its user's home, its folders) is not the model's business; the
    file name and the source file's sha256 (``sha256`` of a graph read from a ``.tflite``) identify it.
    """
    out = dict(metadata)
    source = out.get("source")
    if isinstance(source, str) and source:
        out["source"] = Path(source.replace("\\", "/")).name
        if "sha256" in out and "source_sha256" not in out:
            out["source_sha256"] = out["sha256"]
    return out


def _fail(path: Path, why: str) -> HbvprError:
    return HbvprError(f"model file {str(path)!r} is not a valid .hbvpr file: {why}")


def read_hbvpr(path: str | os.PathLike) -> EngineGraph:
    """Read a ``.hbvpr`` file into an ``EngineGraph``, verifying version, shapes and sha256.

    Sizes are checked before reading: the members' declared uncompressed total against
    ``limits.max_array_bytes``, each member's ``.npy`` header against its zip entry; the graph JSON
    must not nest deeper than ``limits.MAX_JSON_DEPTH`` and holds no NaN/Infinity.
    """
    path = Path(path)
    if not path.is_file():
        raise HbvprError(f"model file {str(path)!r} does not exist")
    with arrayio.NpzArchive(path, "model file") as npz:
        if _GRAPH_MEMBER not in npz.files:
            raise _fail(path, f"no {_GRAPH_MEMBER!r} entry")
        arrayio.check_array_bytes(npz.uncompressed_bytes(), "model file", path, "all arrays together")
        raw = npz.read(_GRAPH_MEMBER)
        if raw.dtype != np.uint8 or raw.ndim != 1:
            raise _fail(path, f"{_GRAPH_MEMBER!r} is not a byte string")
        document = _parse_json(path, raw.tobytes())
        if not isinstance(document, dict) or document.get("format") != FORMAT_NAME:
            raise _fail(path, "missing format tag 'hbvpr'")
        version = document.get("format_version")
        if version != FORMAT_VERSION:
            raise HbvprError(f"model file {str(path)!r} has format version {version!r:.40}; this "
                             f"hbvpr reads version {FORMAT_VERSION}")
        listed = document.get("arrays")
        if not isinstance(listed, list):
            raise _fail(path, "'arrays' must be a list")
        entries, arrays = [], {}
        for item in listed:
            if (not isinstance(item, dict) or not all(isinstance(item.get(k), str) for k in ("key", "member", "dtype"))
                    or not isinstance(item.get("shape"), list)):
                raise _fail(path, f"malformed 'arrays' entry {str(item)[:100]}")
            key, member = item["key"], item["member"]
            if member not in npz.files or member == _GRAPH_MEMBER:
                raise _fail(path, f"array {key!r:.80} (member {member!r:.80}) is missing")
            arr = npz.read(member)
            if arr.dtype.str != item["dtype"] or list(arr.shape) != item["shape"]:
                raise _fail(path, f"array {key!r:.80} has dtype {arr.dtype.str} shape "
                                  f"{list(arr.shape)}, the graph says {item['dtype']} {item['shape']}")
            entries.append((key, arr))
            arrays[key] = arr
    expected = document.get("payload_sha256")
    actual = payload_sha256(entries)
    if actual != expected:
        raise _fail(path, f"payload sha256 mismatch (file says {expected}, arrays hash to {actual})")
    try:
        return EngineGraph.from_spec(document["graph"], arrays)
    except HbvprError as exc:
        raise _fail(path, str(exc)) from None
    except (KeyError, TypeError) as exc:
        raise _fail(path, f"malformed graph ({exc!r})") from None


def _parse_json(path: Path, data: bytes):
    """Parse the graph JSON strictly: UTF-8, no NaN/Infinity, nesting at most ``limits.MAX_JSON_DEPTH``."""

    def refuse_constant(name):
        raise ValueError(f"non-finite number {name} is not allowed")

    try:
        document = json.loads(data.decode("utf-8"), parse_constant=refuse_constant)
    except RecursionError:
        raise _fail(path, f"graph JSON nests deeper than {limits.MAX_JSON_DEPTH} levels") from None
    except (UnicodeDecodeError, ValueError) as exc:
        raise _fail(path, f"graph JSON is invalid: {exc}") from None
    stack = [(document, 1)]
    while stack:
        value, depth = stack.pop()
        if depth > limits.MAX_JSON_DEPTH:
            raise _fail(path, f"graph JSON nests deeper than {limits.MAX_JSON_DEPTH} levels")
        children = value.values() if isinstance(value, dict) else value if isinstance(value, list) else ()
        stack.extend((child, depth + 1) for child in children if isinstance(child, (dict, list)))
    return document
