"""``milvus``: a map's codes in a Milvus collection (``pip install 'hbvpr[milvus]'``), for fleet-sized maps.

One collection per map: ``id`` INT64 primary key (the place id), ``code`` BINARY_VECTOR of ``n_bits``
(the packed code, dim 9216 for the HB nets), ``meta`` JSON (the place's metadata row). The collection's
description is ``hbvpr map {"format": "hbvpr-map/1", "n_bits": ..., "identity": {...}}`` with the model
identity of the map (``describe.identity_of``); every ``search`` re-reads it and raises HbvprError when
it is not the identity the backend was opened with (a map is never queried with another network).

Index ``flat`` = ``BIN_FLAT`` (exact, the default), ``ivf`` = ``BIN_IVF_FLAT`` with ``nlist`` lists and
``nprobe`` lists visited per query (``SearchParams.nprobe``; default ``DEFAULT_NPROBE``). The metric is
``HAMMING``; reads are ``Session``-consistent (a process sees its own inserts at once, others' after
Milvus's time tick, ~0.2 s; ``Strong`` would make every search wait for that tick).

Ties: Milvus orders equal distances arbitrarily. ``search`` asks for ``k + TIE_MARGIN`` hits and re-sorts
them by (hamming, id); a query whose k-th distance is also the largest one returned (the tie group may go
on past what was returned) is asked again with 4x the limit, up to Milvus's top-k cap ``MAX_TOPK``. So
with ``flat`` the result equals the exact backend's (same ids, same order) whenever the places at the
k-th distance and below number at most ``MAX_TOPK``; ``ivf`` is approximate (the same re-sort applies to
what it finds).

Credentials: the token (``user:password`` or an API key) comes only from the environment variable
``HBVPR_MILVUS_TOKEN``; it is never written (``save`` stores uri, collection and index only), a URI with
credentials in it is refused, and error messages name the URI with the token scrubbed out.
"""

from __future__ import annotations

import json
import logging
import os
import re
import time
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np

from ...errors import HbvprError
from ..describe import IDENTITY_KEYS, check_same_identity
from .base import SearchParams, check_codes, check_ids, check_k, order_results

TOKEN_ENV = "HBVPR_MILVUS_TOKEN"
FORMAT = "hbvpr-map/1"
DESCRIPTION_PREFIX = "hbvpr map "
INDEX_TYPES = {"flat": "BIN_FLAT", "ivf": "BIN_IVF_FLAT"}
DEFAULT_NLIST = 1024
DEFAULT_NPROBE = 16
TIE_MARGIN = 8
MAX_TOPK = 16384
INSERT_ROWS = 2048
CONSISTENCY = "Session"
SEARCH_QUERIES = 256  # queries per search request (Milvus caps nq and the message size)
DEFAULT_TIMEOUT_S = 30.0
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]{0,254}$")


def token() -> str:
    """Return the Milvus token from ``HBVPR_MILVUS_TOKEN`` ("" when unset)."""
    return os.environ.get(TOKEN_ENV, "")


def scrub(text: str) -> str:
    """Return ``text`` with the token (and each of its ``user:password`` parts) replaced by ``***``."""
    secret = token()
    for part in sorted({secret, *secret.split(":")}, key=len, reverse=True):
        if len(part) >= 3:
            text = text.replace(part, "***")
    return text


def check_uri(uri) -> str:
    """Return ``uri`` as given; HbvprError when it is empty or carries credentials (use the env variable)."""
    uri = str(uri or "").strip()
    if not uri:
        raise HbvprError("--milvus-uri is required (e.g. http://localhost:19530)")
    try:
        parts = urlsplit(uri)
        has_user = parts.username is not None or parts.password is not None
    except ValueError:
        raise HbvprError(f"--milvus-uri {scrub(uri)!r} is not a URI") from None
    if has_user or parts.query:
        host = parts.hostname or "?"
        raise HbvprError(f"--milvus-uri for {host} carries credentials or options: give the URI without them "
                         f"and the token in the environment variable {TOKEN_ENV}")
    return uri


def check_collection_name(name) -> str:
    """Return a valid Milvus collection name (letters, digits, _; not starting with a digit) or HbvprError."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise HbvprError(f"--collection {name!r}: a Milvus collection name is letters, digits and _ "
                         "(not starting with a digit, at most 255 characters)")
    return name


def collection_for(map_path) -> str:
    """Return the default collection name of a map file: its stem with other characters as ``_``."""
    stem = re.sub(r"[^A-Za-z0-9_]", "_", Path(map_path).stem)[:255] or "map"
    return stem if not stem[0].isdigit() else f"map_{stem}"[:255]


def _pymilvus():
    try:
        import pymilvus
    except ImportError:
        raise HbvprError("pymilvus is not installed: pip install 'hbvpr[milvus]'") from None
    for name in [n for n in logging.root.manager.loggerDict if n.startswith("pymilvus")] + ["pymilvus"]:
        logging.getLogger(name).setLevel(logging.CRITICAL + 1)  # its errors become HbvprErrors, once
    return pymilvus


def description_of(identity: dict, n_bits: int) -> str:
    """Return the collection description that records a map's model identity and code length."""
    ident = {k: identity.get(k) for k in (*IDENTITY_KEYS, "name")}
    return DESCRIPTION_PREFIX + json.dumps({"format": FORMAT, "n_bits": int(n_bits), "identity": ident},
                                           sort_keys=True)


class MilvusBackend:
    """A map's places in a Milvus collection (see the module docstring); ``Backend`` protocol."""

    kind = "milvus"

    def __init__(self, n_bits: int, uri: str | None = None, collection: str = "hbvpr_map", index: str = "flat",
                 nlist: int = DEFAULT_NLIST, identity: dict | None = None, timeout_s: float = DEFAULT_TIMEOUT_S):
        if int(n_bits) <= 0 or int(n_bits) % 8:
            raise HbvprError(f"milvus backend: n_bits must be a positive multiple of 8, got {n_bits}")
        if index not in INDEX_TYPES:
            raise HbvprError(f"--milvus-index {index!r}: choose from {', '.join(INDEX_TYPES)}")
        if not isinstance(nlist, (int, np.integer)) or not 1 <= int(nlist) <= 65536:
            raise HbvprError(f"--nlist must be an integer in [1, 65536], got {nlist!r}")
        self.n_bits, self.uri = int(n_bits), check_uri(uri)
        self.collection, self.index, self.nlist = check_collection_name(collection), index, int(nlist)
        self.identity, self.timeout_s = identity, float(timeout_s)
        self.build_s = 0.0
        self._client = None
        self._description: str | None = None

    # -- connection and errors -----------------------------------------------------------------------
    def where(self) -> str:
        """Return "Milvus at URI (collection NAME)" for messages (the token scrubbed out)."""
        return f"Milvus at {scrub(self.uri)} (collection {self.collection})"

    def _call(self, what: str, fn, *args, **kwargs):
        """Return ``fn(*args, **kwargs)``; pymilvus and network errors as HbvprError naming the URI."""
        try:
            return fn(*args, **kwargs)
        except HbvprError:
            raise
        except Exception as exc:  # noqa: BLE001 - pymilvus and grpc raise many kinds; none may leak the token
            detail = getattr(exc, "message", None) or str(exc) or type(exc).__name__
            raise HbvprError(f"{self.where()}: {what} failed: {scrub(str(detail))}") from None

    @property
    def client(self):
        """The connected ``pymilvus.MilvusClient`` (connected on first use)."""
        if self._client is None:
            pymilvus = _pymilvus()
            try:
                self._client = pymilvus.MilvusClient(uri=self.uri, token=token(), timeout=self.timeout_s)
            except Exception as exc:  # noqa: BLE001 - pymilvus raises many kinds; none may leak the token
                detail = getattr(exc, "message", None) or str(exc) or "no answer"
                raise HbvprError(f"cannot connect to Milvus at {scrub(self.uri)}: {scrub(str(detail))}") from None
        return self._client

    # -- the collection's identity -----------------------------------------------------------------------
    def read_header(self) -> dict:
        """Return the collection's {"format", "n_bits", "identity"}; HbvprError if it is no hbvpr map."""
        try:  # one round trip per search: has_collection only to explain a failure
            info = self._call("describe_collection", self.client.describe_collection, self.collection)
        except HbvprError:
            if not self.exists():
                raise HbvprError(f"{self.where()}: no such collection (publish it with hbvpr map publish)") from None
            raise
        text = str(info.get("description") or "")
        try:
            header = json.loads(text[len(DESCRIPTION_PREFIX):]) if text.startswith(DESCRIPTION_PREFIX) else None
        except json.JSONDecodeError:
            header = None
        if not isinstance(header, dict) or header.get("format") != FORMAT or \
                not isinstance(header.get("identity"), dict):
            raise HbvprError(f"{self.where()}: not an hbvpr map (its description has no hbvpr model identity)")
        if header.get("n_bits") != self.n_bits:
            raise HbvprError(f"{self.where()}: holds {header.get('n_bits')}-bit codes, this map has {self.n_bits}")
        header["description"] = text
        return header

    def check(self) -> dict:
        """Check the collection against the expected identity (first call: adopt it if none); return header.

        The first check also adopts the collection's index (``flat`` or ``ivf`` and its ``nlist``).
        """
        header = self.read_header()
        if self.identity is None:
            self.identity = header["identity"]
        check_same_identity(header["identity"], self.identity, self.where())
        if self._description is None:
            index = self._call("describe_index", self.client.describe_index, self.collection, index_name="code")
            kinds = {v: k for k, v in INDEX_TYPES.items()}
            self.index = kinds.get((index or {}).get("index_type"), self.index)
            self.nlist = int((index or {}).get("nlist", self.nlist))
        self._description = header["description"]
        return header

    # -- Backend protocol ---------------------------------------------------------------------------------
    def build(self, codes_bits: np.ndarray, ids: np.ndarray, meta: list | None = None) -> None:
        """Replace the collection with codes uint8 [n, n_bits / 8] under ids int64 [n] (+ metadata rows)."""
        self.build_blocks([(codes_bits, ids, meta)])

    def build_blocks(self, blocks) -> None:
        """Replace the collection with blocks of (codes uint8 [b, n_bits / 8], ids int64 [b], meta rows or None)."""
        if self.identity is None:
            raise HbvprError("milvus backend: build needs the map's model identity (identity=...)")
        t0 = time.perf_counter()
        self._create()
        for codes_bits, ids, meta in blocks:
            self._insert(codes_bits, ids, meta)
        client = self.client
        if self.index == "ivf":  # BIN_IVF_FLAT is built on sealed segments (Milvus seals the others itself)
            self._call("flush", client.flush, self.collection)
        params = client.prepare_index_params()
        params.add_index("code", index_type=INDEX_TYPES[self.index], metric_type="HAMMING",
                         params={"nlist": self.nlist} if self.index == "ivf" else {})
        self._call("create_index", client.create_index, self.collection, params)
        self._call("load_collection", client.load_collection, self.collection)
        self.check()
        self.build_s = time.perf_counter() - t0

    def exists(self) -> bool:
        """Return True when the collection exists on the server."""
        return bool(self._call("has_collection", self.client.has_collection, self.collection))

    def _create(self) -> None:
        pymilvus = _pymilvus()
        client = self.client
        if self.exists():
            self._call("drop_collection", client.drop_collection, self.collection)
        schema = client.create_schema(auto_id=False, enable_dynamic_field=False,
                                      description=description_of(self.identity, self.n_bits))
        schema.add_field("id", pymilvus.DataType.INT64, is_primary=True)
        schema.add_field("code", pymilvus.DataType.BINARY_VECTOR, dim=self.n_bits)
        schema.add_field("meta", pymilvus.DataType.JSON)
        self._call("create_collection", client.create_collection, self.collection, schema=schema,
                   consistency_level=CONSISTENCY)

    def add(self, codes_bits: np.ndarray, ids: np.ndarray, meta: list | None = None) -> None:
        """Insert codes uint8 [n, n_bits / 8] under new ids int64 [n] (+ metadata rows)."""
        self.check()
        self._insert(codes_bits, ids, meta)

    def _insert(self, codes_bits, ids, meta) -> None:
        codes = check_codes(codes_bits, self.n_bits)
        ids = check_ids(ids, len(codes))
        if meta is not None and len(meta) != len(codes):
            raise HbvprError(f"{len(meta)} metadata rows for {len(codes)} places")
        for a in range(0, len(codes), INSERT_ROWS):
            rows = [{"id": int(ids[i]), "code": codes[i].tobytes(), "meta": _plain(meta[i] if meta else {})}
                    for i in range(a, min(a + INSERT_ROWS, len(codes)))]
            self._call("insert", self.client.insert, self.collection, rows)

    def search(self, query_bits: np.ndarray, k: int, params: SearchParams | None = None,
               stop: int | None = None, start: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Return (ids int64 [q, k], hamming int64 [q, k]) of queries uint8 [q, n_bits / 8], (hamming, id) order.

        Only places with ``start <= id < stop`` are candidates (stop None: no upper bound). Ties at the
        k-th distance: see the module docstring.
        """
        queries, k = check_codes(query_bits, self.n_bits, "queries"), check_k(k)
        if k > MAX_TOPK:
            raise HbvprError(f"{self.where()}: k {k} is more than Milvus's top-k limit {MAX_TOPK}")
        self.check()
        nprobe = params.nprobe if params is not None and params.nprobe else DEFAULT_NPROBE
        search_params = {"metric_type": "HAMMING", "params": {"nprobe": int(nprobe)} if self.index == "ivf" else {}}
        got_ids = [np.zeros(0, np.int64)] * len(queries)
        got_d = [np.zeros(0, np.int64)] * len(queries)
        pending, limit = list(range(len(queries))), min(k + TIE_MARGIN, MAX_TOPK)
        while pending:
            hits = []
            for a in range(0, len(pending), SEARCH_QUERIES):
                hits += self._call("search", self.client.search, self.collection,
                                   data=[queries[i].tobytes() for i in pending[a : a + SEARCH_QUERIES]], limit=limit,
                                   anns_field="code", search_params=search_params, consistency_level=CONSISTENCY,
                                   filter=_id_filter(int(start), stop))
            still = []
            for i, row in zip(pending, hits):
                got_ids[i] = np.asarray([h["id"] for h in row], np.int64)
                got_d[i] = np.rint([h["distance"] for h in row]).astype(np.int64)
                if not _complete(got_d[i], k, limit) and limit < MAX_TOPK:
                    still.append(i)
            pending, limit = still, min(4 * limit, MAX_TOPK)
        width = max([len(g) for g in got_ids] + [1])
        ids = np.full((len(queries), width), -1, np.int64)
        dist = np.full((len(queries), width), self.n_bits + 1, np.int64)
        for i, (g, d) in enumerate(zip(got_ids, got_d)):
            ids[i, : len(g)], dist[i, : len(d)] = g, d
        return order_results(ids, dist, k, self.n_bits)

    def meta(self, ids) -> list[dict]:
        """Return the metadata rows of place ids (``{}`` for an id not in the collection)."""
        ids = [int(i) for i in np.asarray(ids, np.int64).ravel() if i >= 0]
        if not ids:
            return []
        rows = self._call("get", self.client.get, self.collection, ids=ids, output_fields=["meta"])
        by_id = {int(r["id"]): dict(r.get("meta") or {}) for r in rows}
        return [by_id.get(i, {}) for i in ids]

    def handle(self) -> dict:
        """Return the handle description: kind, uri, collection, index, nlist, n_bits (never credentials)."""
        return {"kind": self.kind, "uri": self.uri, "collection": self.collection, "index": self.index,
                "nlist": self.nlist, "n_bits": self.n_bits}

    def save(self, path) -> None:
        """Write the handle description (JSON) to ``path``; the token stays in the environment."""
        from ...fileio import write_json

        write_json(path, self.handle(), what="Milvus handle")

    @classmethod
    def load(cls, path, n_bits: int) -> "MilvusBackend":
        """Return the backend of a handle written by ``save``, connected and checked."""
        try:
            handle = json.loads(Path(path).read_text(encoding="utf-8"))
            out = cls(n_bits, uri=handle["uri"], collection=handle["collection"], index=handle.get("index", "flat"),
                      nlist=int(handle.get("nlist", DEFAULT_NLIST)))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise HbvprError(f"cannot read Milvus handle {path}: {exc}") from None
        out.check()
        return out

    def stats(self) -> dict:
        """Return {"kind", "n", "build_s", "memory_bytes" (0: held by the server), "uri", "collection", ...}."""
        rows = self._call("count", self.client.query, self.collection, filter="id >= 0",
                          output_fields=["count(*)"])
        n = int(rows[0]["count(*)"]) if rows else 0
        index = self._call("describe_index", self.client.describe_index, self.collection, index_name="code")
        return {**self.handle(), "n": n, "build_s": self.build_s, "memory_bytes": 0,
                "index_type": (index or {}).get("index_type"), "metric_type": (index or {}).get("metric_type")}


def publish(m, backend: MilvusBackend, replace: bool = False) -> dict:
    """Upload every place of map ``m`` (ids, codes, metadata rows, model identity) to ``backend``'s collection.

    An existing collection is replaced only with ``replace``. Returns ``backend.stats()`` plus ``places``.
    """
    if backend.n_bits != m.code_bytes * 8:
        raise HbvprError(f"map has {m.code_bytes * 8}-bit codes, the backend {backend.n_bits}")
    if backend.exists() and not replace:
        raise HbvprError(f"{backend.where()} exists already: give --replace to overwrite it")
    backend.identity = dict(m.identity)

    def blocks():
        for first, codes in m.code_blocks():
            for a in range(0, len(codes), INSERT_ROWS):
                ids = np.arange(first + a, first + min(a + INSERT_ROWS, len(codes)), dtype=np.int64)
                yield codes[a : a + INSERT_ROWS], ids, [m.meta(int(i)) for i in ids]

    backend.build_blocks(blocks())
    return {**backend.stats(), "places": len(m)}


def _id_filter(start: int, stop: int | None) -> str:
    """Return the Milvus boolean expression for ``start <= id < stop`` ("" for every id)."""
    parts = ([f"id >= {start}"] if start > 0 else []) + ([f"id < {int(stop)}"] if stop is not None else [])
    return " and ".join(parts)


def _complete(dist: np.ndarray, k: int, limit: int) -> bool:
    """Return True when hits with distances ``dist`` (any order) hold every place tied at the k-th distance."""
    if len(dist) < limit:
        return True  # fewer hits than asked: every candidate was returned
    ordered = np.sort(dist)
    return bool(ordered[-1] > ordered[min(k, len(ordered)) - 1])


def _plain(row: dict) -> dict:
    """Return a metadata row with numpy scalars as Python numbers (JSON-ready)."""
    return {str(k): (v.item() if isinstance(v, np.generic) else v) for k, v in dict(row).items()}
