"""HTML reports (``--report DIR`` of ``evaluate``, ``map query``, ``loop``): static pages that open offline.

``DIR/index.html`` with ``data.js``, ``report.css``, ``report.js``, figures and ``thumbs/`` beside it:
- ``queries.py``: one row per query (top-k references, ground truth, correct/wrong) for evaluate and map query;
- ``evaluation.py``: the evaluation's hook (``evaluation_run``) and ``write_evaluate_report``;
- ``loop.py``: the loop-closure page (decision timeline, trajectory, table of loop events);
- ``thumbs.py`` (thumbnails through ``imagefile``/``fileio``), ``page.py`` (HTML, data, assets),
  ``svg.py`` (inline SVG figures), ``matrix.py`` (the similarity matrix PNG).
Maps-specific data reaches this package as plain arrays (``maps/report.py`` converts them).
"""

from .evaluation import evaluation_run, write_evaluate_report
from .queries import QueryRun, write_query_report
from .thumbs import ThumbWriter, capture

__all__ = ["QueryRun", "ThumbWriter", "capture", "evaluation_run", "write_evaluate_report", "write_query_report"]
