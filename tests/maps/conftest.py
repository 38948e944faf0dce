"""Fixtures for the map tests: nordland_sample maps built once per session."""

from __future__ import annotations

from pathlib import Path

import pytest
from maps_helpers import run_cli

@pytest.fixture(scope="session")
def sample_dir(data_dir) -> Path:
    path = data_dir / "nordland_sample"
    if not path.is_dir():
        pytest.skip("nordland_sample not found")
    return path


@pytest.fixture(scope="session")
def summer_map(sample_dir, models_dir, tmp_path_factory) -> Path:
    """The nordland_sample summer map, built once with ``hbvpr map build``."""
    out = tmp_path_factory.mktemp("maps") / "summer.hbmap"
    run_cli("map", "build", sample_dir / "summer", "-o", out, "-q")
    return out


from milvus_fixture import milvus_server  # noqa: E402,F401 - the embedded Milvus server (session)
