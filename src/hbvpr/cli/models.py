"""`hbvpr models list|fetch`: which of the authors' model files are installed, and fetch them (sha256-checked)."""

from __future__ import annotations

from .. import catalog, downloads, paths
from ..fileio import sha256_file
from ._options import add_fetch_arguments


def add_parser(sub):
    p = sub.add_parser("models", help="list the installed models, or fetch the authors' files (sha256-checked)",
                       description="List the paper's pretrained networks and where they are installed, or "
                                   "download them from the authors' GitHub repositories into $HBVPR_MODELS/lce/ "
                                   "with sha256 verification.")
    msub = p.add_subparsers(dest="models_command", metavar="{list,fetch}")
    ls = msub.add_parser("list", help="show each model file, where it is and whether its sha256 is the authors'",
                         description="Show the paper's models under $HBVPR_MODELS (search order of "
                                     "hbvpr.catalog) and any other model files there.")
    ls.set_defaults(func=run_list)
    fetch = msub.add_parser("fetch", help="download the authors' model files (default: all seven)",
                            description="Download the paper's models from bferrarini/Half-Binary-Depthwise-"
                                        "Separable-Module and bferrarini/FloppyNet_TRO (pinned commits) into "
                                        "$HBVPR_MODELS/lce/, verifying each sha256; files already present with "
                                        "the right sha256 are kept.")
    add_fetch_arguments(fetch, "HB1-FN ... HB48-FN, FloppyNet (default: all)", " (default: the upstream repositories)")
    fetch.set_defaults(func=run_fetch)
    p.set_defaults(func=run_list)
    return p


def model_rows() -> list[dict]:
    """Return one row per model file: name, status (ok, sha256 differs, missing, not in the catalog), path."""
    rows = []
    for m in catalog.PAPER_MODELS:
        path = catalog.find_model_file(m.name)
        if path is None:
            status = "missing"
        else:
            status = "ok (authors' sha256)" if sha256_file(path) == m.sha256 else "sha256 differs from the authors'"
        rows.append({"name": m.name, "status": status, "path": str(path) if path else "-"})
    root = paths.models_dir()
    known = {r["path"] for r in rows}
    if root.is_dir():
        for path in sorted(p for suffix in catalog.MODEL_SUFFIXES for p in root.rglob(f"*{suffix}")):
            if str(path) not in known:
                rows.append({"name": path.name, "status": "other model file", "path": str(path)})
    return rows


def run_list(args) -> int:
    root = paths.models_dir()
    print(f"models under {root} ($HBVPR_MODELS):")
    rows = model_rows()
    width = max(len(r["name"]) for r in rows)
    swidth = max(len(r["status"]) for r in rows)
    for r in rows:
        print(f"  {r['name']:<{width}}  {r['status']:<{swidth}}  {r['path']}")
    if any(r["status"] == "missing" for r in rows):
        print("fetch the missing ones with: hbvpr models fetch")
    return 0


def run_fetch(args) -> int:
    mirror = downloads.mirror_folder(args.mirror, "models") if args.mirror else downloads.mirror_from_env("models")
    counts = downloads.fetch_models(args.names or None, mirror=mirror, progress=not args.quiet)
    where = mirror or "the authors' repositories"
    print(f"models: {counts['fetched']} fetched from {where} and verified, {counts['present']} already present "
          f"(sha256 ok) in {paths.models_dir() / 'lce'}")
    return 0
