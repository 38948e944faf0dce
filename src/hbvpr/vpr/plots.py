"""PR-curve figures (PNG), one per dataset with every method; matplotlib is imported lazily (Agg)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import HbvprError
from .metrics import PrCurve


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "dataset"


def plot_pr_curves(curves: dict[str, list[tuple[str, PrCurve, float]]], out_dir) -> list[Path]:
    """Write ``pr_<dataset>.png`` per dataset; ``curves[dataset] = [(method, curve, auc), ...]``.

    Each curve is drawn through the (recall 0, precision 1) end point, as its AUC is computed.
    """
    try:
        import matplotlib

        matplotlib.use("Agg", force=True)
        import matplotlib.pyplot as plt
    except ImportError:
        raise HbvprError("--plot needs matplotlib: pip install matplotlib") from None
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise HbvprError(f"cannot create plot folder {out_dir}: {exc.strerror or exc}") from None
    written = []
    for dataset, items in curves.items():
        fig, ax = plt.subplots(figsize=(5.5, 4.5), dpi=120)
        for method, curve, auc in items:
            ax.plot(np.r_[0.0, curve.recall], np.r_[1.0, curve.precision], label=f"{method} (AUC {auc:.3f})")
        ax.set_xlabel("recall")
        ax.set_ylabel("precision")
        ax.set_xlim(0, 1.02)
        ax.set_ylim(0, 1.02)
        ax.set_title(f"{dataset}: precision-recall (VPR-Bench)")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower left", fontsize=8)
        path = out_dir / f"pr_{_safe(dataset)}.png"
        save_figure(fig, path, plt)
        written.append(path)
    return written


def save_figure(fig, path: Path, plt) -> None:
    """Write ``fig`` to ``path`` (tight bounding box) and close it; an OSError becomes an HbvprError."""
    try:
        fig.savefig(path, bbox_inches="tight")
    except OSError as exc:
        raise HbvprError(f"cannot write {path}: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)
