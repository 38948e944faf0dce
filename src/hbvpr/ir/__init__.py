"""The engine graph IR: ``Op`` records on a single tensor chain, ``EngineGraph``, validation, to/from spec.

Plain data (numpy arrays and JSON-able params), shared by the engine (which compiles it) and the format
readers/writers (which produce and consume it); it imports neither. See ``ir/graph.py`` for the op kinds.
"""

from .graph import ACTIVATIONS, OP_KINDS, PADDINGS, STAGES, EngineGraph, Op, conv_output_size

__all__ = ["ACTIVATIONS", "OP_KINDS", "PADDINGS", "STAGES", "EngineGraph", "Op", "conv_output_size"]
