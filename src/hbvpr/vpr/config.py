"""``EvaluateConfig``: every setting of ``hbvpr.evaluate`` / ``hbvpr evaluate``, declared once.

The CLI options (flags, help, defaults) are generated from these fields (``{field}`` in a help text is
another setting, shown as its flag); ``hbvpr.evaluate(methods, dataset,
**fields)`` builds one of these from its keywords. Errors about a setting name its field (``batch_size``);
the CLI shows them with the flag (``--batch-size``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from ..settings import option
from .matching import MATCHERS
from .metrics import RECALL_DENOMINATORS

__all__ = ["EvaluateConfig", "check_run_settings"]

_SOURCE = "images and ground truth"
_MATCH = "matching"
_RUN = "run"
_OUT = "output"


@dataclass(frozen=True)
class EvaluateConfig:
    """Methods, image source and ground truth, matching, run and output settings of one evaluation."""

    methods: Any = option(
        (), "method name (HB12-FN, FloppyNet, HOG, CoHOG, VGG16, ...) or a .tflite/.hbvpr path; repeatable "
        "and comma-separated (library: also describer objects)", flag="--method", short="-m", action="append",
        metavar="NAME")
    dataset: Any = option(
        (), "built-in dataset (nordland_sample, nordland_64x32, gardens_point, sped, robotcar_seasons, nordland, "
        "old_city, combined); repeatable", short="-d", action="append", metavar="NAME", group=_SOURCE)
    ref: Path | None = option(None, "reference (map) image folder", type=Path, metavar="DIR", group=_SOURCE)
    query: Path | None = option(None, "query image folder", type=Path, metavar="DIR", group=_SOURCE)
    tolerance: int | None = option(None, "with {ref}/{query}: correct when sorted positions differ by <= N",
                                   type=int, metavar="N", group=_SOURCE)
    gt: Path | None = option(None, "ground truth: VPR-Bench ground_truth_new.npy, VPR_Tutorial GT.npz, CSV "
                             "query,ref pairs, or a bool .npy [n_query, n_ref]", type=Path, metavar="FILE",
                             group=_SOURCE)
    gt_meters: float | None = option(
        None, "with {ref}/{query}: correct when the positions are within M metres (e.g. 25, as "
        "VPR-methods-evaluation); positions from {gt_positions} or @UTM_east@UTM_north@ file names",
        type=float, metavar="M", group=_SOURCE)
    gt_positions: Path | None = option(None, "CSV name,x,y (metres, e.g. UTM east/north) for the images of both "
                                       "folders", type=Path, metavar="FILE.csv", group=_SOURCE)
    vprbench: Path | None = option(None, "VPR-Bench dataset folder (ref/, query/, ground_truth_new.npy)",
                                   type=Path, metavar="DIR", group=_SOURCE)
    similarity: Path | None = option(None, "precomputed scores [n_query, n_ref], higher = more similar (needs {gt})",
                                     type=Path, metavar="S.npy", group=_SOURCE)
    binary: bool = option(False, "match sign bits by Hamming similarity (1,152 bytes per 9216-D descriptor)",
                          group=_MATCH)
    matcher: str = option("auto", "auto: dense matrix for small maps, blocked top-k for large ones",
                          choices=MATCHERS, group=_MATCH)
    recall_denominator: str = option(
        "correct", "PR recall over correct best matches (VPR-Bench) or over queries with a match",
        choices=RECALL_DENOMINATORS, group=_MATCH)
    threads: int | None = option(None, "decode and engine threads", type=int, metavar="N",
                                 default_text="all CPUs", group=_RUN)
    batch_size: int = option(32, "images per describe call", metavar="N", group=_RUN)
    skip_bad_images: bool = option(False, "skip unreadable images (ground truth re-indexed) instead of failing",
                                   group=_RUN)
    weights: str | None = option(None, "weights/model file for the method", metavar="FILE", group=_RUN)
    allow_random_weights: bool = option(False, "CNN references: run with random weights when no pretrained "
                                        "file exists", group=_RUN)
    use_cache: bool = option(True, "neither read nor write the descriptor cache", flag="--no-cache", negate=True,
                             group=_RUN)
    progress: bool = option(True, "no progress bar", flag="--quiet", short="-q", negate=True, group=_RUN)
    per_query: bool = option(False, "add each query's best reference, score, correctness and first correct rank "
                             "to every result (key per_query; the CLI writes them with --per-query FILE)", cli=False,
                             group=_OUT)
    plot_dir: Path | None = option(None, "write PR curves (one PNG per dataset)", flag="--plot", type=Path,
                                   metavar="DIR", group=_OUT)

    def check(self) -> None:
        """Raise ConfigError for a setting out of range (naming its field)."""
        if self.matcher not in MATCHERS:
            raise ConfigError(f"unknown matcher {self.matcher!r} (choose from {', '.join(MATCHERS)})",
                              "matcher")
        if self.recall_denominator not in RECALL_DENOMINATORS:
            raise ConfigError(f"unknown recall_denominator {self.recall_denominator!r} "
                              f"({', '.join(RECALL_DENOMINATORS)})", "recall_denominator")
        check_run_settings(self.batch_size, self.threads)


def check_run_settings(batch_size: int, threads: int | None) -> None:
    """Raise ConfigError unless ``batch_size >= 1`` and ``threads`` is None or >= 1."""
    if batch_size < 1:
        raise ConfigError(f"batch_size must be >= 1, got {batch_size}", "batch_size")
    if threads is not None and int(threads) < 1:
        raise ConfigError(f"threads must be >= 1, got {threads}", "threads")
