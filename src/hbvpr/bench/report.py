"""The benchmark's text output: one table line per row (``format_row``) and the full report."""

from __future__ import annotations

from ..util import fmt as _fmt
from .result import UNSTABLE_P90_OVER_MEDIAN, BenchmarkResult

__all__ = ["TABLE_HEADER", "format_report", "format_row"]


def format_row(row: dict) -> str:
    """Return one table line for a result row."""
    share = row.get("first_stage_share")
    return (
        f"{row['model']:<15} {row['backend']:<10} {row['type']:<9} {row['threads']:>3} {row['batch']:>5} "
        f"{row['median_ms']:>10.3f} {row['p90_ms']:>10.3f} {row['per_image_ms']:>9.3f} "
        f"{row['images_per_s']:>9.1f} {_fmt(row.get('first_stage_ms'), '>9.3f'):>9} "
        f"{_fmt(None if share is None else 100 * share, '>6.1f'):>6} {_fmt(row.get('energy_mj_per_image'), '>8.2f'):>8}"
        + ("  UNSTABLE" if row.get("unstable") else "")
    )


TABLE_HEADER = (
    f"{'model':<15} {'backend':<10} {'type':<9} {'thr':>3} {'batch':>5} {'median ms':>10} {'p90 ms':>10} "
    f"{'ms/img':>9} {'img/s':>9} {'first ms':>9} {'first%':>6} {'mJ/img':>8}"
)


def format_report(result: BenchmarkResult, table: bool = True) -> str:
    """Return the readable multi-section text report of a BenchmarkResult.

    ``table=False`` leaves out the result table (the CLI on a terminal: its rows were already shown live).
    """
    lines = [TABLE_HEADER, "-" * len(TABLE_HEADER)] if table else []
    lines += [format_row(row) for row in result.results] if table else []
    unstable = [r for r in result.results if r.get("unstable")]
    if unstable:
        lines += ["", f"UNSTABLE: {len(unstable)} setting(s) have p90/median > {UNSTABLE_P90_OVER_MEDIAN} (the "
                      "machine was busy?): their medians are not steady figures; rerun them on a quiet machine."]
    randoms = list(dict.fromkeys(f"{r['model']} ({r['backend']})" for r in result.results
                                 if str(r.get("weights", "")).startswith("random")))
    if randoms:
        lines += ["", f"Random weights (timing only; latency does not depend on the weight values): "
                      f"{', '.join(randoms)}."]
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
            lines.append(f"  {r['description']}, threads {n['threads']}, batch {n['batch']}: {r['ratio']:.3f}"
                         + ("  (UNSTABLE samples: not a steady figure)" if r.get("unstable") else ""))
    lines += ["", f"Energy: {result.energy['note']}"]
    warnings = [n for n in result.notes if n.startswith("WARNING")]
    if warnings:  # implausible ceilings (engine/roofline.py ceiling_warnings)
        lines += [""] + warnings
    notes = [n for n in result.notes if not n.startswith("WARNING")]
    if notes:
        lines += ["", "Notes:"] + [f"  - {n}" for n in notes]
    return "\n".join(lines)
