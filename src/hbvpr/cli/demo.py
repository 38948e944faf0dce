"""`hbvpr demo`: the main job of `make demo` -- evaluate every method on nordland_sample, then Table II.

Runs ``hbvpr evaluate`` (the same function) on the Nordland summer/winter sample with the paper's
BNNs (HB12-FN, FloppyNet) and every trainless baseline, prints the paper's Table I layout, and then
the complexity accounting of the seven pretrained networks (paper Table II). The CNN references
(VGG16, AlexNet, CALC) need user-supplied weights (``hbvpr evaluate --method VGG16 --weights FILE``)
and are listed as skipped rather than run with random weights.

Before evaluating, the demo installs what it needs and does not find: the paper's model files into
``$HBVPR_MODELS`` and ``nordland_sample`` into ``$HBVPR_DATA``, from the authors' repositories (or the
mirror ``$HBVPR_MIRROR``), sha256-checked (``hbvpr.downloads``); ``--no-fetch`` turns this off.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..catalog import paper_model_names
from ..settings import option, split_list
from ..vpr.describers.registry import demo_methods
from ._options import add_config_options, config_from_args

DEMO_METHODS, NEEDS_WEIGHTS = demo_methods()  # from the one method table (``MethodSpec.demo``, kind CNN)


@dataclass(frozen=True)
class DemoConfig:
    """``hbvpr demo``: the dataset, the methods (default: the table's demo methods) and what to run."""

    dataset: str = option("nordland_sample", "built-in dataset")
    methods: tuple = option((), "methods, repeatable or comma-separated", flag="--method", short="-m",
                            action="append", metavar="NAME", aliases=("--methods",),
                            default_text=",".join(DEMO_METHODS))
    complexity_only: bool = option(False, "print only the complexity table")
    fetch: bool = option(True, "do not download missing model files or nordland_sample", flag="--no-fetch",
                         negate=True, default_text="fetch them, sha256-checked, from the authors' repositories "
                                                   "or $HBVPR_MIRROR")


def add_parser(sub):
    p = sub.add_parser("demo", help="evaluate the paper's methods on nordland_sample and print Table II",
                       description="The main job of `make demo`: fetch what is missing (the authors' models, "
                                   "nordland_sample; sha256-checked), evaluate the paper's BNNs and trainless "
                                   "baselines on nordland_sample (paper Table I layout), then print the "
                                   "first-stage complexity of the seven networks (paper Table II).")
    add_config_options(p, DemoConfig)
    p.set_defaults(func=run)
    return p


def fetch_missing(methods: list[str], dataset: str) -> None:
    """Install the paper models among ``methods`` and a fetchable ``dataset`` that are not found yet."""
    from .. import catalog, downloads, paths
    from ..vpr.datasets import DATASETS

    models = [m for m in methods if catalog.catalog_model(m) is not None and catalog.find_model_file(m) is None]
    if models:
        mirror = downloads.mirror_from_env("models")
        source = mirror or "the authors' GitHub repositories"
        print(f"fetching {', '.join(models)} into {paths.models_dir() / 'lce'} from {source} (sha256-checked)")
        downloads.fetch_models(models, mirror=mirror)
    spec = DATASETS.get(dataset)
    if spec is not None and dataset in downloads.FETCHABLE_DATASETS and not (
            (paths.data_dir() / spec.ref).is_dir() and (paths.data_dir() / spec.query).is_dir()):
        mirror = downloads.mirror_from_env("data")
        print(f"fetching {dataset} into {paths.data_dir()} from {mirror or 'the HB-DS repository'} (sha256-checked)")
        downloads.fetch_dataset(dataset, mirror=mirror)


def run(args) -> int:
    from ..models.complexity import complexity_of, format_summary_table

    print("hbvpr demo: HB-DS binary networks for visual place recognition (Ferrarini et al., IROS 2022)\n")
    config = config_from_args(DemoConfig, args)
    if not config.complexity_only:
        from ..vpr.evaluate import evaluate
        from .evaluate import format_table

        methods = [str(m) for m in split_list(config.methods or DEMO_METHODS)]
        if config.fetch:
            fetch_missing(methods, config.dataset)
        results = evaluate(methods, config.dataset, progress=False)
        print("Place recognition (paper Table I layout; T_i = median descriptor time per image, batch 1):")
        print(format_table(results))
        print(f"(not run: {', '.join(NEEDS_WEIGHTS)} need pretrained weights: "
              f"hbvpr evaluate --method {NEEDS_WEIGHTS[0]} --weights FILE)\n")
    print(format_summary_table([complexity_of(name) for name in paper_model_names()]))
    return 0
