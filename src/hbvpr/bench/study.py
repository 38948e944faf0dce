"""The efficiency study (``hbvpr study``): paper Table II and Figs. 6-7 measured on this machine.

For each model (default: HB1/4/8/12/24/48-FN and FloppyNet, the authors' weights) the study calls
the very functions behind the other commands -- no second implementation:

- ``hbvpr.models.complexity.complexity_of`` (``hbvpr complexity``): first-stage params/MACs;
- ``hbvpr.bench.benchmark.run_benchmark`` (``hbvpr benchmark``), engine backend, batch 1, 1 thread and
  all usable threads: T_i first stage and total, energy per image E_i = P_w x T_i (Eq. 9);
- ``hbvpr.vpr.evaluate.evaluate`` (``hbvpr evaluate``, descriptor cache on): EP, AUC, TP%, PR curves
  (each ``evaluation`` entry of study.json carries its ``pr_curve`` {"recall", "precision"} points).

Outputs in ``out_dir``: ``report.md``, ``study.json`` (every number), ``ep_vs_time.png``,
``layer_time.png``, ``pr_curves.png``.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from ..catalog import REFERENCE_MODEL, bnn_structure, is_bnn_family, paper_model_names
from ..errors import ConfigError
from ..fileio import write_json
from ..settings import split_list, updated
from .benchmark import run_benchmark
from .config import StudyConfig, check_positive_ints
from .machine import describe_machine, usable_cores
from .published import PUBLISHED, PUBLISHED_HB12_FLOPPYNET_RATIO, PUBLISHED_SOURCE
from .runners import model_label
from .result import BenchmarkResult, json_safe

DEFAULT_MODELS = paper_model_names()


@dataclass
class StudyResult:
    """Every number of one study: machine, energy source, per-model rows, and the raw parts.

    ``complexity[model]`` is ``complexity_of(model).to_dict()`` (None for unknown architectures),
    ``benchmark`` the BenchmarkResult, ``evaluation`` the list returned by ``evaluate``.
    """

    dataset: str
    models: list[str]
    threads: list[int]
    machine: dict
    energy: dict
    complexity: dict
    benchmark: BenchmarkResult
    evaluation: list[dict]
    rows: list[dict] = field(default_factory=list)
    summary: dict = field(default_factory=dict)
    elapsed_s: float = 0.0

    def to_json(self) -> dict:
        """Return the JSON layout of study.json."""
        return {
            "dataset": self.dataset,
            "models": self.models,
            "threads": self.threads,
            "machine": self.machine,
            "energy": self.energy,
            "published": {"source": PUBLISHED_SOURCE, "values": PUBLISHED,
                          "hb12_floppynet_time_ratio": PUBLISHED_HB12_FLOPPYNET_RATIO},
            "rows": self.rows,
            "summary": self.summary,
            "complexity": self.complexity,
            "benchmark": self.benchmark.to_json(),
            "evaluation": self.evaluation,
            "elapsed_s": self.elapsed_s,
        }


def structure_of(model: str) -> tuple[str, int | None]:
    """Return (first-stage structure, depth multiplier d or None) from a model name."""
    return bnn_structure(model) or ("?", None)


def study_complexity(model: str) -> dict | None:
    """Return ``complexity_of(model).to_dict()`` for a known architecture name, else None."""
    from ..models.complexity import complexity_of

    if not is_bnn_family(model):
        return None
    return complexity_of(model).to_dict()


def _metric_row(evaluation: list[dict], model: str) -> dict | None:
    for res in evaluation:
        if res["method"] == model:
            return res
    return None


def build_rows(models_labels: list[str], threads: list[int], complexity: dict,
               bench: BenchmarkResult, evaluation: list[dict]) -> list[dict]:
    """Return one Table II row per model, every value copied from the three results (nothing recomputed).

    Keys: model, structure, d, params_32, params_1, macs_32, macs_1 (first stage), and for each thread
    count N: first_ms_<N>t, rest_ms_<N>t, total_ms_<N>t, first_share_<N>t, energy_mj_<N>t, power_w_<N>t,
    unstable_<N>t (the benchmark row's samples are unstable, ``bench.result.is_unstable``);
    ep, auc, tp_pct, p_r0, r_p100, published (the paper's values for this model, or {}).
    """
    rows = []
    for model in models_labels:
        structure, d = structure_of(model)
        row: dict = {"model": model, "structure": structure, "d": d}
        cx = complexity.get(model)
        fs = cx["first_stage"] if cx else {}
        for key in ("params_32", "params_1", "macs_32", "macs_1"):
            row[key] = fs.get(key)
        for t in threads:
            b = bench.find(model, "engine", t, 1)
            row[f"first_ms_{t}t"] = b["first_stage_ms"] if b else None
            row[f"total_ms_{t}t"] = b["median_ms"] if b else None
            row[f"unstable_{t}t"] = bool(b.get("unstable")) if b else False
            row[f"rest_ms_{t}t"] = b["rest_ms"] if b else None
            row[f"first_share_{t}t"] = b["first_stage_share"] if b else None
            row[f"energy_mj_{t}t"] = b["energy_mj_per_image"] if b else None
            row[f"power_w_{t}t"] = b["power_w"] if b else None
        ev = _metric_row(evaluation, model)
        for key in ("ep", "auc", "tp_pct", "p_r0", "r_p100", "describe_ms"):
            row[key] = ev[key] if ev else None
        row["published"] = dict(PUBLISHED.get(model, {}))
        rows.append(row)
    return rows


def summarize_study(rows: list[dict], threads: list[int]) -> dict:
    """Return first-stage shares of every model vs FloppyNet's and HB12-FN/FloppyNet time ratios.

    ``time_ratio_<N>t[model] = total_ms_<N>t(model) / total_ms_<N>t(FloppyNet)`` and
    ``share_below_floppynet_1t[model] = first_share_1t(model) < first_share_1t(FloppyNet)``;
    ``time_ratio_unstable[<N>t]``: the models whose ratio at N threads uses an unstable setting (theirs or
    FloppyNet's); the report never headlines those.
    """
    by_model = {r["model"]: r for r in rows}
    ref = by_model.get(REFERENCE_MODEL)
    summary: dict = {"reference": REFERENCE_MODEL, "first_share_1t": {}, "time_ratio": {},
                     "share_below_reference_1t": {}, "time_ratio_unstable": {}}
    for r in rows:
        summary["first_share_1t"][r["model"]] = r.get("first_share_1t")
    if ref is None:
        return summary
    for t in threads:
        ratios = {}
        for r in rows:
            if r["model"] != REFERENCE_MODEL and r.get(f"total_ms_{t}t") and ref.get(f"total_ms_{t}t"):
                ratios[r["model"]] = r[f"total_ms_{t}t"] / ref[f"total_ms_{t}t"]
        summary["time_ratio"][f"{t}t"] = ratios
        summary["time_ratio_unstable"][f"{t}t"] = sorted(
            m for m in ratios if by_model[m].get(f"unstable_{t}t") or ref.get(f"unstable_{t}t"))
    ref_share = ref.get("first_share_1t")
    for r in rows:
        if r["model"] != REFERENCE_MODEL and r.get("first_share_1t") is not None and ref_share is not None:
            summary["share_below_reference_1t"][r["model"]] = r["first_share_1t"] < ref_share
    return summary


def run_study(dataset: str | None = None, out_dir: Path | str | None = None, config: StudyConfig | None = None, *,
              log: Callable[[str], None] | None = None, **settings) -> StudyResult:
    """Run complexity, benchmark and evaluate for every model and write the report files to ``out_dir``.

    Every setting is a field of :class:`StudyConfig` (``config``, or fields as keywords, which update it):
    ``models``: names or .tflite/.hbvpr paths (default: the paper's seven); ``threads``: thread counts for
    the benchmark (default 1 and all usable cores). The benchmark runs with
    ``config.benchmark_config(models, threads)``.
    """
    from ..vpr.datasets import load_dataset
    from ..vpr.evaluate import evaluate
    from .study_report import write_plots, write_report

    start = time.perf_counter()
    given = {k: v for k, v in (("dataset", dataset), ("out_dir", out_dir)) if v is not None}
    config = updated(config or StudyConfig(), {**given, **settings}, "study")
    dataset = config.dataset
    sources = [str(m) for m in split_list(config.models)] or list(DEFAULT_MODELS)
    labels = [model_label(s) for s in sources]
    if len(set(labels)) != len(labels):
        raise ConfigError(f"study: two models entries have the same name: {labels}", "models")
    threads = check_positive_ints(config.threads, "threads") if config.threads else sorted({1, usable_cores()})
    if 1 not in threads:
        threads = [1] + threads
    load_dataset(dataset)  # fail on a missing/unknown dataset before minutes of benchmarking
    out = Path(config.out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create out_dir folder {out}: {exc.strerror or exc}", "out_dir") from None

    def say(text: str) -> None:
        if log is not None:
            log(text)

    say("complexity ...")
    complexity = {label: study_complexity(label) for label in labels}
    say("benchmark ...")
    bench = run_benchmark(config=config.benchmark_config(sources, threads), log=log)
    say("evaluate ...")
    with tempfile.TemporaryDirectory(prefix="hbvpr-study-") as tmp:
        evaluation = evaluate(methods=sources, dataset=dataset, plot_dir=tmp, progress=False)
        pr_files = sorted(Path(tmp).glob("*.png"))
        if pr_files:
            shutil.copyfile(pr_files[0], out / "pr_curves.png")
    for res in evaluation:  # the engine names file sources by their stem; keep the study's labels
        res["method"] = model_label(str(res["method"]))
    rows = build_rows(labels, threads, complexity, bench, evaluation)
    result = StudyResult(dataset=dataset, models=labels, threads=threads, machine=describe_machine(),
                         energy=bench.energy, complexity=complexity, benchmark=bench, evaluation=evaluation,
                         rows=rows, summary=summarize_study(rows, threads))
    result.elapsed_s = time.perf_counter() - start
    write_plots(result, out)
    write_report(result, out)
    # number lists (the PR curves in "evaluation") on one line each
    write_json(out / "study.json", json_safe(result.to_json()), "study results")
    return result
