"""The benchmark behind ``hbvpr benchmark``: latency per model x backend x threads x batch, in one run.

For every thread runtime (engine, torch_fp32, lce, each baseline: different OpenMP pools spin-wait and
slow each other several-fold when alternated, so runtimes run one after another) and every threads x
batch setting, the runners are timed interleaved (round-robin in blocks of ``BLOCK_CALLS`` consecutive
calls after one untimed cache-refill call, so a shared machine's load drifts hit HB12-FN and FloppyNet
alike while each model is timed warm). The engine, whose settings each own their model and threads
(``Runner.setting_round``), times its threads x batch settings together in one round-robin (those on
numba's spin-waiting OpenMP pool, batch < threads, in a second one), so ratios between thread counts
or batch sizes see the same load too. Per series: warm-up calls, then up to
``repeats`` timed calls each (``time.perf_counter_ns`` around the call only; inputs are made before;
Python's garbage collector paused, as ``timeit`` does), a runner stopping early once ``max_seconds``
of its call time are spent (never fewer than ``MIN_REPEATS`` calls). Reported per row:

- ``median_ms``, ``p90_ms``: median and 90th percentile (numpy linear interpolation) of the call times.
- ``per_image_ms = median_ms / batch``; ``images_per_s = 1000 * batch / median_ms``.
- ``per_layer_ms``: per op ``{name, kind, stage, ms}``, the median over the repeats of that op's time
  (engine ``layer_times()``; torch_fp32 forward hooks in separate, untimed-for-latency passes).
- ``first_stage_ms`` / ``rest_ms`` / ``layers_ms``: medians over the repeats of the summed first-stage
  ops (HB-DS depthwise + quantize + 1x1 binary conv, or FloppyNet's float conv), of the other ops, and
  of all ops; ``first_stage_share``: median over the repeats of first-stage / all-ops time of the same
  call (the paper's Fig. 7); ``layer_coverage = layers_ms / median_ms`` (a note flags rows below 0.5).
- energy: ``power_w`` and ``energy_mj_per_image = power_w * per_image_ms`` (Eq. 9) when a source exists.

Ratios (``ratios``) are computed from rows of this same run only.
"""

from __future__ import annotations

import gc
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..errors import HbvprError
from .coldstart import measure_cold_start
from .energy import EnergySource, choose_energy_source, energy_per_image_mj
from .machine import describe_machine
from .runners import BACKENDS, Runner, SkipBackend, make_runners, model_label

MIN_REPEATS = 3
RUNTIME_SWITCH_PAUSE_S = 0.3
LOW_LAYER_COVERAGE = 0.5
DEFAULT_BACKENDS = ("engine", "torch_fp32", "lce")


@dataclass
class Timing:
    """Raw result of timing one callable: call times in ms, per-call layer times, energy reading."""

    samples_ms: list[float]
    layer_samples: list[list[dict]]
    power_w: float | None


@dataclass
class Series:
    """One callable being timed: its samples so far, its layer times, and the energy its calls used."""

    call: Callable[[], object]
    layer_times: Callable[[], list[dict] | None] | None = None
    samples_ms: list[float] = field(default_factory=list)
    layer_samples: list[list[dict]] = field(default_factory=list)
    energy_j: float = 0.0
    energy_s: float = 0.0

    def finished(self, repeats: int, max_seconds: float, min_seconds: float = 0.0) -> bool:
        """True after ``repeats`` calls and ``min_seconds`` of call time, or after ``max_seconds`` of call
        time and at least MIN_REPEATS calls (``min_seconds`` spreads a fast call's samples over time, so
        one burst of load on a shared host does not decide its median)."""
        n = len(self.samples_ms)
        spent_s = sum(self.samples_ms) / 1e3
        if n >= min(MIN_REPEATS, repeats) and spent_s > max_seconds:
            return True
        return n >= repeats and spent_s >= min(min_seconds, max_seconds)

    def timing(self) -> Timing:
        """Return the Timing; power = energy of the timed calls / their duration (None without a meter)."""
        power_w = self.energy_j / self.energy_s if self.energy_s > 0 else None
        return Timing(list(self.samples_ms), list(self.layer_samples), power_w)


BLOCK_CALLS = 5


def time_interleaved(series: list[Series], warmup: int, repeats: int, max_seconds: float,
                     energy: EnergySource | None = None, min_seconds: float = 0.0) -> list[Timing]:
    """Time several callables round-robin: each round runs a block of calls of every unfinished series.

    A block is one untimed call (it refills the caches the previous series evicted; skipped with a
    single series) followed by up to ``BLOCK_CALLS`` timed calls, so each model is timed in its steady
    state, as LCE's ``benchmark_model`` times repeated calls, while load drifts still hit every model.

    Interleaving makes background-load drifts hit every model alike, so ratios between series of one
    round are fair on a shared machine. Per series: ``warmup`` untimed calls first (stopping after
    ``max_seconds / 2``, at least one), then timed calls until :meth:`Series.finished` (``repeats``
    calls and ``min_seconds`` of call time, or the ``max_seconds`` budget).
    ``perf_counter_ns`` brackets the call only; ``layer_times()`` is read after it; the energy
    meter, when given, brackets each timed call. Python's garbage collector is paused during the
    rounds (as ``timeit`` does).
    """
    if repeats < 1:
        raise HbvprError(f"--repeats must be >= 1, got {repeats}")
    if warmup < 0:
        raise HbvprError(f"--warmup must be >= 0, got {warmup}")
    for s in series:
        begin = time.perf_counter_ns()
        for _ in range(warmup):
            s.call()
            if (time.perf_counter_ns() - begin) / 1e9 > max_seconds / 2:
                break
    meter = energy.meter if energy is not None else None
    gc_was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        pending = list(series)
        while pending:
            for s in pending:
                if len(series) > 1:
                    s.call()  # untimed: refills the caches the previous series evicted
                for _ in range(BLOCK_CALLS):
                    if s.finished(repeats, max_seconds, min_seconds):
                        break
                    if meter is not None:
                        meter.start()
                    t0 = time.perf_counter_ns()
                    s.call()
                    t1 = time.perf_counter_ns()
                    if meter is not None:
                        reading = meter.stop()
                        s.energy_j += reading.energy_j
                        s.energy_s += reading.duration_s
                    s.samples_ms.append((t1 - t0) / 1e6)
                    if s.layer_times is not None:
                        lt = s.layer_times()
                        if lt:
                            s.layer_samples.append(lt)
            pending = [s for s in pending if not s.finished(repeats, max_seconds, min_seconds)]
    finally:
        if gc_was_enabled:
            gc.enable()
    return [s.timing() for s in series]


def time_calls(
    call: Callable[[], object],
    warmup: int,
    repeats: int,
    max_seconds: float,
    layer_times: Callable[[], list[dict] | None] | None = None,
    energy: EnergySource | None = None,
) -> Timing:
    """Time one callable (see :func:`time_interleaved`, of which this is the one-series case)."""
    return time_interleaved([Series(call, layer_times)], warmup, repeats, max_seconds, energy)[0]


def median_layers(layer_samples: list[list[dict]]) -> tuple[list[dict], dict]:
    """Return (per-op medians [{name, kind, stage, ms}], stage statistics) over the calls' layer times.

    Stage statistics (None without layer times or without first-stage ops), each a median over calls:
    ``first_stage_ms`` (sum of first-stage ops), ``rest_ms`` (sum of the other ops), ``layers_ms``
    (sum of all ops) and ``first_stage_share`` (first-stage sum / all-ops sum of the same call; robust
    to a preemption landing in a different op of each call). Ops are matched by position; every call
    must report the same op names in the same order.
    """
    empty = {"first_stage_ms": None, "rest_ms": None, "layers_ms": None, "first_stage_share": None}
    if not layer_samples:
        return [], empty
    first = layer_samples[0]
    names = [op["name"] for op in first]
    for sample in layer_samples:
        if [op["name"] for op in sample] != names:
            raise HbvprError("layer_times() changed its op list between calls; cannot take medians")
    ms = np.array([[float(op["ms"]) for op in sample] for sample in layer_samples])
    medians = np.median(ms, axis=0)
    per_layer = [
        {"name": op["name"], "kind": op.get("kind"), "stage": op.get("stage"), "ms": float(m)}
        for op, m in zip(first, medians)
    ]
    is_first = np.array([op.get("stage") == "first" for op in first])
    if not is_first.any():
        return per_layer, empty
    first_sum = ms[:, is_first].sum(axis=1)
    all_sum = ms.sum(axis=1)
    share = np.where(all_sum > 0, first_sum / np.where(all_sum > 0, all_sum, 1.0), np.nan)
    return per_layer, {
        "first_stage_ms": float(np.median(first_sum)),
        "rest_ms": float(np.median(ms[:, ~is_first].sum(axis=1))),
        "layers_ms": float(np.median(all_sum)),
        "first_stage_share": float(np.nanmedian(share)) if np.isfinite(share).any() else None,
    }


def summarize(runner: Runner, threads: int, batch: int, timing: Timing) -> dict:
    """Return one result row (see module docstring) from a runner's identity and its Timing."""
    samples = np.asarray(timing.samples_ms, dtype=np.float64)
    median_ms = float(np.median(samples))
    p90_ms = float(np.percentile(samples, 90))
    per_layer, stages = median_layers(timing.layer_samples)
    per_image_ms = median_ms / batch
    row = {
        "model": runner.model,
        "backend": runner.backend,
        "type": runner.type,
        "weights": runner.weights,
        "threads": threads,
        "batch": batch,
        "repeats": int(samples.size),
        "median_ms": median_ms,
        "p90_ms": p90_ms,
        "min_ms": float(samples.min()),
        "per_image_ms": per_image_ms,
        "images_per_s": 1000.0 * batch / median_ms if median_ms > 0 else math.inf,
        **stages,
        "layer_coverage": (stages["layers_ms"] / median_ms) if stages["layers_ms"] and median_ms > 0 else None,
        "per_layer_ms": per_layer,
        "power_w": timing.power_w,
        "energy_mj_per_image": energy_per_image_mj(timing.power_w, per_image_ms),
    }
    row.update(runner.extra_fields(threads, batch))
    return row


@dataclass
class BenchmarkResult:
    """Everything one benchmark run measured; ``to_json()`` is the documented JSON layout."""

    machine: dict
    settings: dict
    energy: dict
    results: list[dict] = field(default_factory=list)
    cold_start: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    ratios: list[dict] = field(default_factory=list)

    def find(self, model: str, backend: str, threads: int, batch: int) -> dict | None:
        """Return the row for (model, backend, threads, batch), or None."""
        for row in self.results:
            if (row["model"], row["backend"], row["threads"], row["batch"]) == (model, backend, threads, batch):
                return row
        return None

    def to_json(self) -> dict:
        """Return {"machine", "settings", "energy", "results", "cold_start", "ratios", "notes"}."""
        return {
            "machine": self.machine,
            "settings": self.settings,
            "energy": self.energy,
            "results": self.results,
            "cold_start": self.cold_start,
            "ratios": self.ratios,
            "notes": self.notes,
        }


def _ratio(description: str, num: dict, den: dict) -> dict:
    return {
        "description": description,
        "numerator": {k: num[k] for k in ("model", "backend", "threads", "batch")},
        "denominator": {k: den[k] for k in ("model", "backend", "threads", "batch")},
        "numerator_ms": num["median_ms"],
        "denominator_ms": den["median_ms"],
        "ratio": num["median_ms"] / den["median_ms"],
    }


def compute_ratios(result: BenchmarkResult, reference_model: str = "FloppyNet") -> list[dict]:
    """Return time ratios (numerator median_ms / denominator median_ms) between rows of this run.

    - every other BNN model vs ``reference_model``, same backend/threads/batch;
    - ``torch_fp32`` and ``lce`` vs ``engine``, same model/threads/batch (> 1: the engine is faster);
    - 1 thread vs the most threads, same model/backend/batch (> 1: threads help).
    """
    rows = result.results
    ratios: list[dict] = []
    for row in rows:
        if row["type"] != "BNN" or row["model"] == reference_model:
            continue
        ref = result.find(reference_model, row["backend"], row["threads"], row["batch"])
        if ref is not None:
            ratios.append(_ratio(f"{row['model']} / {reference_model} time ({row['backend']})", row, ref))
    for row in rows:
        if row["backend"] in ("torch_fp32", "lce"):
            eng = result.find(row["model"], "engine", row["threads"], row["batch"])
            if eng is not None:
                ratios.append(_ratio(f"{row['backend']} / engine time ({row['model']})", row, eng))
    max_threads = max((r["threads"] for r in rows), default=1)
    if max_threads > 1:
        for row in rows:
            if row["threads"] != 1:
                continue
            many = result.find(row["model"], row["backend"], max_threads, row["batch"])
            if many is not None:
                ratios.append(
                    _ratio(f"1 / {max_threads} threads time ({row['model']}, {row['backend']})", row, many)
                )
    return ratios


def run_benchmark(
    models: list[str],
    threads: list[int] = (1,),
    batches: list[int] = (1,),
    backends: list[str] = DEFAULT_BACKENDS,
    repeats: int = 20,
    warmup: int = 3,
    max_seconds: float = 2.0,
    min_seconds: float = 0.0,
    cold_start: bool = True,
    power_watts: float | None = None,
    map_size: int = 100,
    log: Callable[[str], None] | None = None,
) -> BenchmarkResult:
    """Benchmark every model x backend x threads x batch and return one BenchmarkResult.

    ``models``: registered BNN names ("HB12-FN"), model file paths (.tflite/.hbvpr), or baseline
    describer names (HOG, HOG-vprbench, CoHOG, CoHOG-vprbench, VGG16, AlexNet, CALC).
    ``backends`` applies to BNNs: "engine", "torch_fp32" (same architecture, float32 convs, random
    weights), "lce" (skipped with a note when larq_compute_engine is not importable).
    """
    if not models:
        raise HbvprError("benchmark needs at least one --model")
    labels = [model_label(m) for m in models]
    if len(set(labels)) != len(labels):
        raise HbvprError(f"--model names must be distinct (file paths count by their stem): {labels}")
    threads = _check_positive(threads, "--threads")
    batches = _check_positive(batches, "--batch")
    unknown = [b for b in backends if b not in BACKENDS]
    if unknown:
        raise HbvprError(f"unknown --backend {', '.join(unknown)} (choose from {', '.join(BACKENDS)})")
    if max_seconds <= 0:
        raise HbvprError(f"--max-seconds must be > 0, got {max_seconds}")
    if min_seconds < 0:
        raise HbvprError(f"--min-seconds must be >= 0, got {min_seconds}")
    if repeats < 1 or warmup < 0:
        raise HbvprError(f"--repeats must be >= 1 and --warmup >= 0, got {repeats} and {warmup}")
    energy = choose_energy_source(power_watts)
    result = BenchmarkResult(
        machine=describe_machine(),
        settings={
            "models": list(models),
            "threads": threads,
            "batches": batches,
            "backends": list(backends),
            "repeats": repeats,
            "warmup": warmup,
            "max_seconds": max_seconds,
            "min_seconds": min_seconds,
            "min_repeats": MIN_REPEATS,
            "map_size": map_size,
            "timer": "time.perf_counter_ns around the call; inputs prepared before timing",
            "order": "per thread runtime (engine, torch_fp32, lce, each baseline) and, except for the engine, "
                     "per threads x batch (the engine times its threads x batch settings together, those on "
                     "its OpenMP pool (batch < threads) in a second round), the "
                     f"models interleaved round-robin in blocks of {BLOCK_CALLS} timed calls after one untimed "
                     "cache-refill call, so background load affects them alike and each is timed warm; "
                     f"runtimes one after another with a {RUNTIME_SWITCH_PAUSE_S} s pause (their "
                     "spin-waiting thread pools slow each other when alternated); garbage collector paused",
            "statistics": "median and p90 (numpy.percentile, linear) over the timed repeats",
        },
        energy=energy.to_json(),
    )
    cores = result.machine["usable_cores"]
    if max(threads) > cores:
        result.notes.append(f"--threads {max(threads)} exceeds the {cores} usable cores: those rows oversubscribe")
    runners, notes = make_runners(models, backends, map_size=map_size, batches=batches)
    result.notes.extend(notes)
    if log is not None:
        log(TABLE_HEADER)
    groups: dict[str, list[Runner]] = {}
    for runner in runners:
        groups.setdefault(runner.runtime, []).append(runner)
    settings = [(t, b) for t in threads for b in batches]
    rounds = []  # (group, the settings timed together), in first-setting order
    shared: dict[tuple, list] = {}
    for t, b in settings:
        for name, group in groups.items():
            key = group[0].setting_round(t, b)
            if key is None:
                rounds.append((group, [(t, b)]))
            elif (name, key) in shared:
                shared[(name, key)].append((t, b))
            else:
                shared[(name, key)] = [(t, b)]
                rounds.append((group, shared[(name, key)]))
    for group, together in rounds:
        prepared: list[tuple[Runner, int, int, Series]] = []
        for t, b in together:
            for runner in list(group):
                try:
                    call = runner.prepare(t, b)
                    prepared.append((runner, t, b, Series(call, runner.layer_times_for(t, b))))
                except SkipBackend as skip:
                    result.notes.append(f"{skip} -- skipped")
                    group.remove(runner)
        if not prepared:
            continue
        time.sleep(RUNTIME_SWITCH_PAUSE_S)  # let the previous runtime's spinning threads go idle
        timings = time_interleaved([p[3] for p in prepared], warmup, repeats, max_seconds, energy, min_seconds)
        for (runner, t, b, _), timing in zip(prepared, timings):
            row = summarize(runner, t, b, timing)
            result.results.append(row)
            if log is not None:
                log(format_row(row))
    low = sorted({f"{r['model']} {r['backend']} batch {r['batch']}" for r in result.results
                  if r["layer_coverage"] is not None and r["layer_coverage"] < LOW_LAYER_COVERAGE})
    if low:
        result.notes.append(
            f"per-layer times cover less than {LOW_LAYER_COVERAGE:.0%} of the call time for: {', '.join(low)} "
            "(layer_times() may report only part of the call, e.g. the last chunk of a batch): "
            "first_stage_ms/rest_ms there are not per call; first_stage_share still is a ratio")
    order = {id(r): i for i, r in enumerate(runners)}
    keyed = {(r.model, r.backend): order[id(r)] for r in runners}
    result.results.sort(key=lambda row: (keyed[(row["model"], row["backend"])], row["threads"], row["batch"]))
    for runner in runners:
        result.notes.extend(runner.notes)
        runner.close()
    if cold_start:
        for runner in runners:
            if runner.backend == "engine":
                result.cold_start[runner.model] = measure_cold_start(runner.source)
        for row in result.results:
            if row["backend"] == "engine" and row["model"] in result.cold_start:
                row["cold_start_s"] = result.cold_start[row["model"]].get("cold_start_s")
    result.ratios = compute_ratios(result)
    return result


def json_safe(value):
    """Return ``value`` with NaN/inf floats replaced by None and numpy values made plain (for JSON)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if hasattr(value, "tolist"):
        return json_safe(value.tolist())
    return value


def _check_positive(values, option: str) -> list[int]:
    values = [int(v) for v in values]
    if not values or any(v < 1 for v in values):
        raise HbvprError(f"{option} needs positive integers, got {values}")
    return sorted(set(values))


def _fmt(value, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


def format_row(row: dict) -> str:
    """Return one table line for a result row."""
    share = row.get("first_stage_share")
    return (
        f"{row['model']:<15} {row['backend']:<10} {row['type']:<9} {row['threads']:>3} {row['batch']:>5} "
        f"{row['median_ms']:>10.3f} {row['p90_ms']:>10.3f} {row['per_image_ms']:>9.3f} "
        f"{row['images_per_s']:>9.1f} {_fmt(row.get('first_stage_ms'), '>9.3f'):>9} "
        f"{_fmt(None if share is None else 100 * share, '>6.1f'):>6} {_fmt(row.get('energy_mj_per_image'), '>8.2f'):>8}"
    )


TABLE_HEADER = (
    f"{'model':<15} {'backend':<10} {'type':<9} {'thr':>3} {'batch':>5} {'median ms':>10} {'p90 ms':>10} "
    f"{'ms/img':>9} {'img/s':>9} {'first ms':>9} {'first%':>6} {'mJ/img':>8}"
)


def format_report(result: BenchmarkResult) -> str:
    """Return the readable multi-section text report of a BenchmarkResult."""
    lines = [TABLE_HEADER, "-" * len(TABLE_HEADER)]
    lines += [format_row(row) for row in result.results]
    matches = [r for r in result.results if r.get("match_ms_per_query") is not None]
    if matches:
        lines += ["", "Matching time (separate from descriptor time):"]
        for r in matches:
            lines.append(
                f"  {r['model']} threads {r['threads']}: {r['match_ms_per_query']:.3f} ms per query against "
                f"a map of {r['map_size']} ({r['match_ms_per_pair'] * 1000:.3f} us per query-reference pair)"
            )
    if result.cold_start:
        lines += ["", "Cold start (fresh process: import + load + first call, numba cache warm):"]
        for model, cs in result.cold_start.items():
            if cs.get("cold_start_s") is None:
                lines.append(f"  {model}: n/a ({cs.get('error')})")
            else:
                lines.append(
                    f"  {model}: {cs['cold_start_s']:.2f} s (import {cs['import_s']:.2f}, load {cs['load_s']:.2f}, "
                    f"first call {cs['first_call_s']:.2f}); whole process {cs['process_s']:.2f} s"
                )
    if result.ratios:
        lines += ["", "Ratios (from this run; numerator median / denominator median):"]
        for r in result.ratios:
            n = r["numerator"]
            lines.append(f"  {r['description']}, threads {n['threads']}, batch {n['batch']}: {r['ratio']:.3f}")
    lines += ["", f"Energy: {result.energy['note']}"]
    if result.notes:
        lines += ["", "Notes:"] + [f"  - {n}" for n in result.notes]
    return "\n".join(lines)
