"""Benchmarking and the efficiency study (``hbvpr benchmark``, ``hbvpr study``).

- :mod:`hbvpr.bench.timing`: ``run_benchmark`` (latency, per-layer times, first-stage share, ratios).
- :mod:`hbvpr.bench.runners`: what is timed per backend (engine, torch_fp32, lce, baseline describers).
- :mod:`hbvpr.bench.coldstart`: import + load + first call in a fresh process.
- :mod:`hbvpr.bench.energy`: E_i = P_w x T_i from RAPL or ``--power-watts`` (never invented).
- :mod:`hbvpr.bench.machine`: CPU model, cores, library versions.
- :mod:`hbvpr.bench.study`, :mod:`hbvpr.bench.study_report`: the study, its report and figures.
"""
