"""`hbvpr data [list|fetch NAME]`: which datasets are installed, their ground-truth rule, where to get them."""

from __future__ import annotations

from .. import downloads, paths
from ._options import add_fetch_arguments


def add_parser(sub):
    p = sub.add_parser("data", help="list the built-in datasets (installed?, ground truth, source), or fetch one",
                       description="Show which built-in datasets are installed under $HBVPR_DATA, the ground-truth "
                                   "rule of each, and where to get the others; `hbvpr data fetch nordland_sample` "
                                   "downloads the paper's sample (sha256-checked).")
    dsub = p.add_subparsers(dest="data_command", metavar="{list,fetch}")
    dsub.add_parser("list", help="show the datasets (the default)",
                    description="Show the built-in datasets under $HBVPR_DATA.").set_defaults(func=run_list)
    fetch = dsub.add_parser("fetch", help="download a dataset hbvpr can fetch (nordland_sample)",
                            description="Download nordland_sample (86 summer + 33 winter frames) from "
                                        "bferrarini/Half-Binary-Depthwise-Separable-Module into $HBVPR_DATA, "
                                        "verifying each file's sha256.")
    add_fetch_arguments(fetch, f"default: {','.join(downloads.FETCHABLE_DATASETS)}")
    fetch.set_defaults(func=run_fetch)
    p.set_defaults(func=run_list)
    return p


def run_list(args) -> int:
    from ..vpr.datasets import dataset_status

    print(f"datasets under {paths.data_dir()} ($HBVPR_DATA):")
    rows = dataset_status()
    width = max(len(r["name"]) for r in rows)
    for r in rows:
        mark = "installed" if r["installed"] else "missing  "
        print(f"  {r['name']:<{width}}  {mark}  correct: {r['gt_rule']}")
        if r["ref"]:
            print(f"  {'':<{width}}  {'':9}  folders: {r['ref']} -> {r['query']}")
        if not r["installed"]:
            print(f"  {'':<{width}}  {'':9}  get it: {r['get']}")
    print("any folder pair: hbvpr evaluate --ref DIR --query DIR (--tolerance N | --gt FILE | --gt-meters M)")
    return 0


def run_fetch(args) -> int:
    from ..errors import HbvprError
    from ..vpr.datasets import DATASETS

    mirror = downloads.mirror_folder(args.mirror, "data") if args.mirror else downloads.mirror_from_env("data")
    names = args.names or list(downloads.FETCHABLE_DATASETS)
    for name in names:
        spec = DATASETS.get(name)
        if spec is not None and name not in downloads.FETCHABLE_DATASETS:  # a built-in dataset hbvpr cannot fetch
            raise HbvprError(f"dataset {name!r} is not fetched by hbvpr: get it from {spec.source} and put it at "
                             f"{paths.data_dir() / spec.ref} and {paths.data_dir() / spec.query}")
    for name in names:
        counts = downloads.fetch_dataset(name, mirror=mirror, progress=not args.quiet)
        print(f"{name}: {counts['fetched']} files fetched from {mirror or 'the HB-DS repository'} and verified, "
              f"{counts['present']} already present (sha256 ok) in {paths.data_dir() / name}")
    return 0
