"""Render a StudyResult: ``report.md`` (paper Table II layout + published figures) and the PNG figures.

Every number printed comes from ``StudyResult.rows`` / ``summary`` (which copy the complexity,
benchmark and evaluate results); formatting is the only processing here.
"""

from __future__ import annotations

from pathlib import Path

from ..fileio import save_figure, write_text
from ..util import fmt
from ..vpr.plots import pyplot
from .machine import machine_summary
from .published import PUBLISHED, PUBLISHED_HB12_FLOPPYNET_RATIO, PUBLISHED_SOURCE
from .result import UNSTABLE_P90_OVER_MEDIAN


def fmt_pub(value, spec: str) -> str:
    """Format a published value ("--" where the paper's figure is not available to us)."""
    return fmt(value, spec, "--")


def fmt_pct(share) -> str:
    """Format a share in [0, 1] as a percentage with one decimal."""
    return "n/a" if share is None else f"{100 * share:.1f}%"


def millions(macs) -> str:
    """Format a MAC count in millions with one decimal (paper style)."""
    return "n/a" if macs is None else f"{macs / 1e6:.1f}"


def _flag(row: dict, threads: int) -> str:
    """Return the table mark of an unstable benchmark setting ("" when steady)."""
    return " (UNSTABLE)" if row.get(f"unstable_{threads}t") else ""


def table_ii(result) -> list[str]:
    """Return the markdown lines of Table II measured here."""
    many = [t for t in result.threads if t != 1]
    head = ["structure", "d", "model", "params 32-bit", "params 1-bit", "MAC 32-bit (M)", "MAC 1-bit (M)",
            "T_i first [ms] 1 thr", "T_i total [ms] 1 thr"]
    for t in many:
        head += [f"T_i first [ms] {t} thr", f"T_i total [ms] {t} thr"]
    head += ["first-stage share 1 thr", "E_i [mJ] 1 thr", "EP", "AUC", "TP%", "paper T_i [ms] (RPi 4)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in result.rows:
        cells = [r["structure"], "-" if r["d"] is None else str(r["d"]), r["model"], fmt(r["params_32"], "d"),
                 fmt(r["params_1"], "d"), millions(r["macs_32"]), millions(r["macs_1"]),
                 fmt(r["first_ms_1t"], ".3f"), fmt(r["total_ms_1t"], ".3f") + _flag(r, 1)]
        for t in many:
            cells += [fmt(r[f"first_ms_{t}t"], ".3f"), fmt(r[f"total_ms_{t}t"], ".3f") + _flag(r, t)]
        cells += [fmt_pct(r["first_share_1t"]), fmt(r["energy_mj_1t"], ".3f"), fmt(r["ep"], ".3f"),
                  fmt(r["auc"], ".3f"), fmt(r["tp_pct"], ".1f"),
                  fmt_pub(r["published"].get("total_ms_rpi4"), ".1f")]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def published_table(models: list[str]) -> list[str]:
    """Return the markdown lines of the paper's published figures for the study's models."""
    head = ["model", "params 32-bit", "params 1-bit", "MAC 32-bit (M)", "MAC 1-bit (M)",
            "T_i total [ms] Raspberry Pi 4", "first-layer share of time"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for model in models:
        p = PUBLISHED.get(model)
        if p is None:
            continue
        share = p.get("first_stage_share")
        lines.append("| " + " | ".join([
            model, fmt_pub(p.get("params_32"), "d"), fmt_pub(p.get("params_1"), "d"),
            fmt_pub(p.get("macs_32_m"), ".1f"), fmt_pub(p.get("macs_1_m"), ".1f"),
            fmt_pub(p.get("total_ms_rpi4"), ".1f"), "--" if share is None else f"{100 * share:.0f}%",
        ]) + " |")
    return lines


def share_lines(result) -> list[str]:
    """Return the sentences comparing each HB model's first-stage share with FloppyNet's (1 thread)."""
    ref = result.summary.get("reference", "FloppyNet")
    shares = result.summary.get("first_share_1t", {})
    below = result.summary.get("share_below_reference_1t", {})
    if shares.get(ref) is None:
        return [f"- {ref} was not part of this study (or has no per-layer times): no share comparison."]
    lines = [f"- {ref}: first stage takes {fmt_pct(shares[ref])} of its time."]
    for model, share in shares.items():
        if model == ref:
            continue
        verdict = "smaller than" if below.get(model) else "NOT smaller than"
        lines.append(f"- {model}: first stage takes {fmt_pct(share)} of its time, {verdict} {ref}'s "
                     f"{fmt_pct(shares[ref])}.")
    if below:
        ok = all(below.values())
        lines.append(f"- Every HB model's first-stage share is below {ref}'s: **{'yes' if ok else 'no'}**.")
    return lines


def ratio_lines(result) -> list[str]:
    """Return the HB12-FN / FloppyNet time-ratio sentences (and every other model's ratio)."""
    ref = result.summary.get("reference", "FloppyNet")
    lines = []
    for key, ratios in result.summary.get("time_ratio", {}).items():
        thr = key.rstrip("t")
        flagged = set(result.summary.get("time_ratio_unstable", {}).get(key, []))
        if "HB12-FN" in ratios and "HB12-FN" in flagged:
            lines.append(f"- HB12-FN / {ref} time, {thr} thread(s), batch 1: {ratios['HB12-FN']:.3f}, **FLAGGED: "
                         f"unstable samples** (p90/median > {UNSTABLE_P90_OVER_MEDIAN} in HB12-FN's or {ref}'s "
                         "setting), not a steady figure; rerun on a quiet machine.")
        elif "HB12-FN" in ratios:
            lines.append(f"- Measured HB12-FN / {ref} time, {thr} thread(s), batch 1: "
                         f"**{ratios['HB12-FN']:.3f}** ({100 * ratios['HB12-FN']:.1f}%).")
        others = ", ".join(f"{m} {v:.3f}" + (" (unstable)" if m in flagged else "")
                           for m, v in ratios.items() if m != "HB12-FN")
        if others:
            lines.append(f"- Other models / {ref}, {thr} thread(s): {others}.")
    if not lines:
        lines.append(f"- HB12-FN and {ref} were not both measured: no time ratio.")
    p12, pfn = PUBLISHED["HB12-FN"]["total_ms_rpi4"], PUBLISHED["FloppyNet"]["total_ms_rpi4"]
    lines.append(f"- Paper (Raspberry Pi 4, LCE): HB12-FN {p12} ms / FloppyNet {pfn} ms = "
                 f"{PUBLISHED_HB12_FLOPPYNET_RATIO:.0%}.")
    return lines


def _roofline_rows(result) -> list[tuple[str, list[dict]]]:
    """Return [(model, roofline steps)] of the engine rows at 1 thread, batch 1."""
    out = []
    for row in result.benchmark.results:
        if row.get("backend") == "engine" and row.get("threads") == 1 and row.get("batch") == 1 and row.get("roofline"):
            out.append((row["model"], row["roofline"]))
    return out


def roofline_lines(result) -> list[str]:
    """Return the roofline table: per step MACs, time, achieved G MAC/s, ceiling and fraction (1 thread)."""
    ceilings = result.benchmark.machine.get("ceilings_gmacs") or {}
    lines = ["Ceilings measured at start-up on one thread (G MAC/s): "
             + ", ".join(f"{k} {fmt(v, '.1f')}" for k, v in ceilings.items()) + ".", "",
             "| model | step | MACs (millions) | ms | G MAC/s | ceiling (G MAC/s) | of ceiling |", "|---|---|---|---|---|---|---|"]
    for model, steps in _roofline_rows(result):
        for st in steps:
            if not st["macs"]:
                continue
            lines.append(f"| {model} | {st['name']} | {millions(st['macs'])} {st['kind']} | {fmt(st['ms'], '.3f')} | "
                         f"{fmt(st['gmacs'], '.1f')} | {st['ceiling']} {fmt(st['ceiling_gmacs'], '.1f')} | "
                         f"{fmt_pct(st['fraction'])} |")
    if len(lines) == 4:
        lines.append("| -- | no engine rows at 1 thread, batch 1 | | | | | |")
    warnings = [n for n in result.benchmark.notes if n.startswith("WARNING")]  # roofline.ceiling_warnings
    return lines + ([""] + [f"**{w}**" for w in warnings] if warnings else [])


def plot_roofline(result, path: Path) -> None:
    """Write achieved vs ceiling G MAC/s per step (log scale), one group of bars per model (1 thread, batch 1)."""
    plt = pyplot("hbvpr study (its figures)")
    bars = [(f"{model}\n{st['name'].split('+')[0]}", st["gmacs"], st["ceiling_gmacs"])
            for model, steps in _roofline_rows(result) for st in steps if st["macs"] and st["gmacs"]]
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(bars) + 2), 4.5), dpi=120)
    x = list(range(len(bars)))
    ax.bar([i - 0.2 for i in x], [b[2] or 0 for b in bars], width=0.4, color="tab:gray", label="ceiling (measured)")
    ax.bar([i + 0.2 for i in x], [b[1] for b in bars], width=0.4, color="tab:green", label="achieved")
    for i, b in enumerate(bars):
        if b[2]:
            ax.text(i + 0.2, b[1], fmt_pct(b[1] / b[2]), ha="center", va="bottom", fontsize=7)
    ax.set_yscale("log")
    ax.set_xticks(x)
    ax.set_xticklabels([b[0] for b in bars], rotation=30, ha="right", fontsize=7)
    ax.set_ylabel("G MAC/s (float or binary), 1 thread")
    ax.set_title("Roofline per step: achieved vs this CPU's measured ceiling (label: fraction)", fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, path, plt)


def write_report(result, out_dir: Path) -> Path:
    """Write ``report.md`` for a StudyResult into ``out_dir``; return its path."""
    bench = result.benchmark
    settings = bench.settings
    energy = result.energy
    lines = [
        f"# hbvpr efficiency study: {result.dataset}",
        "",
        "Paper: Ferrarini, Milford, McDonald-Maier, Ehsan, *Highly-Efficient Binary Neural Networks for Visual "
        "Place Recognition*, IROS 2022 (Table II, Figs. 6-7), reproduced on this machine.",
        "",
        "## Machine",
        "",
        f"- {machine_summary(result.machine)}",
        f"- Energy: source **{energy['source']}**: {energy['note']}. RAPL: {energy.get('rapl') or 'n/a'}.",
        "",
        "## Table II, measured here",
        "",
        *table_ii(result),
        "",
        "First-stage params/MACs from `hbvpr complexity` (counted from the module structure); T_i from "
        "`hbvpr benchmark` (engine, batch 1, median of the timed calls; first = HB-DS depthwise + quantize + "
        "1x1 binary conv, or FloppyNet's first conv); first-stage share = median over the timed calls of "
        "first-stage time / time of all ops in that call; E_i = P_w x T_i (Eq. 9, 1 thread); EP/AUC/TP% from "
        f"`hbvpr evaluate` on {result.dataset}. (UNSTABLE) marks a setting whose timed calls spread too widely "
        f"(p90/median > {UNSTABLE_P90_OVER_MEDIAN}: a busy machine); its T_i is no steady figure and no ratio "
        "from it is headlined.",
        "",
        f"## Published figures ({PUBLISHED_SOURCE})",
        "",
        *published_table(result.models),
        "",
        "\"--\": no published figure available to this project for that cell.",
        "",
        "## First stage vs the rest (Fig. 7), 1 thread",
        "",
        *share_lines(result),
        "",
        "## Time ratio",
        "",
        *ratio_lines(result),
        "",
        "## Roofline (engine, 1 thread, batch 1)",
        "",
        *roofline_lines(result),
        "",
        "MACs counted from the graph (float for the first layer's conv, binary for the bconvs: one XNOR-popcount "
        "bit or one +-1 int8 product); ceilings: this CPU's arithmetic peaks on one thread, timed before and after "
        "the benchmark (the higher of the two kept) by register-only loops with enough independent chains to fill every port (`engine/roofline.py`), so a "
        "fraction says how far a step's arithmetic is from the CPU's limit; memory and layout work inside a "
        "fused step (sign-packing, the 1x1 bconv of HB-DS's first step) count against it.",
        "",
        "## Figures",
        "",
        "- `ep_vs_time.png`: EP vs T_i (circle area proportional to E_i when energy is available; Fig. 6).",
        "- `layer_time.png`: first stage vs rest of the network per model (Fig. 7): bar = T_i total, red part = "
        "first-stage share x T_i.",
        "- `pr_curves.png`: precision-recall curves on the dataset.",
        "- `roofline.png`: achieved vs measured-ceiling G MAC/s per step, every model (1 thread, batch 1).",
        "",
        "![roofline](roofline.png)",
        "",
        "![EP vs time](ep_vs_time.png)",
        "",
        "![first layer vs rest](layer_time.png)",
        "",
        "![PR curves](pr_curves.png)",
        "",
        "## Settings",
        "",
        f"- Benchmark: threads {result.threads}, batch 1, up to {settings['repeats']} timed calls after "
        f"{settings['warmup']} warm-up calls, at most {settings['max_seconds']} s per configuration "
        f"(min {settings['min_repeats']}); {settings['timer']}; {settings['order']}; {settings['statistics']}.",
        "- On a machine shared with other work, multi-thread rows suffer most (a parallel region waits for "
        "its slowest thread): compare them only on an otherwise idle machine.",
        f"- Study wall time: {result.elapsed_s:.1f} s. All numbers: `study.json`.",
    ]
    if bench.notes:
        lines += ["", "Notes:", *[f"- {n}" for n in bench.notes]]
    path = out_dir / "report.md"
    return write_text(path, "\n".join(lines) + "\n", "study report")


def plot_ep_vs_time(result, path: Path) -> None:
    """Write EP vs T_i total (1 thread), circle area proportional to E_i (paper Fig. 6)."""
    plt = pyplot("hbvpr study (its figures)")
    rows = [r for r in result.rows if r["ep"] is not None and r["total_ms_1t"] is not None]
    energies = [r["energy_mj_1t"] for r in rows]
    have_energy = bool(rows) and all(e is not None for e in energies)
    fig, ax = plt.subplots(figsize=(7, 5), dpi=120)
    cmap = plt.get_cmap("tab10")
    e_max = max(energies) if have_energy else None
    for i, r in enumerate(rows):
        area = 1000 * r["energy_mj_1t"] / e_max if have_energy and e_max > 0 else 150
        label = r["model"] + (f" ({r['energy_mj_1t']:.2f} mJ)" if have_energy else "")
        ax.scatter(r["total_ms_1t"], r["ep"], s=area, color=cmap(i % 10), alpha=0.6, edgecolors="black",
                   label=label)
        ax.annotate(r["model"], (r["total_ms_1t"], r["ep"]), textcoords="offset points", xytext=(8, 6),
                    fontsize=8)
    ax.set_xlabel("T_i: descriptor time per image [ms] (engine, batch 1, 1 thread)")
    ax.set_ylabel("EP (extended precision) on " + result.dataset)
    title = "EP vs time per image"
    source = result.energy.get("source")
    title += (f"; circle area proportional to energy per image E_i [mJ] (P_w from {source})" if have_energy
              else "; energy unavailable (no RAPL, no --power-watts): equal circles")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    if rows:
        ax.legend(fontsize=8, loc="best", title="model" + (" (E_i)" if have_energy else ""),
                  title_fontsize=8, markerscale=0.5)
        ys = [r["ep"] for r in rows]
        pad = max(0.02, (max(ys) - min(ys)) * 0.2)
        ax.set_ylim(min(ys) - pad, max(ys) + pad)
        ax.set_xlim(0, max(r["total_ms_1t"] for r in rows) * 1.25)
    save_figure(fig, path)


def plot_layer_time(result, path: Path) -> None:
    """Write stacked bars of first-stage vs rest-of-network time per model (paper Fig. 7).

    Bar height = median T_i total; the red part = first_stage_share x T_i (the share being the median
    over calls of first-stage / all-ops time), the blue part the rest.
    """
    plt = pyplot("hbvpr study (its figures)")
    threads = [1] + [t for t in result.threads if t != 1][-1:]
    fig, axes = plt.subplots(1, len(threads), figsize=(6 * len(threads), 4.5), dpi=120, squeeze=False)
    for ax, t in zip(axes[0], threads):
        rows = [r for r in result.rows if r[f"first_share_{t}t"] is not None and r[f"total_ms_{t}t"]]
        names = [r["model"] for r in rows]
        totals = [r[f"total_ms_{t}t"] for r in rows]
        first = [r[f"first_share_{t}t"] * total for r, total in zip(rows, totals)]
        rest = [total - f for total, f in zip(totals, first)]
        x = range(len(rows))
        ax.bar(x, first, color="tab:red", label="first stage (HB-DS / first conv)")
        ax.bar(x, rest, bottom=first, color="tab:blue", label="rest of the network")
        for i, r in enumerate(rows):
            ax.text(i, totals[i], fmt_pct(r[f"first_share_{t}t"]), ha="center", va="bottom", fontsize=8)
        ax.set_xticks(list(x))
        ax.set_xticklabels(names, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel("T_i per image [ms] (engine, batch 1)")
        ax.set_title(f"{t} thread{'s' if t > 1 else ''}: first stage vs rest (label: first-stage share)",
                     fontsize=9)
        ax.grid(axis="y", alpha=0.3)
        if rows:
            ax.set_ylim(0, max(totals) * 1.12)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=8, bbox_to_anchor=(0.5, -0.17),
               title="bar = median T_i total; red = first-stage share x T_i", title_fontsize=8)
    save_figure(fig, path)


def write_plots(result, out_dir: Path) -> None:
    """Write ``ep_vs_time.png``, ``layer_time.png`` and ``roofline.png`` (``pr_curves.png``: evaluate's plots)."""
    plot_ep_vs_time(result, out_dir / "ep_vs_time.png")
    plot_layer_time(result, out_dir / "layer_time.png")
    plot_roofline(result, out_dir / "roofline.png")
