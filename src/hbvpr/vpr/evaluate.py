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
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import arrayio
from ..errors import ConfigError, HbvprError
from ..settings import split_list as _split
from ..fileio import atomic_write
from ..settings import updated
from . import datasets as dsmod
from . import groundtruth as gtmod
from .cache import DescriptorCache
from .config import EvaluateConfig
from .describers import base, registry
from .extract import extract, measure_describe_ms
from .matching import _Similarity, match, matches_from_similarity, pack_signs
from .metrics import RECALL_NS, compute_metrics
from .report.evaluation import evaluation_run


def load_similarity(path) -> np.ndarray:
    """Load a precomputed similarity [n_query, n_ref] from .npy, .npz (key ``similarity`` or sole array) or .csv."""
    path = Path(path)
    if not path.is_file():
        raise HbvprError(f"similarity file not found: {path}")
    try:
        if path.suffix.lower() == ".npy":
            s = arrayio.memmap_npy(path, "similarity")  # large score files are read in blocks
        elif path.suffix.lower() == ".npz":
            with arrayio.NpzArchive(path, "similarity") as z:
                if "similarity" in z.files:
                    s = z.read("similarity")
                elif len(z.files) == 1:
                    s = z.read(z.files[0])
                else:
                    raise HbvprError(f"similarity {path}: no 'similarity' array (found {z.listing()})")
        elif path.suffix.lower() in (".csv", ".txt"):
            s = np.loadtxt(path, delimiter=",", ndmin=2)
        else:
            raise HbvprError(f"similarity {path}: unknown format (use .npy, .npz or .csv)")
    except (OSError, ValueError) as exc:
        raise HbvprError(f"cannot read similarity {path}: {exc}") from None
    if s.ndim != 2 or s.dtype.kind not in "fiu":
        raise HbvprError(f"similarity {path} must be a numeric 2-D array [n_query, n_ref], got {s.dtype} {s.shape}")
    return s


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


@dataclass
class Scoring:
    """What happens after single-image matching: the sequence step and where the final matrix is saved.

    ``sequence``: a ``SequenceConfig`` for every method, or None (then a describer's own
    ``default_sequence`` hook, e.g. SeqSLAM's, applies); ``save_similarity``: a ``.npy`` path (one result) or
    the name template ``STEM.<dataset>.<method>.npy`` (several); ``n_outputs``: results in this run.
    """

    sequence: object = None
    save_similarity: Path | None = None
    n_outputs: int = 1

    def config_for(self, describer=None):
        """Return the sequence step for a describer (None: single-image scores)."""
        if self.sequence is not None or describer is None:
            return self.sequence
        return base.default_sequence(describer)

    def save_path(self, dataset: str, method: str) -> Path | None:
        """Return the file for one result's final similarity (None: not saved)."""
        if self.save_similarity is None:
            return None
        p = Path(self.save_similarity)
        if self.n_outputs == 1:
            return p
        safe = [("".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in part)) for part in (dataset, method)]
        return p.with_name(f"{p.stem}.{safe[0]}.{safe[1]}{p.suffix}")


def _is_identity(cfg) -> bool:
    return cfg is None or (cfg.length == 1 and cfg.contrast is None)


def _sequence_step(m, cfg, gt, *, block_source=None, what: str = "ground truth"):
    """Return (matches, final similarity or None, sequence_s) after the sequence step ``cfg``.

    ``m``: single-image ``Matches``; the dense matrix is ``m.similarity`` (or, for the blocked matcher,
    ``block_source``, a ``_Similarity`` whose tiles are computed again). The identity step (length 1, no
    contrast) returns ``m`` unchanged, so its numbers equal the single-image ones exactly.
    """
    if _is_identity(cfg):
        return m, m.similarity, (None if cfg is None else 0.0)
    from .sequence import apply_sequence, check_route_order, sequence_matches_blocked, warm_up

    check_route_order(gt, max_velocity=max(cfg.velocities), what=what)
    warm_up()  # kernels loaded before the clock starts (sequence_s times the step, as T_i times warm calls)
    t0 = time.perf_counter()
    if m.similarity is not None:
        out = matches_from_similarity(apply_sequence(m.similarity, cfg))
    elif block_source is not None:
        out = sequence_matches_blocked(block_source.block, block_source.n_query, block_source.n_ref, cfg,
                                       k=max(RECALL_NS))
    else:
        raise ConfigError("sequence needs the dense or blocked matcher (faiss returns no similarity rows)",
                          "sequence", "matcher")
    out.match_s = m.match_s
    return out, out.similarity, time.perf_counter() - t0


def _save_final(scoring: Scoring, similarity, dataset: str, method: str) -> str | None:
    path = scoring.save_path(dataset, method)
    if path is None:
        return None
    if similarity is None:
        raise ConfigError("save_similarity needs the dense matrix, but this map is matched in blocks (use "
                          "matcher dense if it fits in memory)", "save_similarity", "matcher")
    with atomic_write(path, "similarity file") as f:
        np.save(f, np.ascontiguousarray(similarity), allow_pickle=False)
    return str(path)


def pr_curve_points(curve) -> dict:
    """Return {"recall": [0, R_1, ...], "precision": [1, P_1, ...]} (floats) of a metrics ``PrCurve``.

    The (R=0, P=1) end point first, then one point per distinct best score, decreasing threshold.
    """
    return {"recall": [0.0] + [float(v) for v in curve.recall],
            "precision": [1.0] + [float(v) for v in curve.precision],
            "threshold": [None] + [float(v) for v in curve.thresholds]}


def per_query_rows(query_names, ref_names, best_index, best_score, metrics, gt) -> list[dict]:
    """Return one dict per query: its best reference, score, correctness and first correct rank.

    Keys: ``query``, ``query_index``, ``best_ref``, ``best_ref_index``, ``score`` (the best-match
    similarity), ``correct``, ``first_correct_rank`` (1 = the best match is correct; None when the query
    has no correct reference, or none among the kept top-k), ``n_correct_refs`` (its ground-truth size).
    """
    n_correct = np.diff(gt.indptr)
    rows = []
    for q, (b, score) in enumerate(zip(np.asarray(best_index), np.asarray(best_score, np.float64))):
        rank = int(metrics.first_correct_rank[q])
        rows.append({"query": query_names[q], "query_index": q, "best_ref": ref_names[int(b)],
                     "best_ref_index": int(b), "score": float(score), "correct": bool(metrics.correct[q]),
                     "first_correct_rank": rank + 1 if rank >= 0 else None, "n_correct_refs": int(n_correct[q])})
    return rows


def weights_of(describer, kind: str) -> str | None:
    """Return ``"random"`` (the describer's cache key says ``random_weights``), ``"pretrained"``, or None.

    None for methods without learned weights (trainless baselines, precomputed scores).
    """
    if describer.cache_key().get("random_weights"):
        return "random"
    return "pretrained" if kind in ("BNN", "CNN") else None


def result_label(result: dict) -> str:
    """Return a result's display name: the method, ``(binary)`` for Hamming, ``(random weights)``.

    Every table, plot and report shows results by this label, so accuracy computed with random weights
    is never shown without the mark.
    """
    label = result["method"]
    if result.get("similarity") == "hamming":
        label += " (binary)"
    if result.get("weights") == "random":
        label += " (random weights)"
    return label


def _result(method: str, kind: str, dataset: str, n_ref: int, n_query: int, metrics, **extra) -> dict:
    out = {"method": method, "type": kind, "dataset": dataset, "n_ref": n_ref, "n_query": n_query}
    out.update(metrics.as_dict())
    out.update(extra)
    out["pr_curve"] = pr_curve_points(metrics.curve)
    return out


def _evaluate_precomputed(similarity, gt, method, dataset, recall_denominator, scoring: Scoring,
                          per_query=False):
    t0 = time.perf_counter()
    s = load_similarity(similarity)
    if gt is None:
        raise ConfigError("similarity needs gt FILE (ground truth for its [n_query, n_ref] scores)",
                          "similarity", "gt")
    n_q, n_r = s.shape
    truth = gtmod.load_gt_file(gt, [str(i) for i in range(n_q)], [str(i) for i in range(n_r)])
    truth.check_shape(n_q, n_r, str(gt))
    cfg = scoring.config_for()
    m, final, seq_s = _sequence_step(matches_from_similarity(s), cfg, truth, what=f"ground truth {gt}")
    metrics = compute_metrics(m.best_index, m.best_score, truth, similarity=final,
                              recall_denominator=recall_denominator)
    name = method or Path(similarity).stem
    ds_name = dataset or Path(similarity).parent.name or "custom"
    saved = _save_final(scoring, final, ds_name, name)
    res = _result(name, "precomputed", ds_name, n_r, n_q, metrics,
                  describe_ms=None, total_s=time.perf_counter() - t0, match_s=0.0, similarity="precomputed",
                  gt_rule=f"ground truth {gt}", sequence=None if cfg is None else cfg.as_dict(), sequence_s=seq_s,
                  similarity_file=saved)
    if per_query:
        res["per_query"] = per_query_rows([str(i) for i in range(n_q)], [str(i) for i in range(n_r)],
                                          m.best_index, m.best_score, metrics, truth)
    return res, metrics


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


def _match_and_score(describer, kind, ds, extractions, t0, config: EvaluateConfig, *, warm_up, cache,
                     scoring: Scoring):
    ref, qry = extractions
    skipped = ref.bad_files + qry.bad_files
    gt = ds.gt.subset(qry.keep, ref.keep) if skipped else ds.gt
    own = base.own_similarity(describer)
    if own is not None:
        metric, n_bits, mode = own, None, "describer"
        q_desc, r_desc = qry.descriptors, ref.descriptors
        bytes_per_image = int(r_desc[0].nbytes)
    elif config.binary:
        n_bits = ref.descriptors.shape[1]
        q_desc, r_desc = pack_signs(qry.descriptors), pack_signs(ref.descriptors)
        metric, mode = "hamming", "hamming"
        if not r_desc.any() or not np.any(r_desc != r_desc[:1]):
            warnings.warn(f"hbvpr: --binary: the sign bits of {describer.name} are the same for every reference "
                          "(non-negative descriptors?), so Hamming matching cannot tell places apart", stacklevel=2)
        bytes_per_image = int(r_desc.shape[1])
    else:
        metric, n_bits, mode = "cosine", None, "cosine"
        q_desc, r_desc = qry.descriptors, ref.descriptors
        bytes_per_image = int(ref.descriptors.shape[1] * 4)
    # the warm-up and a new query entry's cache write run while the lists are matched
    m = match(q_desc, r_desc, metric=metric, n_bits=n_bits, matcher=config.matcher, k=max(RECALL_NS),
              threads=config.threads)
    cfg = scoring.config_for(describer)
    if not _is_identity(cfg):  # sequence_s on a quiet process, like T_i: warm-up and cache writes done first
        if warm_up is not None:
            warm_up.wait()
        if cache is not None:
            cache.flush()
    blocks = None if _is_identity(cfg) or m.similarity is not None or config.matcher.startswith("faiss") else \
        _Similarity(q_desc, r_desc, metric, n_bits)
    m, final, seq_s = _sequence_step(m, cfg, gt, block_source=blocks, what=f"{ds.name} ground truth")
    metrics = compute_metrics(m.best_index, m.best_score, gt, similarity=final, topk_index=m.topk_index,
                              recall_denominator=config.recall_denominator)
    saved = _save_final(scoring, final, ds.name, describer.name)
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
    res = _result(describer.name, kind, ds.name, int(ref.keep.sum()), int(qry.keep.sum()), metrics,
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
    return _evaluate_precomputed(c.similarity, c.gt, method_list[0] if method_list else None,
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
            d = registry.get_describer(str(m), weights=c.weights, allow_random_weights=c.allow_random_weights,
                                       threads=c.threads, seqslam_size=c.seqslam_size)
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
