"""The engine's own model file (``.hbvpr``): numpy arrays + a JSON graph, no pickle, checksummed.

A ``.hbvpr`` file is a zip written by ``numpy.savez`` (readable with
``numpy.load(path, allow_pickle=False)``) holding:

- ``a0``, ``a1``, ...: the graph's constant arrays (float32 / int32, C order);
- ``graph_json``: uint8 array, the UTF-8 JSON document
  ``{"format": "hbvpr", "format_version": 1, "graph": EngineGraph.to_spec()[0],
  "arrays": [{"key": "<op index>/<array name>", "member": "a<i>", "dtype": "<f4", "shape": [...]}],
  "payload_sha256": "<hex>"}``.

``payload_sha256`` is the SHA-256 over the arrays in the listed order, each contributing
``key + NUL + dtype + NUL + shape (JSON) + NUL`` followed by its raw little-endian bytes. Reading
checks the format name, the version, every array's dtype/shape and the checksum, then validates
the graph; any mismatch, truncation or corruption raises ``HbvprError`` naming the file.
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
import zlib
from pathlib import Path

import numpy as np

from ..engine.graph import EngineGraph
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


def _fail(path: Path, why: str) -> HbvprError:
    return HbvprError(f"model file {str(path)!r} is not a valid .hbvpr file: {why}")


def read_hbvpr(path: str | os.PathLike) -> EngineGraph:
    """Read a ``.hbvpr`` file into an ``EngineGraph``, verifying version, shapes and sha256."""
    path = Path(path)
    if not path.is_file():
        raise HbvprError(f"model file {str(path)!r} does not exist")
    try:
        with np.load(path, allow_pickle=False) as npz:
            if _GRAPH_MEMBER not in npz.files:
                raise _fail(path, f"no {_GRAPH_MEMBER!r} entry")
            raw = npz[_GRAPH_MEMBER]
            if raw.dtype != np.uint8 or raw.ndim != 1:
                raise _fail(path, f"{_GRAPH_MEMBER!r} is not a byte string")
            document = json.loads(raw.tobytes().decode("utf-8"))
            if not isinstance(document, dict) or document.get("format") != FORMAT_NAME:
                raise _fail(path, "missing format tag 'hbvpr'")
            version = document.get("format_version")
            if version != FORMAT_VERSION:
                raise HbvprError(f"model file {str(path)!r} has format version {version!r}; this "
                                 f"hbvpr reads version {FORMAT_VERSION}")
            entries, arrays = [], {}
            for item in document["arrays"]:
                key, member = str(item["key"]), str(item["member"])
                if member not in npz.files or member == _GRAPH_MEMBER:
                    raise _fail(path, f"array {key!r} (member {member!r}) is missing")
                arr = npz[member]
                if arr.dtype.str != item["dtype"] or list(arr.shape) != list(item["shape"]):
                    raise _fail(path, f"array {key!r} has dtype {arr.dtype.str} shape "
                                      f"{list(arr.shape)}, the graph says {item['dtype']} {item['shape']}")
                entries.append((key, arr))
                arrays[key] = arr
    except HbvprError:
        raise
    except (OSError, EOFError, ValueError, KeyError, TypeError, UnicodeDecodeError,
            zipfile.BadZipFile, zlib.error) as exc:
        raise _fail(path, f"{type(exc).__name__}: {exc}") from None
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
