"""Read a model file into an engine graph, and load an engine model by path or name (``hbvpr.load_model``).

This sits above the engine: the engine compiles ``EngineGraph`` records and reads no files; the format
readers here turn ``.tflite`` / ``.hbvpr`` files into those records. Names resolve through
``hbvpr.catalog.resolve_model_file`` (its one documented search order).

>>> model = load_model("HB12-FN", threads=1)          # $HBVPR_MODELS/lce/HB12-FN.tflite
>>> d = model.describe(["a.jpg", rgb_uint8])           # float32 [N, 9216], L2-normalized
"""

from __future__ import annotations

import os
from pathlib import Path

from ..catalog import resolve_model_file
from ..engine.model import EngineModel
from ..errors import HbvprError
from ..fileio import sha256_file
from ..ir import EngineGraph

__all__ = ["load_model", "read_model_graph"]


def read_model_graph(path: str | os.PathLike) -> EngineGraph:
    """Read a ``.tflite`` or ``.hbvpr`` file into an ``EngineGraph`` (chosen by the file's suffix).

    ``graph.metadata["sha256"]`` is the sha256 of the file read (a ``.hbvpr`` exported from a ``.tflite``
    stores the source's hash; it is replaced, so a re-exported model never shares a cache key).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".hbvpr":
        from .hbvpr_file import read_hbvpr

        graph = read_hbvpr(path)
        graph.metadata["sha256"] = sha256_file(path)
        return graph
    if suffix == ".tflite":
        from .tflite_read import read_tflite

        return read_tflite(path)
    raise HbvprError(f"unsupported model file type {path.suffix!r} ({path}); expected a .tflite or .hbvpr file")


def load_model(source, threads: int = 1, fuse_stages: bool = False, use_amx: bool | None = None,
               kernels=None) -> EngineModel:
    """Load an engine model from a ``.tflite`` path, a ``.hbvpr`` path, a model name or an ``EngineGraph``.

    ``fuse_stages``, ``use_amx``, ``kernels``: see ``EngineModel`` (with fused stages per-stage times are no longer
    separable; AMX tiles are used by default where available). A ``.tflite`` model is named after its
    file's stem, a ``.hbvpr`` model after the name stored in it.
    """
    if isinstance(source, EngineGraph):
        return EngineModel(source, threads=threads, fuse_stages=fuse_stages, use_amx=use_amx, kernels=kernels)
    if not isinstance(source, (str, os.PathLike)):
        raise HbvprError(f"load_model expects a path or a model name, got {type(source).__name__}")
    path = resolve_model_file(source)
    graph = read_model_graph(path)
    name = path.stem if path.suffix.lower() == ".tflite" else (graph.name or path.stem)
    return EngineModel(graph, threads=threads, name=name, fuse_stages=fuse_stages, use_amx=use_amx,
                       kernels=kernels)
