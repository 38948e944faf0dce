"""The ``describe`` backend: a baseline describer's ``describe()`` on prepared real images; CoHOG's matcher."""

from __future__ import annotations

import time

import numpy as np

from ...paths import data_dir
from ...vpr.describers.registry import baselines
from .base import RANDOM_WEIGHTS, SEED, Runner

__all__ = ["BASELINES", "DescriberRunner", "benchmark_images", "set_library_threads"]

BASELINES = baselines()  # every registered method that is not a BNN (derived from METHODS at import)


def benchmark_images(count: int) -> tuple[list[np.ndarray], str]:
    """Return ``count`` uint8 RGB images for baseline describers and a note saying where they came from.

    The first images of ``$HBVPR_DATA/nordland_sample/summer`` (cycled when fewer), or seeded noise
    images 640x360 when that folder is absent.
    """
    from ...vpr.images import list_images, read_rgb

    folder = data_dir() / "nordland_sample" / "summer"
    if folder.is_dir():
        paths = list_images(folder)[: max(1, min(count, 32))]
        if paths:
            images = [read_rgb(p) for p in paths]
            return [images[i % len(images)] for i in range(count)], f"images from {folder}"
    rng = np.random.default_rng(SEED)
    images = [rng.integers(0, 256, (360, 640, 3), dtype=np.uint8) for _ in range(min(count, 8))]
    return [images[i % len(images)] for i in range(count)], (
        f"{folder} not found: seeded uniform-noise 640x360 images (timings of content-dependent "
        "methods such as CoHOG are then not representative)"
    )


def set_library_threads(threads: int) -> None:
    """Set the thread count of OpenCV, torch (if imported) and numba (if imported, within its limit)."""
    import sys

    import cv2

    cv2.setNumThreads(threads)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(threads)
    if "numba" in sys.modules:
        numba = sys.modules["numba"]
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))


class DescriberRunner(Runner):
    """A baseline describer's ``describe()`` on prepared inputs; optional matcher timing."""

    backend = "describe"

    @property
    def runtime(self) -> str:
        """Each baseline is timed on its own (OpenCV, numba or torch underneath)."""
        return f"describe:{self.model}"

    def __init__(self, source: str, map_size: int, max_batch: int):
        super().__init__(source)
        from ...vpr.describers import base, get_describer

        self.describer = get_describer(source, run_wide=True, allow_random_weights=True)
        self.type = self.describer.kind
        self.weights = RANDOM_WEIGHTS if self.type == "CNN" else "none (trainless)"
        images, note = benchmark_images(max(max_batch, 1))
        self.notes.append(f"{self.model}: describe() timed on prepare()d {note}; decoding and resizing untimed")
        self._prepared = [self.describer.prepare(img) for img in images]
        self.map_size = int(map_size)
        self._matcher = base.own_similarity(self.describer)  # its own matcher (CoHOG, SeqSLAM) or None
        self.has_matcher = self._matcher is not None
        self._threads = 1

    def prepare(self, threads, batch):
        set_library_threads(threads)
        self._threads = threads
        stacked = np.stack(self._prepared[:batch])
        describer = self.describer
        return lambda: describer.describe(stacked)

    def extra_fields(self, threads, batch):
        if not self.has_matcher or batch != 1:
            return {}
        set_library_threads(threads)
        descs = self.describer.describe(np.stack(self._prepared[: min(len(self._prepared), 8)]))
        ref = np.concatenate([descs] * (-(-self.map_size // len(descs))))[: self.map_size]
        query = descs[:1]
        self._matcher(query, ref[: min(2, len(ref))])  # warm-up (compilation)
        samples = []
        for _ in range(5):
            t0 = time.perf_counter_ns()
            self._matcher(query, ref)
            samples.append((time.perf_counter_ns() - t0) / 1e6)
        per_query = float(np.median(samples))
        return {"map_size": self.map_size, "match_ms_per_query": per_query,
                "match_ms_per_pair": per_query / self.map_size}
