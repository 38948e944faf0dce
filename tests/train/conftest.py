"""Fixtures for the training tests: a generated 4-class dataset and one real 2-epoch HB1-FN run (CLI)."""

from __future__ import annotations

import pytest

from hbvpr.cli import main

from .synthetic import make_dataset

TRAIN_ARGS = ["--model", "HB1-FN", "--epochs", "2", "--batch-size", "24", "--num-workers", "0",
              "--no-progress", "--seed", "3"]


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory):
    """4 classes x (48 train + 12 val) generated images in train/<class>/ and val/<class>/."""
    return make_dataset(tmp_path_factory.mktemp("places") / "ds", n_classes=4, n_train=48, n_val=12)


@pytest.fixture(scope="session")
def trained_run(synthetic_dataset, tmp_path_factory):
    """Output folder of `hbvpr train` for 2 epochs (keeping epoch_001.pt and epoch_002.pt)."""
    out = tmp_path_factory.mktemp("run") / "a"
    rc = main(["train", "--data", str(synthetic_dataset), "--out", str(out), "--keep-every", "1", *TRAIN_ARGS])
    assert rc == 0
    return out
