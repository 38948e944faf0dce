"""``EngineModel`` and ``load_model``: run a bit-packed BNN (LCE .tflite, .hbvpr file or registered name).

>>> model = load_model("HB12-FN", threads=1)          # $HBVPR_MODELS/lce/HB12-FN.tflite
>>> y = model.forward(x)                               # float32 [N, 227, 227, 3] -> [N, 6, 6, 256]
>>> d = model.describe(["a.jpg", rgb_uint8])           # float32 [N, 9216], L2-normalized
>>> model.layer_times()                                # per-step times of the last call
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np

from ..errors import HbvprError
from ..paths import models_dir
from .graph import EngineGraph

# plans (buffers) kept per model: one per worker thread, a few spare. Images always run one at a time
# per plan, so that every intermediate tensor stays in the CPU caches (a whole batch of 64 at once
# would stream ~100 MB through DRAM per layer).
_MAX_PLANS = 8


def _max_threads() -> int:
    import numba

    return int(numba.config.NUMBA_NUM_THREADS)


class EngineModel:
    """A compiled engine graph: ``forward``, ``describe``, ``layer_times``; ``threads`` numba threads per call."""

    kind = "BNN"

    def __init__(self, graph: EngineGraph, threads: int = 1, name: str | None = None):
        self.shapes = graph.validate()
        self.graph = graph
        self.name = name or graph.name
        self.threads = threads
        self.input_shape = tuple(int(v) for v in graph.input_shape)
        self.output_shape = tuple(int(v) for v in self.shapes[-1])
        self._plans: OrderedDict = OrderedDict()
        self._last = None
        self._lock = threading.Lock()  # plans own their buffers: one forward at a time per model
        self._plans_lock = threading.Lock()
        self._pool = None
        self._pool_size = 0

    # ---- configuration ---------------------------------------------------------------------
    @property
    def threads(self) -> int:
        """Number of numba threads used by each call (1 .. NUMBA_NUM_THREADS)."""
        return self._threads

    @threads.setter
    def threads(self, value: int) -> None:
        limit = _max_threads()
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 1 <= value <= limit:
            raise HbvprError(f"threads must be an integer in 1..{limit} (NUMBA_NUM_THREADS), got {value!r}")
        self._threads = int(value)

    @property
    def descriptor_dim(self) -> int:
        """Length of the flattened descriptor (6*6*256 = 9216 for the paper's networks)."""
        return int(np.prod(self.output_shape))

    def cache_key(self) -> dict:
        """Return a JSON-able key: method name, weights hash and preprocessing."""
        return {"method": self.name, "backend": "hbvpr-engine",
                "weights_sha256": self.graph.metadata.get("sha256"),
                "preprocess": f"cv2.INTER_LINEAR {self.input_shape[0]}x{self.input_shape[1]} RGB /255"}

    # ---- running -----------------------------------------------------------------------------
    def _plan(self, batch: int, worker=None):
        """Return the (cached) plan for ``batch`` images; each worker thread gets its own buffers."""
        from .runner import Plan

        key = (batch, worker)
        with self._plans_lock:
            plan = self._plans.get(key)
            if plan is None:
                plan = Plan(self.graph, batch)
                self._plans[key] = plan
                while len(self._plans) > _MAX_PLANS:
                    self._plans.popitem(last=False)
            else:
                self._plans.move_to_end(key)
        return plan

    def _check_input(self, x) -> np.ndarray:
        if not isinstance(x, np.ndarray):
            raise HbvprError(f"{self.name}: forward expects a numpy array, got {type(x).__name__}")
        if x.dtype != np.float32:
            raise HbvprError(f"{self.name}: forward expects float32 input in [0, 1], got dtype {x.dtype} "
                             "(use .astype(np.float32) / 255 for uint8 images, or describe())")
        if x.ndim == 3:
            x = x[None]
        if x.ndim != 4 or tuple(x.shape[1:]) != self.input_shape or x.shape[0] < 1:
            raise HbvprError(f"{self.name}: forward expects float32 [N, {', '.join(map(str, self.input_shape))}] "
                             f"(NHWC), got shape {list(x.shape)}")
        return np.ascontiguousarray(x)

    def forward(self, x: np.ndarray) -> np.ndarray:
        """Run the network: float32 NHWC [N, 227, 227, 3] in [0, 1] -> float32 [N, 6, 6, 256] (pool5).

        Any N. With ``threads`` > 1 and N >= threads, the batch is split image-wise over worker threads
        (each runs the kernels single-threaded on its own buffers: no synchronization between layers);
        otherwise one image at a time with each kernel's rows split over the threads. Results are
        identical either way (every output is computed by the same code in the same order).
        """
        x = self._check_input(x)
        n = x.shape[0]
        out = np.empty((n, *self.output_shape), np.float32)
        with self._lock:
            if self._threads > 1 and n >= self._threads:
                parts = np.array_split(np.arange(n), self._threads)
                pool = self._worker_pool()
                futures = [pool.submit(self._run_images, x, out, idx[0], idx[-1] + 1, k)
                           for k, idx in enumerate(parts)]
                results = [f.result() for f in futures]
                steps = results[0][0]
                times = [sum(r[1][k] for r in results) / len(results) for k in range(len(steps))]
            else:
                steps, times = self._run_images(x, out, 0, n, None, self._threads)
            self._last = (steps, times)
        return out

    def _run_images(self, x, out, start: int, stop: int, worker, threads: int = 1):
        """Run images start..stop one at a time with ``threads`` numba threads; return (steps, ms per step)."""
        import numba

        previous = numba.get_num_threads()
        numba.set_num_threads(threads)  # thread-local in numba
        try:
            plan = self._plan(1, worker)
            times = [0.0] * len(plan.steps)
            for i in range(start, stop):
                out[i] = plan.run(x[i:i + 1])[0]
                times = [a + b for a, b in zip(times, plan.times_ms)]
        finally:
            numba.set_num_threads(previous)
        return plan.steps, times

    def _worker_pool(self):
        from concurrent.futures import ThreadPoolExecutor

        if self._pool is None or self._pool_size != self._threads:
            if self._pool is not None:
                self._pool.shutdown(wait=True)
            self._pool = ThreadPoolExecutor(max_workers=self._threads, thread_name_prefix="hbvpr-engine")
            self._pool_size = self._threads
        return self._pool

    def forward_intermediates(self, x: np.ndarray) -> list:
        """Run op by op with the unfused kernels; return every op's output (for checks against LCE)."""
        import numba

        from .ops import run_op

        x = self._check_input(x)
        previous = numba.get_num_threads()
        numba.set_num_threads(self._threads)
        try:
            outs = []
            for op in self.graph.ops:
                x = run_op(op, x)
                outs.append(x)
        finally:
            numba.set_num_threads(previous)
        return outs

    def prepare(self, image) -> np.ndarray:
        """Turn an image path or uint8 RGB array [H, W, 3] into the model input float32 [227, 227, 3]."""
        from .preprocess import load_image_rgb, prepare_image

        if isinstance(image, (str, os.PathLike)):
            image = load_image_rgb(image)
        return prepare_image(image, self.input_shape[:2])

    def describe(self, images) -> np.ndarray:
        """Compute L2-normalized descriptors float32 [N, 9216] for images.

        ``images``: a list of paths / uint8 RGB arrays of any size, one uint8 image [H, W, 3], a uint8
        batch [N, H, W, 3], or an already prepared float32 batch [N, 227, 227, 3] (``prepare`` outputs).
        d = flatten(forward(x)) / ||flatten(forward(x))||_2 (a zero vector stays zero).
        """
        if isinstance(images, np.ndarray) and images.dtype == np.float32:
            batch = images
        else:
            if isinstance(images, np.ndarray) and images.dtype == np.uint8 and images.ndim == 3:
                images = [images]
            if isinstance(images, (str, os.PathLike)):
                images = [images]
            try:
                items = list(images)
            except TypeError:
                raise HbvprError(f"{self.name}: describe expects image paths or uint8 RGB arrays, "
                                 f"got {type(images).__name__}") from None
            if not items:
                raise HbvprError(f"{self.name}: describe got no images")
            batch = np.stack([self.prepare(img) for img in items])
        out = self.forward(batch).reshape(batch.shape[0], -1)
        norms = np.sqrt(np.sum(out.astype(np.float64) ** 2, axis=1, keepdims=True))
        return (out / np.where(norms > 0, norms, 1.0)).astype(np.float32)

    # ---- timing -------------------------------------------------------------------------------
    def layer_times(self) -> list:
        """Per-step times of the last ``forward`` (whole batch): [{name, kind, stage ("first"/"rest"), ms}].

        ``ms`` sums the step over the batch's images; when the batch ran image-parallel on worker
        threads it is divided by the number of workers (so the steps add up to about the wall time).

        A step is one kernel call; fused ops appear as one step named ``"conv2+pool2+bn3_mul+..."``
        (kind likewise joined by '+'). Fusion never crosses the first/rest stage boundary.
        """
        if self._last is None:
            return []
        steps, times = self._last
        return [{"name": s.name, "kind": s.kind, "stage": s.stage, "ms": float(t)} for s, t in zip(steps, times)]

    @property
    def first_stage_ms(self) -> float:
        """Time of the first-stage steps in the last ``forward`` (ms)."""
        return float(sum(t["ms"] for t in self.layer_times() if t["stage"] == "first"))

    def __repr__(self) -> str:
        return f"EngineModel({self.name!r}, ops={len(self.graph.ops)}, threads={self._threads})"


def resolve_model_path(source) -> Path:
    """Return the model file for a path or a registered name (``$HBVPR_MODELS/lce/<name>.tflite``, ...)."""
    path = Path(source).expanduser()
    if path.suffix.lower() in (".tflite", ".hbvpr") or os.sep in str(source) or path.exists():
        if not path.is_file():
            raise HbvprError(f"model file not found: {path}")
        return path
    root = models_dir()
    candidates = [root / "lce" / f"{source}.tflite", root / f"{source}.tflite",
                  root / f"{source}.hbvpr", root / "hbvpr" / f"{source}.hbvpr"]
    for cand in candidates:
        if cand.is_file():
            return cand
    raise HbvprError(f"unknown model {source!r}: looked for " + ", ".join(str(c) for c in candidates)
                     + " (set HBVPR_MODELS to the directory holding the models)")


def load_model(source, threads: int = 1) -> EngineModel:
    """Load an engine model from a ``.tflite`` path, a ``.hbvpr`` path or a registered name like ``"HB12-FN"``."""
    if isinstance(source, EngineGraph):
        return EngineModel(source, threads=threads)
    if not isinstance(source, (str, os.PathLike)):
        raise HbvprError(f"load_model expects a path or a model name, got {type(source).__name__}")
    path = resolve_model_path(source)
    if path.suffix.lower() == ".hbvpr":
        from ..formats.hbvpr_file import read_hbvpr

        graph = read_hbvpr(path)
    elif path.suffix.lower() == ".tflite":
        from ..formats.tflite_read import read_tflite

        graph = read_tflite(path)
    else:
        raise HbvprError(f"unsupported model file type {path.suffix!r} ({path}); expected .tflite or .hbvpr")
    name = path.stem if path.suffix.lower() == ".tflite" else (graph.name or path.stem)
    return EngineModel(graph, threads=threads, name=name)
