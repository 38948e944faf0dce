"""VPR evaluation: datasets + ground truth, descriptor extraction and cache, matching, VPR-Bench metrics.

No torch and no engine at import time: methods are created lazily by :mod:`hbvpr.vpr.describers`.
Entry point: :func:`hbvpr.vpr.evaluate.evaluate` (also ``hbvpr.evaluate``).
"""

from __future__ import annotations

from importlib import import_module

_LAZY = {
    "evaluate": "hbvpr.vpr.evaluate",
    "compute_metrics": "hbvpr.vpr.metrics",
    "load_dataset": "hbvpr.vpr.datasets",
    "get_describer": "hbvpr.vpr.describers",
    "list_methods": "hbvpr.vpr.describers",
}

__all__ = list(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'hbvpr.vpr' has no attribute {name!r}")
