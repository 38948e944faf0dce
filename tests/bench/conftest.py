"""Bench fixtures: point HBVPR_MODELS / HBVPR_DATA at ../shared and HBVPR_CACHE at a temporary folder."""

import pytest


@pytest.fixture(scope="module")
def shared_env(models_dir, data_dir, tmp_path_factory):
    """Set the HBVPR_* variables for the library code under test (restored afterwards)."""
    mp = pytest.MonkeyPatch()
    mp.setenv("HBVPR_MODELS", str(models_dir))
    mp.setenv("HBVPR_DATA", str(data_dir))
    mp.setenv("HBVPR_CACHE", str(tmp_path_factory.mktemp("hbvpr-cache")))
    yield
    mp.undo()
