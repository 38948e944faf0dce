"""Command-line options of the Milvus backend (``--milvus-uri``, ``--collection``, ``--milvus-index``, ``--nlist``).

Shared by ``map publish`` and the commands that search with ``--backend milvus`` (``map query``,
``map calibrate``, ``loop``). The token is never an option: it comes from ``HBVPR_MILVUS_TOKEN``.
"""

from __future__ import annotations

from ..errors import HbvprError


def add_milvus_arguments(p, publishing: bool = False) -> None:
    """Add the Milvus options to parser ``p`` (``publishing``: the collection name defaults to the map's)."""
    g = p.add_argument_group("Milvus (token from the environment variable HBVPR_MILVUS_TOKEN)")
    g.add_argument("--milvus-uri", metavar="URI", required=publishing,
                   help="Milvus standalone or cluster, e.g. http://localhost:19530 (no credentials in it)")
    g.add_argument("--collection", metavar="NAME",
                   help="the map's collection" + (" (default: the map file's stem)" if publishing else ""))
    if publishing:
        defaults = _publish_defaults()
        g.add_argument("--milvus-index", choices=list(defaults["index_types"]),
                       help=f"flat = BIN_FLAT, exact; ivf = BIN_IVF_FLAT with --nlist lists (default: "
                            f"{defaults['index']})")
        g.add_argument("--nlist", type=int, metavar="N", help=f"BIN_IVF_FLAT lists (default: {defaults['nlist']})")
        g.add_argument("--replace", action="store_true", help="overwrite an existing collection of that name")


def _publish_defaults() -> dict:
    """Return the index kinds and the ``index``/``nlist`` defaults of ``MilvusBackend`` (its signature: one place)."""
    import inspect

    from ..maps.backends.milvus import INDEX_TYPES, MilvusBackend

    params = inspect.signature(MilvusBackend).parameters
    return {"index_types": INDEX_TYPES, "index": params["index"].default, "nlist": params["nlist"].default}


def milvus_backend_from_args(args, n_bits: int, identity: dict | None = None, map_path=None):
    """Return a ``MilvusBackend`` for the parsed options (checked against ``identity`` when searching)."""
    from ..maps.backends.milvus import MilvusBackend, collection_for

    if not getattr(args, "milvus_uri", None):
        raise HbvprError("--backend milvus needs --milvus-uri URI and --collection NAME")
    collection = args.collection or (collection_for(map_path) if map_path is not None else None)
    if collection is None:
        raise HbvprError("--backend milvus needs --collection NAME (the name given to hbvpr map publish)")
    given = {name: value for name, value in (("index", getattr(args, "milvus_index", None)),
                                             ("nlist", getattr(args, "nlist", None))) if value is not None}
    if "nlist" in given and given.get("index") != "ivf":
        raise HbvprError("--nlist is for --milvus-index ivf")
    return MilvusBackend(n_bits, uri=args.milvus_uri, collection=collection, identity=identity, **given)
