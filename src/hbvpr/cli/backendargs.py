"""Search-backend options of the commands that search a map (``map query``, ``map calibrate``, ``loop``).

``--backend NAME`` takes any name of the registry (``maps.backends.BACKENDS``, the one list of index kinds)
and the per-call search parameters ``--ef``, ``--nprobe``, ``--rerank``, ``--candidates``; ``--backend milvus`` also takes
the Milvus options (``milvusargs``) and searches the map's published collection through a
``RemoteMapView``.
"""

from __future__ import annotations

from ..errors import HbvprError
from .milvusargs import add_milvus_arguments, milvus_backend_from_args


def backend_kinds() -> list[str]:
    """Return the registered backend names (``maps.backends.BACKENDS``)."""
    from ..maps.backends import BACKENDS

    return list(BACKENDS)


def add_backend_arguments(p, default: str) -> None:
    """Add ``--backend NAME``, ``--ef``, ``--nprobe``, ``--rerank`` and the Milvus options to parser ``p``."""
    kinds = backend_kinds()
    p.add_argument("--backend", choices=kinds, default=None, metavar="NAME",
                   help=f"search backend: {', '.join(kinds)} (default: {default}); one the map does not store "
                        "is built in memory for this run; milvus searches the map's published collection")
    p.add_argument("--ef", type=int, default=None, metavar="N", help="faiss-hnsw: search breadth per query")
    p.add_argument("--nprobe", type=int, default=None, metavar="N", help="faiss-ivf: lists visited per query")
    p.add_argument("--rerank", type=int, default=None, metavar="R", help="twostage: places re-ranked exactly")
    p.add_argument("--candidates", type=int, default=None, metavar="C",
                   help="twostage: places kept by the first (head) scan")
    add_milvus_arguments(p)


def search_params(args):
    """Return the ``SearchParams`` of ``add_backend_arguments``' flags; HbvprError for values < 1."""
    from ..maps.backends import SearchParams

    for name in ("ef", "nprobe", "rerank", "candidates"):
        value = getattr(args, name, None)
        if value is not None and value < 1:
            raise HbvprError(f"--{name} must be >= 1, got {value}")
    return SearchParams(ef=args.ef, nprobe=args.nprobe, rerank=args.rerank, candidates=args.candidates)


def backend_name(args) -> str | None:
    """Return the backend the map itself searches with: ``--backend``, or None for milvus (the view searches)."""
    backend = getattr(args, "backend", None)
    return None if backend == "milvus" else backend


def searched_map(m, args, growing: bool):
    """Return ``m``, or with ``--backend milvus`` a ``RemoteMapView`` of it over its collection (checked)."""
    if getattr(args, "backend", None) != "milvus":
        if getattr(args, "milvus_uri", None) or getattr(args, "collection", None):
            raise HbvprError("--milvus-uri and --collection are for --backend milvus")
        return m
    from ..maps.backends.remote_view import RemoteMapView

    return RemoteMapView(m, milvus_backend_from_args(args, m.code_bytes * 8, m.identity), growing=growing)
