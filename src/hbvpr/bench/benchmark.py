"""The benchmark behind ``hbvpr benchmark``: latency per model x backend x threads x batch, in one run.

For every thread runtime (engine, torch_fp32, lce, each baseline: different OpenMP pools spin-wait and
slow each other several-fold when alternated, so runtimes run one after another) and every threads x
batch setting, the runners (:mod:`hbvpr.bench.runners`) are timed interleaved by
:func:`hbvpr.bench.timing.time_interleaved` (round-robin in blocks of ``BLOCK_CALLS`` consecutive calls
after one untimed cache-refill call, so a shared machine's load drifts hit HB12-FN and FloppyNet alike
while each model is timed warm). The engine, whose settings each own their model and threads
(``Runner.setting_round``), times its threads x batch settings together in one round-robin (those on
numba's spin-waiting OpenMP pool, batch < threads, in a second one), so ratios between thread counts
or batch sizes see the same load too. Rows and ratios: :mod:`hbvpr.bench.result`; the text report:
:mod:`hbvpr.bench.report`. Settings: :class:`hbvpr.bench.config.BenchmarkConfig`.
"""

from __future__ import annotations

import time
from typing import Callable

from ..errors import ConfigError
from ..settings import updated
from .coldstart import measure_cold_start
from .config import BenchmarkConfig, check_positive_ints
from .energy import choose_energy_source
from .machine import describe_machine
from .report import TABLE_HEADER, format_row
from .result import BenchmarkResult, compute_ratios, summarize
from .runners import Runner, SkipBackend, make_runners, model_label
from .timing import BLOCK_CALLS, MIN_REPEATS, Series, time_interleaved

__all__ = ["run_benchmark"]

RUNTIME_SWITCH_PAUSE_S = 0.3
LOW_LAYER_COVERAGE = 0.5

Log = Callable[[str], None]


def run_benchmark(models=None, config: BenchmarkConfig | None = None, *, log: Log | None = None,
                  **settings) -> BenchmarkResult:
    """Benchmark every model x backend x threads x batch and return one BenchmarkResult.

    ``models``: registered BNN names ("HB12-FN"), model file paths (.tflite/.hbvpr), or baseline
    describer names (HOG, HOG-vprbench, CoHOG, CoHOG-vprbench, VGG16, AlexNet, CALC).
    ``backends`` applies to BNNs: "engine", "torch_fp32" (same architecture, float32 convs, random
    weights), "lce" (skipped with a note when larq_compute_engine is not importable). Every setting is a
    field of :class:`BenchmarkConfig`: pass ``config``, or fields as keywords, which update it.
    ``log``: called with the table header and each row as it is measured.
    """
    given = {"models": models} if models is not None else {}
    config = updated(config or BenchmarkConfig(), {**given, **settings}, "benchmark")
    config.check()
    sources = config.model_list()
    labels = [model_label(m) for m in sources]
    if len(set(labels)) != len(labels):
        raise ConfigError(f"models must be distinct (file paths count by their stem): {labels}", "models")
    threads = check_positive_ints(config.threads, "threads")
    batches = check_positive_ints(config.batches, "batches")
    energy = choose_energy_source(config.power_watts)
    result = BenchmarkResult(machine=describe_machine(), settings=_settings_json(config, sources, threads, batches),
                             energy=energy.to_json())
    cores = result.machine["usable_cores"]
    if max(threads) > cores:
        result.notes.append(f"--threads {max(threads)} exceeds the {cores} usable cores: those rows oversubscribe")
    runners, notes = make_runners(sources, config.backends, map_size=config.map_size, batches=batches)
    result.notes.extend(notes)
    if any(r.backend == "engine" for r in runners):  # the roofline's ceilings, measured before the timing
        from ..engine.roofline import ceilings

        result.machine["ceilings_gmacs"] = ceilings()
    if log is not None:
        log(TABLE_HEADER)
    for group, together in _rounds(runners, [(t, b) for t in threads for b in batches]):
        _time_round(group, together, config, energy, result, log)
    _finish(result, runners, config.cold_start)
    if "ceilings_gmacs" in result.machine:
        _recalibrate(result)
    return result


def _recalibrate(result: BenchmarkResult) -> None:
    """Calibrate the ceilings again after the timing, keep the higher of each, refit the roofline rows, warn.

    ``machine.ceilings_gmacs`` becomes the per-ceiling maximum of the two calibrations (``roofline.best_of``;
    both are kept in ``ceilings_gmacs_runs``); implausible fractions become warnings in notes (JSON, report).
    """
    from ..engine.roofline import best_of, calibrate, ceiling_warnings, refit

    start = result.machine["ceilings_gmacs"]
    end = calibrate()
    best = best_of(start, end)
    result.machine["ceilings_gmacs"] = best
    result.machine["ceilings_gmacs_runs"] = {"start": start, "end": end}
    for r in result.results:
        if r.get("roofline"):
            refit(r["roofline"], best)
    rows = [(r["model"], r["threads"], r["roofline"]) for r in result.results if r.get("roofline")]
    result.notes.extend(ceiling_warnings(best, rows, result.machine.get("isa")))


def _settings_json(config: BenchmarkConfig, sources: list[str], threads: list[int], batches: list[int]) -> dict:
    """Return the ``settings`` block of the result JSON."""
    return {
        "models": list(sources),
        "threads": threads,
        "batches": batches,
        "backends": list(config.backends),
        "repeats": config.repeats,
        "warmup": config.warmup,
        "max_seconds": config.max_seconds,
        "min_seconds": config.min_seconds,
        "min_repeats": MIN_REPEATS,
        "map_size": config.map_size,
        "timer": "time.perf_counter_ns around the call; inputs prepared before timing",
        "order": "per thread runtime (engine, torch_fp32, lce, each baseline) and, except for the engine, "
                 "per threads x batch (the engine times its threads x batch settings together, those on "
                 "its OpenMP pool (batch < threads) in a second round), the "
                 f"models interleaved round-robin in blocks of {BLOCK_CALLS} timed calls after one untimed "
                 "cache-refill call, so background load affects them alike and each is timed warm; "
                 f"runtimes one after another with a {RUNTIME_SWITCH_PAUSE_S} s pause (their "
                 "spin-waiting thread pools slow each other when alternated); garbage collector paused",
        "statistics": "median, p90 and p99 (numpy.percentile, linear) over the timed repeats",
    }


def _rounds(runners: list[Runner], settings: list[tuple[int, int]]) -> list[tuple[list[Runner], list]]:
    """Return (runners of one runtime, the (threads, batch) settings timed together), in first-setting order."""
    groups: dict[str, list[Runner]] = {}
    for runner in runners:
        groups.setdefault(runner.runtime, []).append(runner)
    rounds = []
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
    return rounds


def _time_round(group: list[Runner], together: list, config: BenchmarkConfig, energy, result: BenchmarkResult,
                log: Log | None) -> None:
    """Prepare every runner of ``group`` for each setting of ``together``, time them interleaved, add the rows."""
    prepared: list[tuple[Runner, int, int, Series]] = []
    for t, b in together:
        for runner in list(group):
            try:
                call = runner.prepare(t, b)
                series = Series(call, runner.layer_times_for(t, b), self_timed=runner.self_timed)
                prepared.append((runner, t, b, series))
            except SkipBackend as skip:
                result.notes.append(f"{skip} -- skipped")
                group.remove(runner)
    if not prepared:
        return
    time.sleep(RUNTIME_SWITCH_PAUSE_S)  # let the previous runtime's spinning threads go idle
    timings = time_interleaved([p[3] for p in prepared], config.warmup, config.repeats, config.max_seconds,
                               energy, config.min_seconds)
    for (runner, t, b, _), timing in zip(prepared, timings):
        row = summarize(runner, t, b, timing)
        result.results.append(row)
        if log is not None:
            log(format_row(row))


def _finish(result: BenchmarkResult, runners: list[Runner], cold_start: bool) -> None:
    """Add the coverage note, sort the rows in runner order, close the runners, cold start and ratios."""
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
