"""What ``benchmark`` times: one runner per model x backend (one module per backend), each giving a call to time.

- ``engine``: ``hbvpr.load_model(source, threads)``; ``forward`` of a float32
  ``[batch, 227, 227, 3]`` input in [0, 1] (seeded uniform noise: the engine's cost does not depend
  on pixel values); per-op times from ``layer_times()``.
- ``torch_fp32``: the same architecture (``hbvpr.create_model(name, num_classes=None)``) with every
  ``BinaryConv2d`` replaced by an ordinary float32 ``nn.Conv2d`` of the same geometry (binarization
  removed, zero instead of +1 padding: same cost), random weights (latency does not depend on weight
  values), ``eval()``, ``torch.inference_mode()``, ``torch.set_num_threads(threads)``, NCHW input.
  Per-layer times from forward hooks on the leaf modules (a few microseconds of overhead per call).
- ``lce``: Larq Compute Engine's ``Interpreter(flatbuffer, num_threads, use_indirect_bgemm=True,
  use_xnnpack=True)`` (its fastest x86 options; flags recorded per row) when ``larq_compute_engine``
  is importable (TensorFlow not needed, see ``import_lce_interpreter``); otherwise in a worker process
  under ``$HBVPR_LCE_PYTHON`` (``lce_process``: LCE 0.16 needs numpy < 2; rows say
  ``"lce_process": "subprocess"``); with neither, skipped with a note.
- ``describe``: a baseline describer (every ``METHODS`` row that is not a BNN: HOG, CoHOG, SeqSLAM, VGG16, ...) from
  ``hbvpr.vpr.describers.get_describer``: ``describe(batch)`` on stacked ``prepare()`` outputs of real
  dataset images (nordland_sample when present, else seeded noise images, noted), CNNs with random
  weights. CoHOG-like describers (with ``similarity``) also get their matching time per query against
  a map of ``map_size`` references.
"""

from __future__ import annotations

import importlib
import importlib.util

from ...catalog import is_bnn_family
from ..config import BACKENDS
from .base import INPUT_HW, RANDOM_WEIGHTS, SEED, Runner, SkipBackend, engine_input, model_label
from ...vpr.describers.registry import baselines
from .describe import BASELINES, DescriberRunner, benchmark_images, set_library_threads
from .engine import EngineRunner
from .lce import LCE_FAST_FLAGS, LceRunner, import_lce_interpreter, resolve_tflite
from .lce_process import LCE_PYTHON_ENV, LceProcessRunner, WorkerError, lce_python
from .torch_fp32 import TorchFp32Runner, float_twin

__all__ = ["BACKENDS", "BASELINES", "INPUT_HW", "LCE_FAST_FLAGS", "RANDOM_WEIGHTS", "SEED", "DescriberRunner",
           "EngineRunner", "LceProcessRunner", "LceRunner", "Runner", "SkipBackend", "TorchFp32Runner", "benchmark_images",
           "engine_input", "float_twin", "import_lce_interpreter", "make_runners", "model_label", "resolve_tflite",
           "set_library_threads"]


def _architecture_of(source: str) -> str | None:
    label = model_label(source)
    return label if is_bnn_family(label) else None


def _lce_skip_reason(python: str | None) -> str:
    return ("larq_compute_engine is not importable here and " + (
        f"{LCE_PYTHON_ENV}={python} did not run it" if python else
        f"{LCE_PYTHON_ENV} is not set (pip install larq-compute-engine here, or point {LCE_PYTHON_ENV} at a Python "
        "that has it: its 0.16 wheels need numpy < 2, `make lce-venv` builds one; TensorFlow is not needed)"))


def _add_lce(source: str, in_process: bool, runners: list[Runner], notes: list[str]) -> None:
    """Append the lce runner of ``source``: in-process, else in a worker under $HBVPR_LCE_PYTHON; else a note."""
    label = model_label(source)
    tflite = resolve_tflite(source)
    python = lce_python()
    if tflite is None:
        notes.append(f"lce {source}: skipped, no .tflite file for it")
    elif in_process:
        try:
            runners.append(LceRunner(source, tflite))
        except ImportError as exc:
            notes.append(f"lce {label}: skipped, larq_compute_engine failed to import ({exc})")
    elif python is None:
        notes.append(f"lce {label}: skipped, {_lce_skip_reason(None)}")
    else:
        try:
            runners.append(LceProcessRunner(source, tflite, python))
        except WorkerError as exc:
            notes.append(f"lce {label}: skipped, {_lce_skip_reason(python)} ({exc})")


def make_runners(sources: list[str], backends, map_size: int, batches) -> tuple[list[Runner], list[str]]:
    """Return (runners for every source x requested backend, notes about skipped combinations)."""
    runners: list[Runner] = []
    notes: list[str] = []
    lce_available = importlib.util.find_spec("larq_compute_engine") is not None
    for source in sources:
        if source in baselines():  # read from METHODS now (a row added at run time counts too)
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
            _add_lce(source, lce_available, runners, notes)
    return runners, notes
