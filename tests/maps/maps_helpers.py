"""Helpers for the map tests: synthetic code maps (no engine needed) and running the CLI."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np

from hbvpr.maps.map import Map

IDENTITY = {"model": "synthetic", "weights_sha256": "0" * 64, "preprocess": "none", "descriptor": "random bits",
            "name": "synthetic"}


def synthetic_map(n: int, n_bits: int = 9216, seed: int = 0, meta: bool = True) -> Map:
    """Return a Map of n random codes (no model needed) with path metadata ``place_<i>.png``."""
    rng = np.random.default_rng(seed)
    m = Map(dict(IDENTITY), n_bits)
    codes = rng.integers(0, 256, (n, m.code_bytes), dtype=np.uint8)
    m.add_codes(codes, meta=[{"path": f"place_{i}.png", "x": float(i)} for i in range(n)] if meta else None)
    return m


def run_cli(*args, check: bool = True, cwd=None) -> subprocess.CompletedProcess:
    """Run ``python -m hbvpr.cli ARGS`` in a subprocess; return the completed process."""
    proc = subprocess.run([sys.executable, "-m", "hbvpr.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env=dict(os.environ), timeout=900)
    if check and proc.returncode != 0:
        raise AssertionError(f"hbvpr {' '.join(map(str, args))} failed ({proc.returncode}):\n{proc.stderr}")
    return proc


