"""What ``benchmark`` times: one runner per model x backend, each giving a zero-argument call to time.

- ``engine``: ``hbvpr.engine.load_model(source, threads)``; ``forward`` of a float32
  ``[batch, 227, 227, 3]`` input in [0, 1] (seeded uniform noise: the engine's cost does not depend
  on pixel values); per-op times from ``layer_times()``.
- ``torch_fp32``: the same architecture (``hbvpr.create_model(name, num_classes=None)``) with every
  ``BinaryConv2d`` replaced by an ordinary float32 ``nn.Conv2d`` of the same geometry (binarization
  removed, zero instead of +1 padding: same cost), random weights (latency does not depend on weight
  values), ``eval()``, ``torch.inference_mode()``, ``torch.set_num_threads(threads)``, NCHW input.
  Per-layer times from forward hooks on the leaf modules (a few microseconds of overhead per call).
- ``lce``: Larq Compute Engine's ``Interpreter(flatbuffer, num_threads, use_indirect_bgemm=True,
  use_xnnpack=True)`` (its fastest x86 options; flags recorded per row) when ``larq_compute_engine``
  is importable (TensorFlow not needed, see ``import_lce_interpreter``); otherwise skipped with a note.
- ``describe``: a baseline describer (HOG, CoHOG, VGG16, AlexNet, CALC, ...) from
  ``hbvpr.vpr.describers.get_describer``: ``describe(batch)`` on stacked ``prepare()`` outputs of real
  dataset images (nordland_sample when present, else seeded noise images, noted), CNNs with random
  weights. CoHOG-like describers (with ``similarity``) also get their matching time per query against
  a map of ``map_size`` references.
"""

from __future__ import annotations

import importlib
import importlib.util
import time
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import HbvprError
from ..paths import data_dir, models_dir

BACKENDS = ("engine", "torch_fp32", "lce")
BASELINES = ("HOG", "HOG-vprbench", "CoHOG", "CoHOG-vprbench", "VGG16", "AlexNet", "CALC")
INPUT_HW = (227, 227)
SEED = 0
RANDOM_WEIGHTS = "random (latency does not depend on weight values)"


def model_label(source: str) -> str:
    """Return the display name of a model source: registered names as-is, file paths by stem."""
    path = Path(source)
    if path.suffix.lower() in (".tflite", ".hbvpr"):
        return path.stem
    return source


def engine_input(batch: int) -> np.ndarray:
    """Return a seeded float32 [batch, 227, 227, 3] input, uniform in [0, 1)."""
    rng = np.random.default_rng(SEED)
    return rng.random((batch, *INPUT_HW, 3), dtype=np.float32)


class SkipBackend(Exception):
    """Raised by ``Runner.prepare`` when this backend cannot run here; the benchmark notes it and goes on."""


class Runner:
    """One model on one backend. ``prepare(threads, batch)`` returns the call to time."""

    backend = "?"
    type = "BNN"
    weights = "pretrained"

    def __init__(self, source: str):
        self.source = source
        self.model = model_label(source)
        self.notes: list[str] = []

    @property
    def runtime(self) -> str:
        """Thread runtime this runner uses; only runners with the same runtime are timed interleaved.

        Different OpenMP runtimes (numba's, torch's, LCE's) spin-wait after parallel regions and slow
        each other down several-fold when their calls alternate, so they are timed one after another.
        """
        return self.backend

    def prepare(self, threads: int, batch: int) -> Callable[[], object]:
        """Return a zero-argument callable that runs one timed call with these settings."""
        raise NotImplementedError

    def setting_round(self, threads: int, batch: int) -> str | None:
        """Name the round-robin this setting may share with other settings of the runtime, or None.

        Settings with the same name are timed interleaved (each owns its model and threads, so their
        calls do not disturb each other); None times the setting on its own, as runtimes whose thread
        pool is process-wide (torch, LCE) need.
        """
        return None

    def layer_times(self) -> list[dict] | None:
        """Return [{name, kind, stage, ms}] of the last call, or None when not available."""
        return None

    def layer_times_for(self, threads: int, batch: int) -> Callable[[], list[dict] | None]:
        """Return the layer-times reader of the call ``prepare(threads, batch)`` returned."""
        return self.layer_times

    def extra_fields(self, threads: int, batch: int) -> dict:
        """Return additional result-row fields (e.g. matching time); measured here if needed."""
        return {}

    def close(self) -> None:
        """Release models and buffers."""


class EngineRunner(Runner):
    """The hbvpr engine (numpy + numba)."""

    backend = "engine"

    def __init__(self, source: str):
        super().__init__(source)
        from ..engine import load_model

        self._load = load_model
        self._models: dict[int, object] = {}
        self._current = None
        self._load_model(1)

    def _load_model(self, threads: int):
        if threads not in self._models:
            self._models[threads] = self._load(self.source, threads=threads)
        return self._models[threads]

    def setting_round(self, threads, batch):
        # one EngineModel per thread count. Batches of at least T images run on Python threads (idle
        # between calls); smaller ones use numba's OpenMP pool, whose workers spin-wait after each
        # call, so those settings get a round of their own
        return "openmp" if threads > 1 and batch < threads else "plain"

    def prepare(self, threads, batch):
        model = self._load_model(threads)
        self._current = model
        x = engine_input(batch)
        return lambda: model.forward(x)

    def layer_times(self):
        return self._current.layer_times() if self._current is not None else None

    def layer_times_for(self, threads, batch):
        return self._load_model(threads).layer_times

    def close(self):
        self._models.clear()
        self._current = None


def float_twin(model):
    """Return ``model`` with every ``BinaryConv2d`` replaced by a float32 ``nn.Conv2d`` of the same shape.

    SAME padding becomes explicit zero padding of the same size (TF rule, odd pixel bottom/right), so
    every layer's output shape is unchanged; quantizers disappear. Weights are the conv's default init.
    """
    from torch import nn

    from ..nn.layers import BinaryConv2d, same_padding

    class SamePadConv(nn.Module):
        """Zero-pad to TF SAME for a fixed input size, then a float conv (computed per forward)."""

        def __init__(self, conv: nn.Conv2d):
            super().__init__()
            self.conv = conv

        def forward(self, x):
            kh, kw = self.conv.kernel_size
            sh, sw = self.conv.stride
            top, bottom = same_padding(x.shape[-2], kh, sh)
            left, right = same_padding(x.shape[-1], kw, sw)
            if top == bottom == left == right == 0:
                return self.conv(x)
            return self.conv(nn.functional.pad(x, (left, right, top, bottom)))

    def replace(parent: nn.Module) -> None:
        for name, child in parent.named_children():
            if isinstance(child, BinaryConv2d):
                conv = nn.Conv2d(child.in_channels, child.out_channels, child.kernel_size,
                                 stride=child.stride, bias=False)
                if child.padding == "same":
                    kh, kw = child.kernel_size
                    if child.stride == (1, 1) and kh % 2 == 1 and kw % 2 == 1:
                        conv = nn.Conv2d(child.in_channels, child.out_channels, child.kernel_size,
                                         stride=1, padding=(kh // 2, kw // 2), bias=False)
                    else:
                        conv = SamePadConv(conv)
                setattr(parent, name, conv)
            else:
                replace(child)

    replace(model)
    return model


class TorchFp32Runner(Runner):
    """The same architecture in PyTorch float32 (binarization removed), random weights."""

    backend = "torch_fp32"
    weights = RANDOM_WEIGHTS

    def __init__(self, source: str, architecture: str):
        super().__init__(source)
        import torch

        from ..models import create_model

        self._torch = torch
        reference = create_model(architecture, num_classes=None).eval()
        self.net = float_twin(create_model(architecture, num_classes=None)).eval()
        x = torch.zeros(1, 3, *INPUT_HW)
        with torch.inference_mode():
            want, got = tuple(reference(x).shape), tuple(self.net(x).shape)
        if want != got:
            raise HbvprError(f"torch_fp32 twin of {architecture} changed the output shape {want} -> {got}")
        self.notes.append(
            f"torch_fp32 {self.model}: architecture {architecture} with float32 nn.Conv2d in place of "
            f"every binary conv, {RANDOM_WEIGHTS}, eval + inference_mode, NCHW float32 input"
        )
        self._starts: dict[str, int] = {}
        self._times: list[dict] = []
        self._hooks = []
        for name, module in self.net.named_modules():
            if name and not any(True for _ in module.children()):
                stage = "first" if name.startswith("first_stage") else "rest"
                self._hooks.append(module.register_forward_pre_hook(self._pre(name)))
                self._hooks.append(module.register_forward_hook(self._post(name, type(module).__name__, stage)))

    def _pre(self, name):
        def hook(module, args):
            self._starts[name] = time.perf_counter_ns()
        return hook

    def _post(self, name, kind, stage):
        def hook(module, args, output):
            ms = (time.perf_counter_ns() - self._starts[name]) / 1e6
            self._times.append({"name": name, "kind": kind, "stage": stage, "ms": ms})
        return hook

    def prepare(self, threads, batch):
        torch = self._torch
        torch.set_num_threads(threads)
        x = torch.from_numpy(np.ascontiguousarray(engine_input(batch).transpose(0, 3, 1, 2)))
        net = self.net

        def call():
            self._times = []
            with torch.inference_mode():
                return net(x)

        return call

    def layer_times(self):
        return list(self._times)

    def close(self):
        for h in self._hooks:
            h.remove()
        self._hooks = []


def resolve_tflite(source: str) -> Path | None:
    """Return the .tflite file for a path or a registered name under $HBVPR_MODELS, or None."""
    path = Path(source)
    if path.suffix.lower() == ".tflite":
        return path if path.is_file() else None
    for candidate in (models_dir() / "lce" / f"{source}.tflite", models_dir() / f"{source}.tflite"):
        if candidate.is_file():
            return candidate
    return None


def import_lce_interpreter():
    """Return LCE's ``Interpreter`` class, without TensorFlow when possible; raise ImportError if absent.

    ``larq_compute_engine/__init__.py`` imports its converter, which imports TensorFlow; the
    interpreter itself needs only its compiled extension. When the normal import fails for that
    reason, the package is registered without running its ``__init__`` and the interpreter module
    is imported from it.
    """
    import sys

    try:
        from larq_compute_engine.tflite.python.interpreter import Interpreter

        return Interpreter
    except ImportError:
        spec = importlib.util.find_spec("larq_compute_engine")
        if spec is None or not spec.submodule_search_locations:
            raise
    for name in [m for m in sys.modules if m == "larq_compute_engine" or m.startswith("larq_compute_engine.")]:
        del sys.modules[name]
    package = importlib.util.module_from_spec(spec)  # not executed: no TensorFlow import
    sys.modules["larq_compute_engine"] = package
    try:
        module = importlib.import_module("larq_compute_engine.tflite.python.interpreter")
    except ImportError:
        del sys.modules["larq_compute_engine"]
        raise
    return module.Interpreter


LCE_FAST_FLAGS = {"use_indirect_bgemm": True, "use_xnnpack": True}
"""LCE interpreter options that are fastest on x86 (its default binary kernels there are reference ones)."""


class LceRunner(Runner):
    """Larq Compute Engine's Python interpreter, with its fastest x86 options (``LCE_FAST_FLAGS``)."""

    backend = "lce"

    def __init__(self, source: str, tflite: Path):
        super().__init__(source)
        self._interpreter_cls = import_lce_interpreter()
        self.notes.append(f"lce {self.model}: Larq Compute Engine interpreter on {tflite}")
        self._flatbuffer = tflite.read_bytes()
        self._interpreters: dict[int, object] = {}
        self._flags: dict[int, dict] = {}

    def _make(self, threads: int):
        """Create an interpreter with LCE's fastest x86 options, falling back for older LCE versions."""
        attempts = [({"num_threads": threads, **LCE_FAST_FLAGS}, dict(LCE_FAST_FLAGS)),
                    ({"num_threads": threads}, {}), ({}, {})]
        for kwargs, flags in attempts:
            try:
                interpreter = self._interpreter_cls(self._flatbuffer, **kwargs)
            except TypeError:
                continue
            self._flags[threads] = {**flags, "num_threads": kwargs.get("num_threads")}
            return interpreter
        raise SkipBackend(f"lce {self.model}: cannot construct LCE's Interpreter")

    def extra_fields(self, threads, batch):
        return {"lce_flags": dict(self._flags.get(threads, {}))}

    def prepare(self, threads, batch):
        if threads not in self._interpreters:
            self._interpreters[threads] = self._make(threads)
        interpreter = self._interpreters[threads]
        x = engine_input(batch)
        try:
            interpreter.predict(x[:1])
        except (RuntimeError, ValueError, TypeError) as exc:
            raise SkipBackend(
                f"lce {self.model}: LCE's interpreter failed on a float32 [1, 227, 227, 3] input ({str(exc).strip()}); "
                f"LCE's wheels may be built for numpy 1.x (numpy {np.__version__} is installed)"
            ) from None
        return lambda: interpreter.predict(x)

    def close(self):
        self._interpreters.clear()


def benchmark_images(count: int) -> tuple[list[np.ndarray], str]:
    """Return ``count`` uint8 RGB images for baseline describers and a note saying where they came from.

    The first images of ``$HBVPR_DATA/nordland_sample/summer`` (cycled when fewer), or seeded noise
    images 640x360 when that folder is absent.
    """
    from ..vpr.images import list_images, read_rgb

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
        from ..vpr.describers import base, get_describer

        self.describer = get_describer(source, allow_random_weights=True)
        self.type = self.describer.kind
        self.weights = RANDOM_WEIGHTS if self.type == "CNN" else "none (trainless)"
        images, note = benchmark_images(max(max_batch, 1))
        self.notes.append(f"{self.model}: describe() timed on prepare()d {note}; decoding and resizing untimed")
        self._prepared = [self.describer.prepare(img) for img in images]
        self.map_size = int(map_size)
        self.has_matcher = base.has_hook(self.describer, "similarity")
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
        self.describer.similarity(query, ref[: min(2, len(ref))])  # warm-up (compilation)
        samples = []
        for _ in range(5):
            t0 = time.perf_counter_ns()
            self.describer.similarity(query, ref)
            samples.append((time.perf_counter_ns() - t0) / 1e6)
        per_query = float(np.median(samples))
        return {"map_size": self.map_size, "match_ms_per_query": per_query,
                "match_ms_per_pair": per_query / self.map_size}


def _architecture_of(source: str) -> str | None:
    from ..models.registry import is_bnn_family

    label = model_label(source)
    return label if is_bnn_family(label) else None


def make_runners(sources: list[str], backends, map_size: int, batches) -> tuple[list[Runner], list[str]]:
    """Return (runners for every source x requested backend, notes about skipped combinations)."""
    runners: list[Runner] = []
    notes: list[str] = []
    lce_available = importlib.util.find_spec("larq_compute_engine") is not None
    for source in sources:
        if source in BASELINES:
            runners.append(DescriberRunner(source, map_size, max(batches)))
            continue
        if "engine" in backends:
            runners.append(EngineRunner(source))
        if "torch_fp32" in backends:
            if importlib.util.find_spec("torch") is None:
                notes.append(f"torch_fp32 {source}: skipped, torch is not installed (pip install 'hbvpr[torch]')")
            else:
                arch = _architecture_of(source)
                if arch is None:
                    notes.append(f"torch_fp32 {source}: skipped, architecture unknown (name the file "
                                 "HB{d}-FN or FloppyNet, or pass a registered name)")
                else:
                    runners.append(TorchFp32Runner(source, arch))
        if "lce" in backends:
            tflite = resolve_tflite(source)
            if not lce_available:
                notes.append(f"lce {model_label(source)}: skipped, larq_compute_engine is not importable "
                             "(pip install larq-compute-engine; its 0.16 wheels need numpy < 2; TensorFlow is not needed)")
            elif tflite is None:
                notes.append(f"lce {source}: skipped, no .tflite file for it")
            else:
                try:
                    runners.append(LceRunner(source, tflite))
                except ImportError as exc:
                    notes.append(f"lce {model_label(source)}: skipped, larq_compute_engine failed to import ({exc})")
    return runners, notes
