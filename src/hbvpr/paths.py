"""Where hbvpr looks for models, datasets and caches (environment variables with defaults).

- ``HBVPR_MODELS``: pretrained models, default ``~/.cache/hbvpr/models``. Model names such as
  ``HB12-FN`` resolve to files below it in the search order of ``hbvpr.catalog.resolve_model_file``
  (first ``$HBVPR_MODELS/lce/HB12-FN.tflite``).
- ``HBVPR_DATA``: datasets, default ``~/.cache/hbvpr/data``.
- ``HBVPR_CACHE``: descriptor cache, default ``~/.cache/hbvpr/cache``.
"""

from __future__ import annotations

import os
from pathlib import Path

_DEFAULT_ROOT = Path.home() / ".cache" / "hbvpr"


def _env_dir(var: str, default: Path) -> Path:
    value = os.environ.get(var)
    return Path(value).expanduser() if value else default


def models_dir() -> Path:
    """Return the directory holding pretrained models (``$HBVPR_MODELS``)."""
    return _env_dir("HBVPR_MODELS", _DEFAULT_ROOT / "models")


def data_dir() -> Path:
    """Return the dataset root (``$HBVPR_DATA``)."""
    return _env_dir("HBVPR_DATA", _DEFAULT_ROOT / "data")


def cache_dir() -> Path:
    """Return the descriptor cache directory (``$HBVPR_CACHE``)."""
    return _env_dir("HBVPR_CACHE", _DEFAULT_ROOT / "cache")
