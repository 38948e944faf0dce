"""Benchmarking and the efficiency study (``hbvpr benchmark``, ``hbvpr study``).

- :mod:`hbvpr.bench.config`: ``BenchmarkConfig``, ``StudyConfig`` (every setting, declared once).
- :mod:`hbvpr.bench.benchmark`: ``run_benchmark`` (orchestration: runtimes, rounds, rows, cold start).
- :mod:`hbvpr.bench.timing`: the timing loop (round-robin blocks, warm-up, budgets, GC paused).
- :mod:`hbvpr.bench.result`: result rows (median/p90, per-layer medians, first-stage share), ratios.
- :mod:`hbvpr.bench.report`: the text table and report.
- :mod:`hbvpr.bench.runners`: what is timed per backend (engine, torch_fp32, lce, baseline describers).
- :mod:`hbvpr.bench.coldstart`: import + load + first call in a fresh process.
- :mod:`hbvpr.bench.energy`: E_i = P_w x T_i from RAPL or ``--power-watts`` (never invented).
- :mod:`hbvpr.bench.machine`: CPU model, cores, library versions.
- :mod:`hbvpr.bench.study`, :mod:`hbvpr.bench.study_report`: the study, its report and figures.
"""

__all__: list[str] = []  # a namespace of submodules, each imported on use
