"""The page of a report: ``DIR/index.html`` + ``data.js`` (the rows) + ``report.css`` / ``report.js``.

The HTML holds the summary and the figures (written here, every user-provided string escaped with
``svg.esc``), the filter controls and an empty table; ``report.js`` draws the rows from ``data.js``
(``window.HBVPR_REPORT = {...}``), ``PAGE_SIZE`` rows a page, with text set through the DOM (never parsed
as HTML). Everything is a local file next to ``index.html``: the page opens from ``file://`` without a
server or network. Every file goes through ``hbvpr.fileio.write_bytes`` (atomic).
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

from ...fileio import make_folder, write_bytes
from .svg import esc

PAGE_SIZE = 200  # rows a page: measured, a 500-row page took 2-3x as long to lay out and show
ASSETS = ("report.css", "report.js")


def prepare_dir(out_dir) -> Path:
    """Create the report folder (and parents); HbvprError naming ``--report`` if it cannot be made."""
    return make_folder(out_dir, "--report folder")


def data_script(data: dict) -> str:
    """Return ``data.js``: ``window.HBVPR_REPORT = <data as JSON>;`` (ASCII; ``<`` written as ``\\u003c``)."""
    text = json.dumps(data, ensure_ascii=True, allow_nan=False, separators=(",", ":"))
    return "window.HBVPR_REPORT = " + text.replace("<", "\\u003c") + ";\n"


def controls_html(methods: list[str], has_truth: bool) -> str:
    """Return the filter bar: "wrong only" (disabled without ground truth), the method menu (several), pager."""
    parts = [f'<label><input type="checkbox" id="wrong-only"{"" if has_truth else " disabled"}> wrong only</label>']
    if len(methods) > 1:
        opts = "".join(f'<option value="{esc(m)}">{esc(m)}</option>' for m in methods)
        parts.append(f'<label>method <select id="method"><option value="all">all</option>{opts}</select></label>')
    parts.append('<span class="pager"><button id="prev" type="button">&laquo; previous</button>'
                 '<span id="pageinfo"></span><button id="next" type="button">next &raquo;</button></span>')
    return '<div class="controls">' + "".join(parts) + "</div>"


def table_html(columns: list[str]) -> str:
    """Return the rows table: a header of ``columns`` and the empty ``<tbody id="rows">`` report.js fills."""
    head = "".join(f"<th>{esc(c)}</th>" for c in columns)
    return (f'<table class="rows"><thead><tr>{head}</tr></thead><tbody id="rows"></tbody></table>'
            '<noscript><p>The rows are drawn by report.js: allow JavaScript for this local page.</p></noscript>')


def write_page(out_dir, title: str, body_html: str, data: dict) -> Path:
    """Write ``index.html`` (``body_html`` already escaped), ``data.js`` and the assets; return index.html."""
    out = Path(out_dir)
    for name in ASSETS:
        write_bytes(out / name, resources.files(__package__).joinpath("assets", name).read_bytes(), "report asset")
    write_bytes(out / "data.js", data_script({**data, "pageSize": PAGE_SIZE}).encode(), "report data")
    page = ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{esc(title)}</title><link rel=\"stylesheet\" href=\"report.css\"></head>\n<body>\n"
            f"<h1>{esc(title)}</h1>\n{body_html}\n"
            "<script src=\"data.js\"></script><script src=\"report.js\"></script>\n</body></html>\n")
    return write_bytes(out / "index.html", page.encode("utf-8"), "report page")


def summary_table(columns: list[str], rows: list[list]) -> str:
    """Return a ``<table class="summary">`` of plain values (escaped)."""
    head = "".join(f"<th>{esc(c)}</th>" for c in columns)
    body = "".join("<tr>" + "".join(f"<td>{esc(v)}</td>" for v in row) + "</tr>" for row in rows)
    return f'<table class="summary"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def page_bytes(out_dir) -> int:
    """Return the total size in bytes of the report folder's files (thumbnails included)."""
    return sum(p.stat().st_size for p in Path(out_dir).rglob("*") if p.is_file())
