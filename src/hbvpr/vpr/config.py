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

from ..errors import ConfigError, HbvprError
from ..settings import option
from .matching import DEFAULT_MATCHER, MATCHERS
from .metrics import DEFAULT_RECALL_DENOMINATOR, RECALL_DENOMINATORS
from .sequence_settings import DEFAULT_MODE, DEFAULT_VELOCITIES
from .sources.base import SourceOptions

__all__ = ["EvaluateConfig", "check_run_settings"]

_SOURCE = "images and ground truth"
_MATCH = "matching"
_RUN = "run"
_OUT = "output"
_SEQ = "sequence matching"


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
    ref: Path | None = option(None, "reference (map) images: a folder, or a ROS bag or video (frames decoded once "
                              "into $HBVPR_CACHE/frames)", type=Path, metavar="DIR", group=_SOURCE)
    query: Path | None = option(None, "query images: a folder, a ROS bag or a video", type=Path, metavar="DIR",
                                group=_SOURCE)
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
    topic: str | None = option(None, "with a ROS bag as {ref}/{query}: the image topic (hbvpr bag info lists them)",
                               metavar="TOPIC", group=_SOURCE)
    positions_topic: str | None = option(
        None, "with ROS bags as {ref} and {query}: odometry/pose/NavSatFix topic; with {gt_meters}, the ground "
        "truth from these positions", metavar="TOPIC", group=_SOURCE)
    every: int = option(SourceOptions.every, "with a ROS bag or video as {ref}/{query}: keep every N-th frame",
                        metavar="N", group=_SOURCE)
    vprbench: Path | None = option(None, "VPR-Bench dataset folder (ref/, query/, ground_truth_new.npy)",
                                   type=Path, metavar="DIR", group=_SOURCE)
    similarity: Path | None = option(None, "precomputed scores [n_query, n_ref], higher = more similar (needs {gt})",
                                     type=Path, metavar="S.npy", group=_SOURCE)
    binary: bool = option(False, "match sign bits by Hamming similarity (1,152 bytes per 9216-D descriptor)",
                          group=_MATCH)
    matcher: str = option(DEFAULT_MATCHER, "auto: dense matrix for small maps, blocked top-k for large ones",
                          choices=MATCHERS, group=_MATCH)
    recall_denominator: str = option(
        DEFAULT_RECALL_DENOMINATOR, "PR recall over correct best matches (VPR-Bench) or over queries with a match",
        choices=RECALL_DENOMINATORS, group=_MATCH)
    threads: int | None = option(None, "decode and engine threads of the extraction (throughput)", type=int,
                                 metavar="N", default_text="all CPUs", group=_RUN)
    ti_threads: str = option("1", "engine threads of the T_i timing (batch 1): 1, the paper's single-threaded "
                             "T_i, steady on a busy machine, or 'threads' for the extraction's {threads}",
                             choices=("1", "threads"), flag="--ti-threads", group=_RUN)
    batch_size: int = option(32, "images per describe call", metavar="N", group=_RUN)
    skip_bad_images: bool = option(False, "skip unreadable images (ground truth re-indexed) instead of failing",
                                   group=_RUN)
    weights: str | None = option(None, "weights/model file for the method", metavar="FILE", group=_RUN)
    seqslam_size: str | None = option(None, "method SeqSLAM: thumbnail WxH in pixels, multiples of 8 "
                                      "(OpenSeqSLAM's default: 64x32)", metavar="WxH", default_text="32x16",
                                      group=_RUN)
    allow_random_weights: bool = option(False, "CNN references: run with random weights when no pretrained "
                                        "file exists", group=_RUN)
    use_cache: bool = option(True, "neither read nor write the descriptor cache", flag="--no-cache", negate=True,
                             group=_RUN)
    progress: bool = option(True, "no progress bar", flag="--quiet", short="-q", negate=True, group=_RUN)
    per_query: bool = option(False, "add each query's best reference, score, correctness and first correct rank "
                             "to every result (key per_query; the CLI writes them with --per-query FILE)", cli=False,
                             group=_OUT)
    report: bool = option(False, "add each query's top-k references, ground truth and image paths to every result "
                          "(key report: a hbvpr.vpr.report.QueryRun; the CLI writes the page with --report DIR)",
                          cli=False, group=_OUT)
    sequence: Any = option(
        None, "score each query by the mean similarity along a trajectory of L frames (SeqSLAM-style; "
        "hbvpr.vpr.sequence), for every method; 1 = single-image scores. Query and reference lists must be "
        "in traversal order", metavar="L", group=_SEQ)
    sequence_mode: str = option(DEFAULT_MODE, "causal (frames q-L+1..q only, usable online) or centred (a window "
                                "around q, offline)", metavar="MODE", group=_SEQ)
    contrast: Any = option(None, "SeqSLAM's local contrast normalisation of each query row over R references "
                           "before the sequence sum", metavar="R", group=_SEQ)
    velocities: Any = option(DEFAULT_VELOCITIES, "relative speeds searched, comma-separated, e.g. "
                             "0.8,0.9,1.0,1.1,1.2", type=str, metavar="V,...", group=_SEQ)
    plot_dir: Path | None = option(None, "write PR curves (one PNG per dataset)", flag="--plot", type=Path,
                                   metavar="DIR", group=_OUT)
    save_similarity: Path | None = option(
        None, "write the final [n_query, n_ref] float32/float matrix the metrics were computed from (several "
        "results: FILE.<dataset>.<method>.npy)", type=Path, metavar="FILE.npy", group=_OUT)

    def check(self) -> None:
        """Raise ConfigError for a setting out of range (naming its field)."""
        if self.matcher not in MATCHERS:
            raise ConfigError(f"unknown matcher {self.matcher!r} (choose from {', '.join(MATCHERS)})",
                              "matcher")
        if self.recall_denominator not in RECALL_DENOMINATORS:
            raise ConfigError(f"unknown recall_denominator {self.recall_denominator!r} "
                              f"({', '.join(RECALL_DENOMINATORS)})", "recall_denominator")
        check_run_settings(self.batch_size, self.threads)
        self.sequence_config()
        if self.save_similarity is not None and Path(self.save_similarity).suffix.lower() != ".npy":
            raise ConfigError(f"save_similarity must name a .npy file, got {str(self.save_similarity)!r}",
                              "save_similarity")

    def sequence_config(self):
        """Return the validated ``hbvpr.vpr.sequence.SequenceConfig`` of the sequence fields, or None.

        ``sequence``/``contrast`` may be integer literals as text (the CLI's); raises ConfigError naming
        the field for a bad value, or for ``contrast``/``sequence_mode``/``velocities`` without ``sequence``.
        """
        if self.sequence is None:
            given = [name for name, value, default in (("contrast", self.contrast, None),
                                                       ("sequence_mode", self.sequence_mode, "causal"),
                                                       ("velocities", self.velocities, (1.0,)))
                     if value is not None and value != default and not (name == "velocities" and
                                                                      _velocities_are_one(value))]
            if given:
                raise ConfigError(f"{', '.join(given)} without sequence: give sequence L too", *given, "sequence")
            return None
        from .sequence import sequence_config  # numba: loaded only when a sequence step is asked for

        fields = {"sequence": self.sequence, "contrast": self.contrast}
        values = {k: _int_literal(v) for k, v in fields.items()}
        try:
            return sequence_config(values["sequence"], mode=self.sequence_mode, contrast=values["contrast"],
                                   velocities=self.velocities)
        except HbvprError as exc:  # its message names the setting in words ("sequence length", ...)
            raise ConfigError(str(exc)) from None


def _int_literal(value):
    """Return int(value) for an integer literal given as text, else value unchanged."""
    if isinstance(value, str):
        try:
            return int(value)
        except ValueError:
            return value
    return value


def _velocities_are_one(value) -> bool:
    if isinstance(value, str):
        return value.strip() in ("1", "1.0")
    try:
        return tuple(float(v) for v in value) == (1.0,)
    except (TypeError, ValueError):
        return False


def check_run_settings(batch_size: int, threads: int | None) -> None:
    """Raise ConfigError unless ``batch_size >= 1`` and ``threads`` is None or >= 1."""
    if batch_size < 1:
        raise ConfigError(f"batch_size must be >= 1, got {batch_size}", "batch_size")
    if threads is not None and int(threads) < 1:
        raise ConfigError(f"threads must be >= 1, got {threads}", "threads")
