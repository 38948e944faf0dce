"""Metrics of a precomputed similarity file (``hbvpr evaluate --similarity S.npy --gt FILE``).

The scores are read with bounded readers (``.npy`` memory-mapped, ``.npz``, ``.csv``), go through the same
sequence step and metrics as described images, and give one result dict.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .. import arrayio
from ..errors import ConfigError, HbvprError
from . import groundtruth as gtmod
from .matching import matches_from_similarity
from .metrics import compute_metrics
from .results import make_result, per_query_rows
from .scoring import Scoring, save_final, sequence_step

__all__ = ["evaluate_precomputed", "load_similarity"]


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


def evaluate_precomputed(similarity, gt, method, dataset, recall_denominator, scoring: Scoring,
                          per_query=False):
    """Return (result, metrics) of the [n_query, n_ref] scores in file ``similarity`` against ``gt``."""
    t0 = time.perf_counter()
    s = load_similarity(similarity)
    if gt is None:
        raise ConfigError("similarity needs gt FILE (ground truth for its [n_query, n_ref] scores)",
                          "similarity", "gt")
    n_q, n_r = s.shape
    truth = gtmod.load_gt_file(gt, [str(i) for i in range(n_q)], [str(i) for i in range(n_r)])
    truth.check_shape(n_q, n_r, str(gt))
    cfg = scoring.config_for()
    m, final, seq_s = sequence_step(matches_from_similarity(s), cfg, truth, what=f"ground truth {gt}")
    metrics = compute_metrics(m.best_index, m.best_score, truth, similarity=final,
                              recall_denominator=recall_denominator)
    name = method or Path(similarity).stem
    ds_name = dataset or Path(similarity).parent.name or "custom"
    saved = save_final(scoring, final, ds_name, name)
    res = make_result(name, "precomputed", ds_name, n_r, n_q, metrics,
                  describe_ms=None, total_s=time.perf_counter() - t0, match_s=0.0, similarity="precomputed",
                  gt_rule=f"ground truth {gt}", sequence=None if cfg is None else cfg.as_dict(), sequence_s=seq_s,
                  similarity_file=saved)
    if per_query:
        res["per_query"] = per_query_rows([str(i) for i in range(n_q)], [str(i) for i in range(n_r)],
                                          m.best_index, m.best_score, metrics, truth)
    return res, metrics
