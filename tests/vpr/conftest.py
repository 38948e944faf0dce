"""Fixtures for the vpr tests: small real describers (no model files), image folders, fresh caches."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from hbvpr.vpr.describers import BaseDescriber


class TinyDescriber(BaseDescriber):
    """A real, cheap describer: grayscale thumbnail 16x8, zero-mean, L2-normalized (128-D)."""

    kind = "trainless"

    def __init__(self, name: str = "tiny"):
        self.name = name
        self.describe_calls = 0
        self.described_images = 0

    def cache_key(self) -> dict:
        return {"method": self.name, "thumb": [16, 8]}

    def prepare(self, image_rgb: np.ndarray) -> np.ndarray:
        gray = cv2.cvtColor(image_rgb, cv2.COLOR_RGB2GRAY)
        return cv2.resize(gray, (16, 8), interpolation=cv2.INTER_AREA).astype(np.float32)

    def describe(self, batch: np.ndarray) -> np.ndarray:
        self.describe_calls += 1
        self.described_images += len(batch)
        x = batch.reshape(len(batch), -1)
        x = x - x.mean(axis=1, keepdims=True)
        n = np.linalg.norm(x, axis=1, keepdims=True)
        return (x / np.where(n > 0, n, 1)).astype(np.float32)


class PairwiseDescriber(TinyDescriber):
    """TinyDescriber with its own ``similarity`` (negative L1 distance), like CoHOG's matcher."""

    hooks = frozenset({"similarity"})

    def similarity(self, query: np.ndarray, ref: np.ndarray) -> np.ndarray:
        return -np.abs(query[:, None, :] - ref[None, :, :]).sum(axis=2)


@pytest.fixture
def tiny():
    return TinyDescriber()


@pytest.fixture
def pairwise():
    return PairwiseDescriber("pairwise")


@pytest.fixture
def cache_env(tmp_path, monkeypatch):
    """Point HBVPR_CACHE at an empty folder; return it."""
    root = tmp_path / "cache"
    monkeypatch.setenv("HBVPR_CACHE", str(root))
    return root


@pytest.fixture
def small_folders(tmp_path, data_dir):
    """Copy 12 summer + 6 winter nordland_sample frames (downscaled to 64x36 PNG) into ref/ and query/."""
    src = data_dir / "nordland_sample"
    ref, query = tmp_path / "ref", tmp_path / "query"
    ref.mkdir()
    query.mkdir()
    refs = sorted((src / "summer").iterdir())[:12]
    for p in refs:
        img = cv2.resize(cv2.imread(str(p)), (64, 36), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(ref / (p.stem + ".png")), img)
    for p in refs[::2]:
        img = cv2.resize(cv2.imread(str(src / "winter" / p.name)) if (src / "winter" / p.name).exists()
                         else cv2.imread(str(p)), (64, 36), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(query / (p.stem + ".png")), img)
    return ref, query


def copy_tree(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst
