"""Shared fixtures: paths to ../shared (models, data, golden) via HBVPR_* variables.

When the reference material is missing, tests that need it are skipped -- except under CI
(``CI=true``), where a missing ../shared is a failure, so a misconfigured run cannot pass by skipping.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

_SHARED = Path(__file__).resolve().parents[1].parent / "shared"


def _dir(var: str, sub: str) -> Path:
    value = os.environ.get(var)
    return Path(value) if value else _SHARED / sub


def _require(path: Path) -> Path:
    if not path.exists():
        if os.environ.get("CI"):
            pytest.fail(f"reference material missing under CI: {path}")
        pytest.skip(f"reference material not found: {path}")
    return path


@pytest.fixture(scope="session")
def models_dir() -> Path:
    """``$HBVPR_MODELS`` (holds ``lce/*.tflite``)."""
    return _require(_dir("HBVPR_MODELS", "models"))


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """``$HBVPR_DATA`` (nordland_sample, nordland_64x32, vprbench_corridor_scores)."""
    return _require(_dir("HBVPR_DATA", "data"))


@pytest.fixture(scope="session")
def golden_dir() -> Path:
    """``$HBVPR_GOLDEN`` (lce_outputs.npz, lce_intermediates_*.npz)."""
    return _require(_dir("HBVPR_GOLDEN", "golden"))


@pytest.fixture(scope="session")
def hostile_dir() -> Path:
    """``$HBVPR_HOSTILE`` (default ../shared/hostile: small files that once broke a promise; see its README)."""
    return _require(_dir("HBVPR_HOSTILE", "hostile"))


@pytest.fixture(scope="session")
def lce_model_path(models_dir):
    """Return a function name -> path of the authors' .tflite file."""

    def path(name: str) -> Path:
        return _require(models_dir / "lce" / f"{name}.tflite")

    return path
