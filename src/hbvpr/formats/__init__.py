"""Model file formats: LCE ``.tflite`` (read/write), the own ``.hbvpr`` format, and the model loader.

``load_model(source)`` (``formats/loader.py``) resolves a path or name through ``hbvpr.catalog`` and
returns an engine model. Never imports torch (the torch bridge is ``hbvpr.models.torch_bridge``).
"""

from .loader import load_model, read_model_graph

__all__ = ["load_model", "read_model_graph"]
