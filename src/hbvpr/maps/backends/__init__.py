"""Map search backends by name: the only list of index kinds (``BACKENDS``), made with ``get_backend``.

``BACKENDS`` maps a kind to ``"module:Class"`` (imported on first use, so faiss or pymilvus load only
when their backend is asked for); ``register(kind, "module:Class")`` adds one at run time. Each class
follows ``base.Backend`` and is constructed as ``Class(n_bits, **options)``.
"""

from __future__ import annotations

import importlib

from ...errors import HbvprError
from .base import Backend, SearchParams

BACKENDS: dict[str, str] = {
    "exact": "hbvpr.maps.backends.exact:ExactBackend",
    "twostage": "hbvpr.maps.backends.twostage:TwoStageBackend",
    "faiss-flat": "hbvpr.maps.backends.faiss_index:FaissFlatBackend",
    "faiss-hnsw": "hbvpr.maps.backends.faiss_index:FaissHNSWBackend",
    "faiss-ivf": "hbvpr.maps.backends.faiss_index:FaissIVFBackend",
    "milvus": "hbvpr.maps.backends.milvus:MilvusBackend",
}

__all__ = ["BACKENDS", "Backend", "SearchParams", "backend_class", "get_backend", "register"]


def register(kind: str, target: str) -> None:
    """Add (or replace) backend ``kind`` implemented by ``"module:Class"``."""
    if ":" not in target:
        raise HbvprError(f"backend {kind!r}: target must be 'module:Class', got {target!r}")
    BACKENDS[str(kind)] = target


def backend_class(kind: str):
    """Return the class of backend ``kind`` (importing its module); HbvprError for an unknown kind."""
    target = BACKENDS.get(kind)
    if target is None:
        raise HbvprError(f"unknown map backend {kind!r} (choose from {', '.join(BACKENDS)})")
    module, _, name = target.partition(":")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:
        raise HbvprError(f"map backend {kind!r} is not available ({target}): {exc}") from None


def get_backend(kind: str, n_bits: int, **options) -> Backend:
    """Return a new, empty backend ``kind`` for ``n_bits``-bit codes (``options``: the backend's own)."""
    try:
        return backend_class(kind)(int(n_bits), **options)
    except TypeError as exc:
        raise HbvprError(f"map backend {kind!r}: bad options {sorted(options)}: {exc}") from None
