"""Small helpers shared by every layer: usable CPU count, number formatting, L2 row normalisation.

numpy only; each piece exists once here (the engine, ``vpr``, ``bench``, the CLI and the CNN references
all call these).
"""

from __future__ import annotations

import math
import os

import numpy as np

from .errors import HbvprError

__all__ = ["fmt", "l2_normalize_rows", "usable_cpus"]


def usable_cpus() -> int:
    """Return the number of CPUs this process may run on (its sched affinity, else ``os.cpu_count()``), >= 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


def fmt(value, spec: str, missing: str = "n/a") -> str:
    """Return ``format(value, spec)``, or ``missing`` for None and NaN (tables print gaps as ``missing``)."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return missing
    return format(value, spec)


def l2_normalize_rows(x: np.ndarray, *, out: np.ndarray | None = None) -> np.ndarray:
    """Return float32 [N, D] rows divided by their L2 norm (zero rows stay zero); ``out`` may be ``x``.

    ``d = f32(f64(x) / sqrt(sum(f64(x)^2)))``, one row at a time: the float64 temporaries of a whole batch
    (~8 MB for 32 engine descriptors) would be fresh memory maps on every call, and on a VM their page
    faults cost more than the arithmetic.
    """
    x = np.asarray(x, dtype=np.float32)
    if x.ndim != 2:
        raise HbvprError(f"descriptors must be 2-D [N, D], got shape {x.shape}")
    if out is None:
        out = np.empty_like(x)
    tmp = np.empty(x.shape[1], np.float64)
    for row, dst in zip(x, out):
        np.multiply(row, row, out=tmp, dtype=np.float64)
        norm = np.sqrt(np.sum(tmp))
        np.divide(row, norm if norm > 0 else 1.0, out=tmp, dtype=np.float64)
        dst[...] = tmp
    return out
