"""Benchmark results: one row per (model, backend, threads, batch) from a Timing, per-layer medians, ratios.

Reported per row (:func:`summarize`):

- ``median_ms``, ``p90_ms``, ``p99_ms``: median, 90th and 99th percentiles (numpy linear interpolation)
  of the call times.
- ``per_image_ms = median_ms / batch``; ``images_per_s = 1000 * batch / median_ms``.
- ``roofline`` (engine rows): per step {name, macs, kind, ms, gmacs, ceiling, ceiling_gmacs, fraction}:
  the step's MACs for the batch (counted from the graph), its median time, the achieved G MAC/s and the
  fraction of this CPU's single-thread ceiling for that arithmetic (``engine/roofline.py``; with several
  threads running whole images, ms is summed over the threads, so G MAC/s is per thread).
- ``per_layer_ms``: per op ``{name, kind, stage, [variant], ms}``, the median over the repeats of that op's
  time; ``variant`` (engine only) the kernel variant that ran the step (``engine/kernels/variants.py``)
  (engine ``layer_times()``; torch_fp32 forward hooks in separate, untimed-for-latency passes).
- ``first_stage_ms`` / ``rest_ms`` / ``layers_ms``: medians over the repeats of the summed first-stage
  ops (HB-DS depthwise + quantize + 1x1 binary conv, or FloppyNet's float conv), of the other ops, and
  of all ops; ``first_stage_share``: median over the repeats of first-stage / all-ops time of the same
  call (the paper's Fig. 7); ``layer_coverage = layers_ms / median_ms`` (a note flags rows below 0.5).
- energy: ``power_w`` and ``energy_mj_per_image = power_w * per_image_ms`` (Eq. 9) when a source exists.
- ``p90_over_median = p90_ms / median_ms`` and ``unstable = p90_over_median > UNSTABLE_P90_OVER_MEDIAN``
  (1.5): the samples of a setting spread so widely (a busy machine, frequency changes) that its median is
  no steady figure. Flagged in the table, the JSON and the study report; never used for a headline ratio.

Ratios (``ratios``, :func:`compute_ratios`) are computed from rows of this same run only; a ratio with an
unstable numerator or denominator carries ``unstable: true``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import HbvprError
from .energy import energy_per_image_mj
from .runners import Runner
from .timing import Timing

__all__ = ["UNSTABLE_P90_OVER_MEDIAN", "BenchmarkResult", "compute_ratios", "is_unstable", "json_safe",
           "median_layers", "summarize"]

UNSTABLE_P90_OVER_MEDIAN = 1.5  # p90 / median above this: the setting's samples are unstable


def is_unstable(median_ms: float, p90_ms: float) -> bool:
    """Return True when ``p90_ms / median_ms > UNSTABLE_P90_OVER_MEDIAN`` (see the module docstring)."""
    return bool(median_ms > 0 and p90_ms / median_ms > UNSTABLE_P90_OVER_MEDIAN)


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
        {"name": op["name"], "kind": op.get("kind"), "stage": op.get("stage"),
         **({"variant": op["variant"]} if "variant" in op else {}), "ms": float(m)}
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
    p99_ms = float(np.percentile(samples, 99))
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
        "p99_ms": p99_ms,
        "p90_over_median": p90_ms / median_ms if median_ms > 0 else None,
        "unstable": is_unstable(median_ms, p90_ms),
        "min_ms": float(samples.min()),
        "per_image_ms": per_image_ms,
        "images_per_s": 1000.0 * batch / median_ms if median_ms > 0 else math.inf,
        **stages,
        "layer_coverage": (stages["layers_ms"] / median_ms) if stages["layers_ms"] and median_ms > 0 else None,
        "per_layer_ms": per_layer,
        "power_w": timing.power_w,
        "energy_mj_per_image": energy_per_image_mj(timing.power_w, per_image_ms),
    }
    roofline = runner.roofline(per_layer, batch)
    if roofline is not None:
        row["roofline"] = roofline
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
        "unstable": bool(num.get("unstable") or den.get("unstable")),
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
