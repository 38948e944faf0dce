"""What follows single-image matching in ``hbvpr.evaluate``: the sequence step and the saved final matrix.

``Scoring`` says which sequence step applies (the run's, else a describer's own ``default_sequence``) and
where the final ``[n_query, n_ref]`` similarity is written; :func:`sequence_step` applies the step to a
``Matches`` (dense or blocked); :func:`save_final` writes the matrix the metrics were computed from.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ..fileio import atomic_write
from .describers import base
from .matching import matches_from_similarity
from .metrics import RECALL_NS

__all__ = ["Scoring", "is_identity", "save_final", "sequence_step"]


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


def is_identity(cfg) -> bool:
    """Return whether ``cfg`` leaves single-image scores unchanged (None, or length 1 without contrast)."""
    return cfg is None or (cfg.length == 1 and cfg.contrast is None)


def sequence_step(m, cfg, gt, *, block_source=None, what: str = "ground truth"):
    """Return (matches, final similarity or None, sequence_s) after the sequence step ``cfg``.

    ``m``: single-image ``Matches``; the dense matrix is ``m.similarity`` (or, for the blocked matcher,
    ``block_source``, a ``_Similarity`` whose tiles are computed again). The identity step (length 1, no
    contrast) returns ``m`` unchanged, so its numbers equal the single-image ones exactly.
    """
    if is_identity(cfg):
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


def save_final(scoring: Scoring, similarity, dataset: str, method: str) -> str | None:
    """Write one result's final similarity where ``scoring`` says (atomic ``.npy``); return its path or None."""
    path = scoring.save_path(dataset, method)
    if path is None:
        return None
    if similarity is None:
        raise ConfigError("save_similarity needs the dense matrix, but this map is matched in blocks (use "
                          "matcher dense if it fits in memory)", "save_similarity", "matcher")
    with atomic_write(path, "similarity file") as f:
        np.save(f, np.ascontiguousarray(similarity), allow_pickle=False)
    return str(path)
