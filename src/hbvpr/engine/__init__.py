"""Bit-packed binary inference engine (numpy + numba only, never torch; reads no model files).

``EngineModel(graph, threads=1)`` compiles an ``hbvpr.ir.EngineGraph`` (see ``engine/model.py``); the bit
contract is in ``engine/packing.py``. Files and model names are loaded by ``hbvpr.load_model``
(``hbvpr/formats/loader.py``).
"""

from .model import EngineModel

__all__ = ["EngineModel"]
