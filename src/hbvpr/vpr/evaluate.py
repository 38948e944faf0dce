"""``hbvpr.evaluate``: describe a dataset with each method, match, and compute VPR-Bench metrics.

Each result is a dict (the JSON of ``hbvpr evaluate --json``): ``method``, ``type``, ``dataset``,
``n_ref``, ``n_query``, ``tp_pct``, ``ep``, ``p_r0``, ``r_p100``, ``auc``, ``recall_at`` {"1", "5", "10",
"20"}, ``describe_ms`` (median T_i per image, batch 1, decode/resize excluded; None for precomputed
scores), ``ti_threads`` ("1": T_i timed on a 1-thread engine, the default; "threads": with the
extraction's threads), ``total_s`` (extraction + matching + metrics + T_i timing), ``match_s``, ``similarity``
("cosine" | "hamming" | "describer"), ``bytes_per_image`` (stored descriptor size), ``descriptor_dim``,
``gt_rule``, ``skipped_images``, ``cache_hit``, ``weights`` ("pretrained", "random" or null for methods
without learned weights; :func:`result_label` marks random ones), ``precision_at`` {"1", "5", ...}
(Precision@N), ``sequence`` ({"length", "mode", "contrast", "velocities"} or None: single-image scores),
``sequence_s`` (seconds of the sequence step, None without one), ``similarity_file`` (``save_similarity``'s
file or None), and ``pr_curve`` {"recall": [...], "precision": [...], "threshold": [...]}: the points the AUC integrates, in
decreasing-threshold order, the first being VPR-Bench's appended end point (R=0, P=1, threshold null),
one more per distinct best-match score (so at most n_query + 1); point i accepts the queries whose best
score is >= ``threshold[i]`` (pick an operating point from it); ``auc == trapezoid(precision, recall)``.
With ``per_query=True`` each result also has ``per_query``: one row per query (:func:`per_query_rows`).
``hbvpr.fileio.json_text`` writes results with these lists on one line.
"""

from __future__ import annotations

import threading
import time
import warnings
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ..settings import split_list as _split
from ..settings import updated
from . import datasets as dsmod
from .cache import DescriptorCache
from .config import EvaluateConfig
from .describers import base, registry
from .extract import extract, measure_describe_ms
from .matching import _Similarity, match, pack_signs
from .metrics import RECALL_NS, compute_metrics
from .precomputed import evaluate_precomputed, load_similarity
from .results import make_result, per_query_rows, pr_curve_points, result_label, weights_of
from .scoring import Scoring, is_identity, save_final, sequence_step
from .report.evaluation import evaluation_run

# the result helpers and the similarity reader live in their own modules; importable from here as before
__all__ = ["evaluate", "load_similarity", "per_query_rows", "pr_curve_points", "result_label", "weights_of"]


def _resolve_datasets(config: EvaluateConfig) -> list[dsmod.Dataset]:
    c = config
    names = _split(c.dataset)
    sources = sum([bool(names), c.ref is not None or c.query is not None, c.vprbench is not None])
    if sources != 1:
        raise ConfigError("give exactly one image source: dataset NAME, ref DIR + query DIR, or vprbench DIR",
                          "dataset", "ref", "query", "vprbench")
    if names:
        if any(v is not None for v in (c.gt, c.tolerance, c.gt_meters, c.gt_positions)):
            raise ConfigError("gt/tolerance/gt_meters/gt_positions apply to ref/query (built-in datasets carry "
                              "their ground truth)", "gt", "tolerance", "gt_meters", "gt_positions", "ref", "query")
        return [dsmod.load_dataset(n) for n in names]
    if c.vprbench is not None:
        return [dsmod.vprbench_dataset(c.vprbench)]
    if c.ref is None or c.query is None:
        raise ConfigError("ref and query must be given together", "ref", "query")
    from .sources.frames_folder import folders_of_sources

    ref, query, gt_positions = folders_of_sources(c)
    return [dsmod.custom_dataset(ref, query, tolerance=c.tolerance, gt=c.gt, gt_meters=c.gt_meters,
                                 gt_positions=gt_positions, name=f"{Path(c.query).name}->{Path(c.ref).name}")]


class _WarmUp:
    """Run ``describer.warm_up()`` (if it declares the hook) in a background thread; ``wait()`` joins it.

    Loading compiled kernels takes ~1 s for an engine model; overlapped with the cache reads or the
    extraction it is off the critical path. Errors are ignored here: the timed calls repeat the work
    and raise them.
    """

    def __init__(self, describer):
        self._describer = describer if base.has_hook(describer, "warm_up") else None
        self._thread = None

    def start(self) -> None:
        """Start the warm-up thread (once; later calls do nothing)."""
        if self._thread is None and self._describer is not None:
            self._thread = threading.Thread(target=self._run, args=(self._describer,), name="hbvpr-warm-up",
                                            daemon=True)
            self._thread.start()

    @staticmethod
    def _run(describer) -> None:
        try:
            base.warm_up(describer)
        except Exception:  # noqa: BLE001 - re-raised by the real call (see class docstring)
            pass

    def wait(self) -> None:
        """Block until the warm-up has finished (start it first if needed)."""
        self.start()
        if self._thread is not None:
            self._thread.join()


def _evaluate_one(describer, kind, ds: dsmod.Dataset, config: EvaluateConfig, cache: DescriptorCache | None,
                  warm_up: _WarmUp | None = None, scoring: Scoring | None = None):
    scoring = scoring or Scoring()
    t0 = time.perf_counter()
    common = dict(batch_size=config.batch_size, threads=config.threads, skip_bad_images=config.skip_bad_images,
                  cache=cache, progress=config.progress)
    keys = {}
    if cache is not None:  # before the warm-up competes for the GIL (it is mostly Python; the keys too)
        describer_key = describer.cache_key()
        keys = {"ref": cache.key(describer_key, ds.ref_paths), "query": cache.key(describer_key, ds.query_paths)}
    if warm_up is not None:
        warm_up.start()
    try:
        # a new reference entry is written to the cache while the queries are described
        ref = extract(describer, ds.ref_paths, label=f"{describer.name} {ds.name} ref",
                      store_in_background=True, key=keys.get("ref"), **common)
        qry = extract(describer, ds.query_paths, label=f"{describer.name} {ds.name} query",
                      store_in_background=True, key=keys.get("query"), **common)
        return _match_and_score(describer, kind, ds, (ref, qry), t0, config, warm_up=warm_up, cache=cache,
                                scoring=scoring)
    finally:
        if cache is not None:
            cache.flush()


def _matching_inputs(describer, ref, qry, binary: bool):
    """Return (query, reference descriptors, metric, n_bits, mode, bytes per image) for one method.

    The describer's own matcher when it declares one (CoHOG, SeqSLAM); else Hamming on the packed sign
    bits (``binary``: uint8 [N, ceil(D / 8)], ``n_bits`` = D) or cosine on float32 [N, D].
    """
    own = base.own_similarity(describer)
    if own is not None:
        return qry.descriptors, ref.descriptors, own, None, "describer", int(ref.descriptors[0].nbytes)
    if not binary:
        return qry.descriptors, ref.descriptors, "cosine", None, "cosine", int(ref.descriptors.shape[1] * 4)
    q_desc, r_desc = pack_signs(qry.descriptors), pack_signs(ref.descriptors)
    if not r_desc.any() or not np.any(r_desc != r_desc[:1]):
        warnings.warn(f"hbvpr: --binary: the sign bits of {describer.name} are the same for every reference "
                      "(non-negative descriptors?), so Hamming matching cannot tell places apart", stacklevel=3)
    return q_desc, r_desc, "hamming", ref.descriptors.shape[1], "hamming", int(r_desc.shape[1])


def _match_and_score(describer, kind, ds, extractions, t0, config: EvaluateConfig, *, warm_up, cache,
                     scoring: Scoring):
    ref, qry = extractions
    skipped = ref.bad_files + qry.bad_files
    gt = ds.gt.subset(qry.keep, ref.keep) if skipped else ds.gt
    q_desc, r_desc, metric, n_bits, mode, bytes_per_image = _matching_inputs(describer, ref, qry, config.binary)
    # the warm-up and a new query entry's cache write run while the lists are matched
    m = match(q_desc, r_desc, metric=metric, n_bits=n_bits, matcher=config.matcher, k=max(RECALL_NS),
              threads=config.threads)
    cfg = scoring.config_for(describer)
    if not is_identity(cfg):  # sequence_s on a quiet process, like T_i: warm-up and cache writes done first
        if warm_up is not None:
            warm_up.wait()
        if cache is not None:
            cache.flush()
    blocks = None if is_identity(cfg) or m.similarity is not None or config.matcher.startswith("faiss") else \
        _Similarity(q_desc, r_desc, metric, n_bits)
    m, final, seq_s = sequence_step(m, cfg, gt, block_source=blocks, what=f"{ds.name} ground truth")
    metrics = compute_metrics(m.best_index, m.best_score, gt, similarity=final, topk_index=m.topk_index,
                              recall_denominator=config.recall_denominator)
    saved = save_final(scoring, final, ds.name, describer.name)
    extra = {"report": evaluation_run(m, final, gt, metrics, ds, (ref, qry))} if config.report else {}  # --report
    if config.plot_dir is not None and final is not None:
        from .plots import similarity_figure

        similarity_figure(final, gt, config.plot_dir, ds.name, describer.name, cfg)
    del final
    # T_i on a quiet process: after the warm-up and the cache writes (their checksum and copy would take a
    # core); dense matching leaves no BLAS threads spinning (matching.dense_similarity)
    if warm_up is not None:
        warm_up.wait()
    if cache is not None:
        cache.flush()
    # T_i at 1 thread by default: a 1-thread replica of an engine describer (same weights, same descriptors)
    timer = (base.replicas(describer, 1) or [describer])[0] if config.ti_threads == "1" else describer
    describe_ms = measure_describe_ms(timer, [p for p, k in zip(ds.query_paths, qry.keep) if k])
    res = make_result(describer.name, kind, ds.name, int(ref.keep.sum()), int(qry.keep.sum()), metrics,
                  describe_ms=describe_ms, ti_threads=config.ti_threads, total_s=time.perf_counter() - t0,
                  match_s=m.match_s, similarity=mode, bytes_per_image=bytes_per_image, descriptor_dim=int(ref.descriptors.shape[1]),
                  gt_rule=ds.gt_rule, skipped_images=skipped, cache_hit=bool(ref.cache_hit and qry.cache_hit),
                  sequence=None if cfg is None else cfg.as_dict(), sequence_s=seq_s, similarity_file=saved,
                  weights=weights_of(describer, kind), **extra)
    if config.per_query:
        res["per_query"] = per_query_rows([p.name for p, k in zip(ds.query_paths, qry.keep) if k],
                                          [p.name for p, k in zip(ds.ref_paths, ref.keep) if k],
                                          m.best_index, m.best_score, metrics, gt)
    return res, metrics


def evaluate(methods=None, dataset=None, config: EvaluateConfig | None = None, **settings) -> list[dict]:
    """Evaluate methods on datasets (or precomputed scores); return one result dict per (dataset, method).

    ``methods``: names (``"HB12-FN"``, comma-separated allowed), model paths, or Describer objects.
    Image source: ``dataset`` (built-in names), ``ref``/``query`` with ``tolerance``, ``gt`` or ``gt_meters``
    (positions from ``gt_positions`` CSV or UTM file names), or ``vprbench``; or ``similarity`` (a
    [n_query, n_ref] score file) with ``gt``. Every setting is a field of :class:`EvaluateConfig`: pass
    ``config``, or the fields as keywords (``evaluate(["HB12-FN"], "nordland_sample", binary=True)``),
    which update ``config`` (default: ``EvaluateConfig()``).
    """
    given = {k: v for k, v in (("methods", methods), ("dataset", dataset)) if v is not None}
    config = updated(config or EvaluateConfig(), {**given, **settings}, "evaluate")
    config.check()
    if config.similarity is not None:
        res, met = _evaluate_scores(config)
        curves = {res["dataset"]: [(result_label(res), met.curve, met.auc)]}
        results = [res]
    else:
        results, curves = _evaluate_methods(config)
    if config.plot_dir is not None:
        from .plots import plot_pr_curves

        plot_pr_curves(curves, config.plot_dir)
    return results


def _evaluate_scores(config: EvaluateConfig):
    """Return (result, metrics) of a precomputed similarity file (``config.similarity``)."""
    c = config
    method_list = _split(c.methods)
    if c.ref is not None or c.query is not None or c.vprbench is not None:
        raise ConfigError("similarity replaces the images: do not combine it with ref/query/vprbench",
                          "similarity", "ref", "query", "vprbench")
    if len(method_list) > 1 or (method_list and not isinstance(method_list[0], str)):
        raise ConfigError("similarity takes at most one methods entry (the name to report)", "similarity",
                          "methods")
    names = _split(c.dataset)
    if len(names) > 1:
        raise ConfigError("similarity takes at most one dataset entry (the name to report)", "similarity",
                          "dataset")
    return evaluate_precomputed(c.similarity, c.gt, method_list[0] if method_list else None,
                                 names[0] if names else None, c.recall_denominator,
                                 Scoring(c.sequence_config(), c.save_similarity, 1), c.per_query)


def _evaluate_methods(config: EvaluateConfig) -> tuple[list[dict], dict[str, list]]:
    """Return (results, PR curves per dataset) of every method on every dataset of ``config``."""
    c = config
    method_list = _split(c.methods)
    if not method_list:
        raise ConfigError("methods is empty: give at least one (e.g. HB12-FN)", "methods")
    data = _resolve_datasets(c)
    cache = DescriptorCache() if c.use_cache else None
    describers = []  # (describer, kind, warm-up)
    for m in method_list:
        if isinstance(m, (str, Path)):
            d = registry.get_describer(str(m), run_wide=True, weights=c.weights, threads=c.threads,
                                       allow_random_weights=c.allow_random_weights, seqslam_size=c.seqslam_size)
            describers.append((d, registry.method_kind(str(m)), _WarmUp(d)))
        else:
            describers.append((base.check_describer(m), m.kind, _WarmUp(m)))
    if c.seqslam_size is not None and not any(base.has_hook(d, "default_sequence") and d.name == "SeqSLAM"
                                              for d, _, _ in describers):
        raise ConfigError("seqslam_size applies to method SeqSLAM only, which is not in methods",
                          "seqslam_size", "methods")
    results: list[dict] = []
    curves: dict[str, list] = {}
    scoring = Scoring(c.sequence_config(), c.save_similarity, len(data) * len(describers))
    for ds in data:
        for d, kind, warm in describers:
            res, met = _evaluate_one(d, kind, ds, c, cache, warm_up=warm, scoring=scoring)
            results.append(res)
            curves.setdefault(ds.name, []).append((result_label(res), met.curve, met.auc))
    return results, curves
