"""``EngineModel``: run a bit-packed BNN given as an ``EngineGraph`` (files are read by ``hbvpr.formats``).

>>> model = EngineModel(graph, threads=1)              # or hbvpr.load_model("HB12-FN") (formats/loader.py)
>>> y = model.forward(x)                               # float32 [N, 227, 227, 3] -> [N, 6, 6, 256]
>>> d = model.describe(["a.jpg", rgb_uint8])           # float32 [N, 9216], L2-normalized
>>> model.layer_times()                                # per-step times of the last call
"""

from __future__ import annotations

import itertools
import os
import threading
import time
from collections import OrderedDict

import numpy as np

from ..errors import HbvprError
from ..ir.graph import EngineGraph
from ..util import l2_normalize_rows
from .threadpolicy import SPLIT, SplitPolicy

_F32 = np.dtype(np.float32)  # numpy's float32 descriptor (forward's fast check compares by identity)

_MAX_PLANS = 3  # plans (buffers) kept per model besides the per-thread ones
# How a batch runs (results never depend on it):
# - 1 thread: one image at a time through a serial plan, so a chunk's intermediates stay in the caches
#   (a whole batch of 64 at once would stream ~100 MB through memory per layer) and no OpenMP region
#   is entered;
# - T > 1 threads and N >= T images: T Python threads each take the next unclaimed image and run it
#   through their own serial plan (nogil kernels, per-thread buffers): every core runs whole networks
#   with no fork/join barrier (per-op prange regions made each core wait ~6 times per image, and an
#   OpenMP team whose second core is busy spin-waits), and a core slowed by another process does fewer;
# - T > 1 threads and N < T (batch 1): the kernels' prange loops split each op over the threads, or,
#   when that is slower (another process holds a core and each prange barrier waits for our descheduled
#   thread), the 1-thread plan: ``threadpolicy.SplitPolicy`` times both and runs the faster.


def _max_threads() -> int:
    import numba

    return int(numba.config.NUMBA_NUM_THREADS)


class EngineModel:
    """A compiled engine graph: ``forward``, ``describe``, ``layer_times``; ``threads`` threads per call.

    ``fuse_stages=True`` lets kernel fusion cross the first/rest stage boundary (HB-DS's 1x1 binary
    conv is then timed together with pool1/bn2 as a "first" step). Since the default plan passes the
    1x1 conv's pre-pool sign bits across the boundary (see runner.py) it is no faster for HB12-FN.
    ``use_amx``: run the binary convs on Intel AMX int8 tiles (``engine/kernels/amx/``) where the CPU and OS
    allow it (None, the default: whenever available; False: always the AVX-512/popcount kernels).
    ``kernels``: force kernel variants per op, {op: name} or "op:name,..." (default: ``HBVPR_KERNELS``, else
    the best variant per step for this build; ``engine/kernels/variants.py``); an unknown name, or one
    that cannot run a step of this graph here, is an ``HbvprError`` at construction.
    Results are identical either way.
    """

    kind = "BNN"

    def __init__(self, graph: EngineGraph, threads: int = 1, name: str | None = None,
                 fuse_stages: bool = False, use_amx: bool | None = None, kernels: dict | str | None = None):
        from .kernels import variants

        self.shapes = graph.validate()
        self.kernels = variants.forced_from_env() if kernels is None else variants.parse_forced(kernels)
        self.fuse_stages = bool(fuse_stages)
        self.use_amx = use_amx
        self.graph = graph
        self.name = name or graph.name
        self.threads = threads
        self.input_shape = tuple(int(v) for v in graph.input_shape)
        self.output_shape = tuple(int(v) for v in self.shapes[-1])
        self._one_in = (1, *self.input_shape)  # the latency path's shapes (forward's first check)
        self._one_out = (1, *self.output_shape)
        self._plans: OrderedDict = OrderedDict()
        self._executor = None  # worker threads for batch parts 1..T-1 (part 0 runs on the caller's thread)
        self.split_policy = SplitPolicy()  # N < T: split each op over the threads, or run on one
        self._last = None
        self._lock = threading.Lock()  # plans own their buffers: one forward at a time per model
        if self.kernels:  # build one plan now: a forced variant that cannot run a step fails here
            self._plan(1, parallel=False)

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
        executor = getattr(self, "_executor", None)
        if executor is not None and int(value) != getattr(self, "_threads", None):
            executor.shutdown(wait=False)
            self._executor = None
        if int(value) != getattr(self, "_threads", None):
            self.split_policy = SplitPolicy()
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
    def _plan(self, batch: int, parallel: bool = True, worker: int = 0):
        """Return the (cached) plan, with its preallocated buffers, for chunks of ``batch`` images.

        ``parallel``: prange kernels or their serial twins; ``worker``: which batch part's thread owns it.
        """
        key = (batch, parallel, worker)
        plan = self._plans.get(key)
        if plan is not None and next(reversed(self._plans)) == key:  # the common repeated call
            return plan
        from .runner import Plan

        if plan is None:
            plan = Plan(self.graph, batch, self.fuse_stages, parallel=parallel, use_amx=self.use_amx,
                        kernels=self.kernels)
            self._plans[key] = plan
            while len(self._plans) > _MAX_PLANS + self._threads:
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

        Any N. With T threads and N >= T, T threads run whole images concurrently, one single-threaded
        network each; with N < T each kernel's loops are split over the threads, unless one thread is
        currently faster (``split_policy``). Results do not depend on the split.
        """
        if (self._threads == 1 and type(x) is np.ndarray and x.shape == self._one_in and x.dtype is _F32
                and x.flags.c_contiguous):  # the latency path, checked in one go (no copies, no reshape)
            out = np.empty(self._one_out, np.float32)
            with self._lock:
                plan = self._plan(1, parallel=False, worker=0)
                plan.run_unchecked(x, out)
                self._last = (plan.steps, list(plan.times_ms))
            return out
        x = self._check_input(x)
        n = x.shape[0]
        out = np.empty((n, *self.output_shape), np.float32)
        with self._lock:
            if self._threads == 1 and n == 1:  # the latency path: no per-image loop around the plan
                plan = self._plan(1, parallel=False, worker=0)
                plan.run(x, out)
                self._last = (plan.steps, list(plan.times_ms))
            elif self._threads == 1:
                self._run_serial(x, out)
            elif n >= self._threads:
                self._last = self._run_split(x, out)
            else:
                mode = self.split_policy.choose()
                t0 = time.perf_counter()
                if mode == SPLIT:
                    self._last = self._run_parallel(x, out)
                else:
                    self._run_serial(x, out)
                self.split_policy.record(mode, (time.perf_counter() - t0) * 1e3)
        return out

    def _run_serial(self, x: np.ndarray, out: np.ndarray) -> None:
        """Run the batch on the caller's thread, one image at a time through the serial plan."""
        self._plan(1, parallel=False, worker=0)
        self._last = self._run_part(x, out, itertools.count(), 0)

    def _run_split(self, x: np.ndarray, out: np.ndarray):
        """Run the batch on T threads, whole images each (serial kernels); per-step times summed.

        Each thread takes the next unclaimed image until none is left (a core slowed by another process
        then simply does fewer images); thread 0 is the caller's.
        """
        from concurrent.futures import ThreadPoolExecutor, wait

        parts = self._threads
        for worker in range(parts):  # create the plans here: the plan cache is not thread-safe
            self._plan(1, parallel=False, worker=worker)
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=parts - 1, thread_name_prefix="hbvpr-engine")
        claim = itertools.count()  # next(claim) is atomic under the GIL
        futures = [self._executor.submit(self._run_part, x, out, claim, k) for k in range(1, parts)]
        try:
            results = [self._run_part(x, out, claim, 0)]
        finally:  # never leave a worker writing into the plans after the lock is released
            wait(futures)
        results += [f.result() for f in futures]
        steps = results[0][0]
        times = [sum(col) for col in zip(*(r[1] for r in results))]
        return steps, times

    def _run_part(self, x: np.ndarray, out: np.ndarray, claim, worker: int):
        """Run images next(claim), ... (< N) one at a time through worker's serial plan; return (steps, ms).

        Does not touch the plan cache (it runs on worker threads); ``ms`` per step summed over the images.
        """
        plan = self._plans[(1, False, worker)]
        times = [0.0] * len(plan.steps)
        n = x.shape[0]
        for i in claim:
            if i >= n:
                break
            plan.run(x[i:i + 1], out[i:i + 1])
            times = [a + b for a, b in zip(times, plan.times_ms)]
        return plan.steps, times

    def _run_parallel(self, x: np.ndarray, out: np.ndarray):
        """Run the whole (small) batch at once with the prange kernels on T numba threads."""
        import numba

        previous = numba.get_num_threads()
        numba.set_num_threads(self._threads)
        try:
            plan = self._plan(x.shape[0], parallel=True)
            plan.run(x, out)
        finally:
            numba.set_num_threads(previous)
        return plan.steps, list(plan.times_ms)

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

    def _check_color(self, color: str) -> None:
        if color not in ("rgb", "bgr"):
            raise HbvprError(f"{self.name}: color must be 'rgb' or 'bgr', got {color!r}")

    def prepare(self, image, color: str = "rgb") -> np.ndarray:
        """Turn an image path or uint8 array [H, W, 3] into the model input float32 [227, 227, 3].

        ``color``: the channel order of an array, ``"rgb"`` (default) or ``"bgr"`` (OpenCV's
        ``cv2.imread``/``VideoCapture`` frames); files are decoded to RGB whatever ``color`` says.
        """
        from ..imagefile import read_rgb
        from .preprocess import prepare_image

        self._check_color(color)
        if isinstance(image, (str, os.PathLike)):
            image = read_rgb(image)
        elif color == "bgr" and isinstance(image, np.ndarray) and image.ndim == 3 and image.shape[2] == 3:
            image = np.ascontiguousarray(image[:, :, ::-1])
        return prepare_image(image, self.input_shape[:2])

    def describe(self, images, color: str = "rgb") -> np.ndarray:
        """Compute L2-normalized descriptors float32 [N, 9216] for images.

        ``images``: a list of paths / uint8 arrays of any size, one uint8 image [H, W, 3], a uint8
        batch [N, H, W, 3], or an already prepared float32 batch [N, 227, 227, 3] or image [227, 227, 3]
        (``prepare`` outputs). ``color``: channel order of uint8 arrays, ``"rgb"`` (default) or
        ``"bgr"`` (frames straight from OpenCV); paths are always decoded to RGB.
        d = flatten(forward(x)) / ||flatten(forward(x))||_2 (a zero vector stays zero).
        """
        self._check_color(color)
        if isinstance(images, np.ndarray) and images.dtype == np.float32:
            batch = self._check_input(images)  # one prepared image [227, 227, 3] is a batch of one, as in forward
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
            batch = np.stack([self.prepare(img, color) for img in items])
        flat = self.forward(batch).reshape(batch.shape[0], -1)
        return l2_normalize_rows(flat, out=flat)

    # ---- timing -------------------------------------------------------------------------------
    def layer_times(self) -> list:
        """Per-step times of the last ``forward`` (whole batch): [{name, kind, stage, variant, ms}].

        ``ms`` is the step's wall time summed over the batch's images (or chunks); with several
        threads running images concurrently the sum is per-thread time and can exceed the call's wall time.

        A step is one kernel call; fused ops appear as one step named ``"conv2+pool2+bn3_mul+..."``
        (kind likewise joined by '+'). Fusion never crosses the first/rest stage boundary. ``stage`` is
        "first" or "rest"; ``variant`` the kernel variant that ran the step (``kernels/variants.py``).
        """
        if self._last is None:
            return []
        steps, times = self._last
        return [{"name": s.name, "kind": s.kind, "stage": s.stage, "variant": s.variant, "ms": float(t)}
                for s, t in zip(steps, times)]

    @property
    def first_stage_ms(self) -> float:
        """Time of the first-stage steps in the last ``forward`` (ms)."""
        return float(sum(t["ms"] for t in self.layer_times() if t["stage"] == "first"))

    def __repr__(self) -> str:
        return f"EngineModel({self.name!r}, ops={len(self.graph.ops)}, threads={self._threads})"
