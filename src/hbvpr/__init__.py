"""hbvpr: visual place recognition with highly-efficient binary neural networks.

Implements Ferrarini, Milford, McDonald-Maier, Ehsan, "Highly-Efficient Binary Neural Networks
for Visual Place Recognition" (IROS 2022). Public API (imported lazily, so that
``import hbvpr`` pulls in neither torch nor numba):

- ``create_model(name)``   PyTorch network (training-time), e.g. ``"HB12-FN"``  [needs torch]
- ``list_models()``        registered network names
- ``load_model(source)``   bit-packed inference engine model (numpy + numba, no torch)
- ``evaluate(...)``        VPR evaluation with VPR-Bench metrics
- ``Map``                  persistent place map (``Map.create("HB12-FN")``, ``Map.open("x.hbmap")``)
- ``LoopCloser``           online loop-closure decisions against a Map (``step(frame) -> Event``)
"""

from __future__ import annotations

from importlib import import_module

from .errors import HbvprError

__version__ = "0.1.0"

_LAZY = {
    "create_model": "hbvpr.models.registry",
    "list_models": "hbvpr.models.registry",
    "load_model": "hbvpr.formats.loader",
    "evaluate": "hbvpr.vpr.evaluate",
    "Map": "hbvpr.maps.map",
    "LoopCloser": "hbvpr.maps.loop",
}

__all__ = ["HbvprError", "__version__", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'hbvpr' has no attribute {name!r}")
