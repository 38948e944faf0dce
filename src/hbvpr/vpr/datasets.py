"""Datasets: a reference (map) image list, a query image list and ground truth; built-ins by name.

One :class:`Dataset` class; the built-ins are rows of ``DATASETS`` (folders under ``$HBVPR_DATA`` +
ground-truth rule), resolved by :func:`load_dataset`. GT rules:

- ``frame``: file stems are frame numbers; correct when ``|frame_q - frame_r| <= tolerance``.
- ``index``: images aligned by sorted position; correct when ``|i_q - i_r| <= tolerance``.
- ``vprbench``: the folder's ``ground_truth_new.npy`` (VPR-Bench layout ``ref/``, ``query/``).

``combined`` is the union of the references of ``COMBINED_PARTS`` (concatenated in that order) with
``COMBINED_QUERIES_PER_DATASET`` queries drawn from each part by
``numpy.random.default_rng(COMBINED_SEED).choice(n_query, size, replace=False)`` (sorted; all queries when
a part has fewer), evaluated against the whole union.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import paths
from ..downloads import FETCHABLE_DATASETS
from ..errors import ConfigError, HbvprError, did_you_mean
from . import groundtruth as gtmod
from .images import list_images
from .positions import image_positions


@dataclass
class Dataset:
    """Reference and query image paths plus ground truth [n_query, n_ref]."""

    name: str
    ref_paths: list[Path]
    query_paths: list[Path]
    gt: gtmod.GroundTruth
    gt_rule: str = ""
    info: dict = field(default_factory=dict)

    @property
    def n_ref(self) -> int:
        return len(self.ref_paths)

    @property
    def n_query(self) -> int:
        return len(self.query_paths)

    def subset(self, query_keep: np.ndarray, ref_keep: np.ndarray) -> "Dataset":
        """Return the dataset without the dropped images (bool keep masks), GT re-indexed."""
        query_keep = np.asarray(query_keep, bool)
        ref_keep = np.asarray(ref_keep, bool)
        return Dataset(
            self.name,
            [p for p, k in zip(self.ref_paths, ref_keep) if k],
            [p for p, k in zip(self.query_paths, query_keep) if k],
            self.gt.subset(query_keep, ref_keep),
            self.gt_rule,
            dict(self.info),
        )


@dataclass(frozen=True)
class DatasetSpec:
    """A built-in dataset: folders relative to ``$HBVPR_DATA``, GT rule and where to obtain it."""

    name: str
    ref: str
    query: str
    rule: str  # "frame" | "index" | "vprbench"
    tolerance: int = 0
    source: str = ""


_VPRBENCH = "VPR-Bench (github.com/MubarizZaffar/VPR-Bench, README 'datasets' links)"

DATASETS: dict[str, DatasetSpec] = {
    s.name: s
    for s in [
        DatasetSpec("nordland_sample", "nordland_sample/summer", "nordland_sample/winter", "frame", 5,
                    "the HB-DS repository (bferrarini/Half-Binary-Depthwise-Separable-Module, "
                    "HB-DS/datasets/nordland_sample)"),
        DatasetSpec("nordland_64x32", "nordland_64x32/summer", "nordland_64x32/winter", "index", 1,
                    "TimQuelch/seqslam (datasets/nordland_trimmed)"),
        DatasetSpec("gardens_point", "gardens_point/day_left", "gardens_point/night_right", "index", 2,
                    "the Gardens Point Walking dataset (QUT; also packaged by " + _VPRBENCH + ")"),
        DatasetSpec("sped", "sped/ref", "sped/query", "vprbench", 0, "SPEDTest as packaged by " + _VPRBENCH),
        DatasetSpec("robotcar_seasons", "robotcar_seasons/ref", "robotcar_seasons/query", "vprbench", 0,
                    "Oxford RobotCar Seasons (visuallocalization.net), converted to the VPR-Bench layout"),
        DatasetSpec("nordland", "nordland/summer", "nordland/winter", "index", 5,
                    "the Nordland dataset (NRK, CC BY; e.g. via gmberton/VPR-datasets-downloader), "
                    "1622 summer + 1622 winter frames as in the paper"),
        DatasetSpec("old_city", "old_city/ref", "old_city/query", "vprbench", 0,
                    "the Old City sequences, converted to the VPR-Bench layout"),
    ]
}

COMBINED_PARTS = ("gardens_point", "sped", "robotcar_seasons", "nordland", "old_city")
COMBINED_QUERIES_PER_DATASET = 200
COMBINED_SEED = 2022


def list_datasets() -> list[str]:
    """Return the built-in dataset names (``combined`` last)."""
    return [*DATASETS, "combined"]


def _layout(spec: DatasetSpec, root: Path) -> str:
    lines = [f"{root / spec.ref}/  (reference images)", f"{root / spec.query}/  (query images)"]
    if spec.rule == "vprbench":
        lines.append(f"{root / Path(spec.ref).parent / 'ground_truth_new.npy'}  (VPR-Bench ground truth)")
    return "; ".join(lines)


def _rule_text(rule: str, tolerance: int) -> str:
    if rule == "frame":
        return f"|frame_q - frame_r| <= {tolerance} (file stem = frame number)"
    if rule == "index":
        return f"|i_q - i_r| <= {tolerance} (sorted file positions)"
    return "ground_truth_new.npy"


def dataset_status() -> list[dict]:
    """Return one row per built-in dataset: name, installed (bool), folders, ground-truth rule, source."""
    root = paths.data_dir()
    rows = []
    for spec in DATASETS.values():
        installed = (root / spec.ref).is_dir() and (root / spec.query).is_dir()
        how = (f"hbvpr data fetch {spec.name}" if spec.name in FETCHABLE_DATASETS else spec.source)
        rows.append({"name": spec.name, "installed": installed, "ref": str(root / spec.ref),
                     "query": str(root / spec.query), "gt_rule": _rule_text(spec.rule, spec.tolerance),
                     "get": how})
    parts_ok = all(r["installed"] for r in rows if r["name"] in COMBINED_PARTS)
    rows.append({"name": "combined", "installed": parts_ok, "ref": "", "query": "",
                 "gt_rule": f"union of {', '.join(COMBINED_PARTS)}", "get": "install its five parts"})
    return rows


def _frame_numbers(files: list[Path], folder: Path) -> np.ndarray:
    try:
        return np.array([int(p.stem) for p in files], dtype=np.int64)
    except ValueError:
        bad = next(p for p in files if not p.stem.isdigit())
        raise HbvprError(f"{folder}: file name {bad.name} is not a frame number") from None


def _build(spec: DatasetSpec, root: Path) -> Dataset:
    ref_dir, query_dir = root / spec.ref, root / spec.query
    if not ref_dir.is_dir() or not query_dir.is_dir():
        raise HbvprError(
            f"dataset '{spec.name}' not found under {root} (set HBVPR_DATA). Expected layout: "
            f"{_layout(spec, root)}. Obtain it from {spec.source}"
            + (f" or run `hbvpr data fetch {spec.name}`." if spec.name in FETCHABLE_DATASETS else ".")
        )
    refs = list_images(ref_dir, f"dataset '{spec.name}' reference folder")
    queries = list_images(query_dir, f"dataset '{spec.name}' query folder")
    if spec.rule == "frame":
        gt = gtmod.from_tolerance(_frame_numbers(queries, query_dir), _frame_numbers(refs, ref_dir), spec.tolerance)
    elif spec.rule == "index":
        gt = gtmod.from_tolerance(np.arange(len(queries)), np.arange(len(refs)), spec.tolerance)
    else:
        gt_path = ref_dir.parent / "ground_truth_new.npy"
        if not gt_path.is_file():
            raise HbvprError(f"dataset '{spec.name}': ground truth {gt_path} not found. Expected layout: "
                             f"{_layout(spec, root)}")
        gt = gtmod.load_vprbench_npy(gt_path, len(queries), len(refs))
    return Dataset(spec.name, refs, queries, gt, _rule_text(spec.rule, spec.tolerance),
                   {"ref_dir": str(ref_dir), "query_dir": str(query_dir)})


def _combined(root: Path) -> Dataset:
    parts = [_build(DATASETS[n], root) for n in COMBINED_PARTS]
    rng = np.random.default_rng(COMBINED_SEED)
    refs, queries, lists, offset = [], [], [], 0
    for part in parts:
        take = min(COMBINED_QUERIES_PER_DATASET, part.n_query)
        chosen = np.sort(rng.choice(part.n_query, size=take, replace=False))
        queries.extend(part.query_paths[i] for i in chosen)
        lists.extend(part.gt.refs(i) + offset for i in chosen)
        refs.extend(part.ref_paths)
        offset += part.n_ref
    gt = gtmod.GroundTruth.from_lists(lists, len(refs))
    rule = (f"union of {', '.join(COMBINED_PARTS)}; {COMBINED_QUERIES_PER_DATASET} queries each, "
            f"seed {COMBINED_SEED}")
    return Dataset("combined", refs, queries, gt, rule)


def load_dataset(name: str) -> Dataset:
    """Return the built-in dataset ``name`` rooted at ``hbvpr.paths.data_dir()``."""
    root = paths.data_dir()
    if name == "combined":
        return _combined(root)
    if name not in DATASETS:
        raise ConfigError(f"unknown dataset '{name}'{did_you_mean(name, list_datasets())} (built-in: "
                          f"{', '.join(list_datasets())}; or use ref/query with tolerance, gt or gt_meters, "
                          "or vprbench DIR)", "ref", "query", "tolerance", "gt", "gt_meters", "vprbench")
    return _build(DATASETS[name], root)


def custom_dataset(ref, query, *, tolerance: int | None = None, gt=None, name: str | None = None,
                   gt_meters: float | None = None, gt_positions=None) -> Dataset:
    """Return a dataset from two folders; GT from ``tolerance`` (sorted positions), a ``gt`` file, or positions.

    Positions: ``gt_meters`` (e.g. 25) with ``gt_positions`` (a CSV ``name,x,y`` in metres) or, without it,
    UTM east/north read from the file names (``@UTM_east@UTM_north@...``; see :mod:`hbvpr.vpr.positions`).
    """
    ref, query = Path(ref), Path(query)
    refs = list_images(ref, "reference folder (--ref)")
    queries = list_images(query, "query folder (--query)")
    if gt_positions is not None and gt_meters is None:
        raise ConfigError("gt_positions needs gt_meters M (correct when within M metres, e.g. 25)",
                          "gt_positions", "gt_meters")
    given = [o for o, v in (("tolerance", tolerance), ("gt", gt), ("gt_meters", gt_meters)) if v is not None]
    if len(given) > 1:
        raise ConfigError(f"give one ground-truth rule, not {' and '.join(given)}", *given)
    if gt is not None:
        truth = gtmod.load_gt_file(gt, [p.name for p in queries], [p.name for p in refs])
        rule = f"ground truth {gt}"
    elif gt_meters is not None:
        query_xy, ref_xy = image_positions(queries, refs, gt_positions)
        truth = gtmod.GroundTruth.from_dense(gtmod.gt_from_positions(query_xy, ref_xy, gt_meters))
        where = f"positions {gt_positions}" if gt_positions is not None else "UTM in file names"
        rule = f"||xy_q - xy_r|| <= {gt_meters:g} m ({where})"
    elif tolerance is not None:
        truth = gtmod.from_tolerance(np.arange(len(queries)), np.arange(len(refs)), int(tolerance))
        rule = _rule_text("index", int(tolerance))
    else:
        raise ConfigError("ref/query need tolerance N (aligned by sorted file position), gt FILE, or "
                          "gt_meters M (positions from gt_positions FILE.csv or UTM file names)",
                          "ref", "query", "tolerance", "gt", "gt_meters", "gt_positions")
    return Dataset(name or f"{query.name}->{ref.name}", refs, queries, truth, rule,
                   {"ref_dir": str(ref), "query_dir": str(query)})


def vprbench_dataset(folder) -> Dataset:
    """Return a VPR-Bench dataset folder (``ref/``, ``query/``, ``ground_truth_new.npy``)."""
    folder = Path(folder)
    gt_path = folder / "ground_truth_new.npy"
    if not (folder / "ref").is_dir() or not (folder / "query").is_dir() or not gt_path.is_file():
        raise ConfigError(f"vprbench {folder}: expected {folder}/ref/, {folder}/query/ and {gt_path}", "vprbench")
    refs = list_images(folder / "ref", "VPR-Bench reference folder")
    queries = list_images(folder / "query", "VPR-Bench query folder")
    truth = gtmod.load_vprbench_npy(gt_path, len(queries), len(refs))
    return Dataset(folder.name, refs, queries, truth, "ground_truth_new.npy",
                   {"ref_dir": str(folder / "ref"), "query_dir": str(folder / "query")})
