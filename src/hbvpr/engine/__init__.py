"""Bit-packed binary inference engine (numpy + numba only, never torch).

``load_model(source, threads=1)`` returns an ``EngineModel`` (see ``engine/model.py``); the graph
records are in ``engine/graph.py``, the bit contract in ``engine/packing.py``.
"""

from .graph import EngineGraph, Op
from .model import EngineModel, load_model

__all__ = ["EngineGraph", "EngineModel", "Op", "load_model"]
