"""The engine describer (kind "BNN"): a bit-packed engine model's L2-normalised flattened pool5.

BNNs (``HB1-FN`` ... ``HB48-FN``, ``FloppyNet`` from ``hbvpr.catalog``, or a path to a ``.tflite``/``.hbvpr``
file) run on the bit-packed engine (``hbvpr.formats.load_model``); the file is found by
``catalog.resolve_model_file`` and its sha256 goes into the cache key; descriptor = L2-normalized flattened ``pool5``
[6, 6, 256] = 9216-D; input ``hbvpr.engine.preprocess.prepare_image`` (RGB, cv2 INTER_LINEAR to
227x227, / 255). The engine is imported on first use, so ``import hbvpr.vpr`` does not load numba.
"""

from __future__ import annotations

import os
import threading
from importlib import import_module
from pathlib import Path

import numpy as np

from ...catalog import PREPROCESS, resolve_model_file
from ...errors import HbvprError
from ...fileio import sha256_file
from .base import BaseDescriber

# uint8 pixel value v -> f32(v) / f32(255), the engine's input scaling (prepare_image), as a cv2.LUT table
_DIVIDE_BY_255 = (np.arange(256, dtype=np.float32) / np.float32(255.0)).reshape(1, 256)


class EngineDescriber(BaseDescriber):
    """Adapter: engine model -> Describer (kind "BNN"); descriptor = L2-normalized flattened pool5.

    Besides the Describer protocol it declares the hooks ``prepare_into`` (prepare straight into a batch
    buffer), ``replicas(n)`` (n describers sharing the weights, each running the engine on one thread, for
    n concurrent extraction workers) and ``warm_up`` (one untimed forward, so the compiled kernels are loaded before they are timed).

    The engine (numba, ~1 s to import and load its compiled kernels) is loaded on first use of
    ``model``, so a run whose descriptors all come from the cache can match them while ``warm_up``
    loads it in the background. ``model``: an already loaded engine model, or None to load ``source``.
    """

    kind = "BNN"
    hooks = frozenset({"prepare_into", "replicas", "warm_up"})

    def __init__(self, name: str, model=None, model_file: Path | None = None, weights_sha256: str | None = None,
                 *, source: str | None = None, threads: int = 1):
        self.name = name
        self._model = model
        self._source = source
        self._threads = threads
        self._lock = threading.Lock()
        if model is None and (source is None or model_file is None):
            raise HbvprError(f"method {name}: no engine model and no model file to load it from")
        if weights_sha256 is None and model_file is not None:
            weights_sha256 = sha256_file(model_file)
        self._weights_sha256 = weights_sha256
        # the engine's model name without loading it: a .tflite file's stem (as load_model names it)
        self._model_name = model.name if model is not None else (
            model_file.stem if model_file.suffix.lower() == ".tflite" else None)
        self._replicas: list[EngineDescriber] = []

    @property
    def model(self):
        """The engine model (``hbvpr.engine.EngineModel``), loaded on first access (thread-safe)."""
        if self._model is None:
            with self._lock:
                if self._model is None:
                    self._model = import_module("hbvpr.formats.loader").load_model(self._source, threads=self._threads)
        return self._model

    @property
    def input_shape(self) -> tuple[int, ...]:
        """The shape of one ``prepare`` output: the engine model's input, (227, 227, 3) for the paper's nets."""
        return tuple(self.model.input_shape)

    @property
    def descriptor_dim(self) -> int:
        """D: the flattened pool5 size (6 * 6 * 256 = 9216 for the paper's nets)."""
        return int(np.prod(self.model.output_shape))

    def cache_key(self) -> dict:
        """Return the method, weights hash and preprocessing parameters."""
        model_name = self._model_name or getattr(self.model, "name", self.name)
        return {"method": self.name, "kind": "BNN", "weights_sha256": self._weights_sha256,
                "model": model_name,
                "preprocess": PREPROCESS, "descriptor": "pool5 flatten l2"}

    def prepare(self, image_rgb: np.ndarray) -> np.ndarray:
        """Return float32 [227, 227, 3] in [0, 1] from RGB uint8 [H, W, 3]."""
        from hbvpr.engine.preprocess import prepare_image

        return prepare_image(image_rgb, self.input_shape[:2])

    def prepare_into(self, image_rgb: np.ndarray, out: np.ndarray) -> None:
        """Write ``prepare(image_rgb)`` into ``out`` float32 [227, 227, 3] (same values, no temporaries).

        ``out = f32(cv2.resize(rgb, (227, 227), INTER_LINEAR)) / f32(255)``, the division done by
        ``cv2.LUT`` with the table ``f32(v) / f32(255)`` for v in 0..255 (the same float32 division, so
        identical for every pixel value); other inputs (gray, non-uint8) go through ``prepare``.
        """
        import cv2

        h, w = out.shape[:2]
        if (isinstance(image_rgb, np.ndarray) and image_rgb.dtype == np.uint8 and image_rgb.ndim == 3
                and image_rgb.shape[2] == 3 and out.dtype == np.float32 and out.shape == (h, w, 3)
                and out.flags.c_contiguous and self.input_shape == (h, w, 3)):
            resized = cv2.resize(np.ascontiguousarray(image_rgb), (w, h), interpolation=cv2.INTER_LINEAR)
            if cv2.LUT(resized, _DIVIDE_BY_255, dst=out) is out:
                return
        out[...] = self.prepare(image_rgb)

    def describe(self, batch: np.ndarray) -> np.ndarray:
        """Return float32 [N, 9216]: ``normalize(forward(batch).reshape(N, -1))`` (``EngineModel.describe``)."""
        return self.model.describe(np.ascontiguousarray(batch, dtype=np.float32))

    def warm_up(self) -> None:
        """Load the engine and run one untimed batch-1 forward on zeros (compiled kernels, batch-1 plan)."""
        model = self.model
        model.forward(np.zeros((1, *model.input_shape), np.float32))

    def replicas(self, n: int) -> list[EngineDescriber]:
        """Return ``n`` describers with this one's weights, each on its own 1-thread engine model.

        They give the same descriptors as ``describe`` (the engine's results do not depend on threads or
        chunking) and may run concurrently, one per thread (numba kernels release the GIL). Kept, so
        later calls reuse their compiled plans.
        """
        from hbvpr.engine.model import EngineModel

        while len(self._replicas) < n:
            model = EngineModel(self.model.graph, threads=1, name=self.model.name,
                                fuse_stages=getattr(self.model, "fuse_stages", False))
            self._replicas.append(EngineDescriber(self.name, model, None, self._weights_sha256))
        return self._replicas[:n]


def _engine_threads() -> int:
    """Return the default engine thread count (usable CPUs, at most NUMBA_NUM_THREADS) without importing numba."""
    from ..extract import default_threads

    limit = os.environ.get("NUMBA_NUM_THREADS", "")
    return min(default_threads(), int(limit)) if limit.isdigit() and int(limit) > 0 else default_threads()


def create(name: str, *, weights=None, threads: int | None = None) -> EngineDescriber:
    """Return the engine describer of a model: ``weights`` (a model file) or the model named ``name``.

    ``threads``: the engine's thread count (default: the usable CPUs, at most NUMBA_NUM_THREADS).
    """
    source = str(weights) if weights is not None else name
    threads = _engine_threads() if threads is None else int(threads)
    model_file = resolve_model_file(source)  # the file is hashed now (cache key) and loaded on first use
    return EngineDescriber(name, None, model_file, source=str(model_file), threads=threads)
