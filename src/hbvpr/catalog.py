"""The paper's models and where their files are: one list, one resolver, one preprocessing record.

``PAPER_MODELS``: HB1/4/8/12/24/48-FN (Ferrarini et al., IROS 2022) and FloppyNet (Ferrarini et al.,
T-RO 2022), each with the authors' upstream file, its sha256, the input shape and the preprocessing.
Every module that needs the model list (engine loader, ``vpr`` methods, ``bench``, the study,
``complexity``, the model registry) takes it from here.

Search order of ``resolve_model_file(source)`` (the only model-file resolver):

1. ``source`` is a path -- it ends in ``.tflite``/``.hbvpr``, contains a path separator, or names an
   existing file: that file (an error if it is not a file);
2. otherwise ``source`` is a model name (any name, not only the catalog's), looked up under
   ``$HBVPR_MODELS`` in this order: ``lce/<name>.tflite``, ``<name>.tflite``, ``hbvpr/<name>.hbvpr``,
   ``<name>.hbvpr``; the first existing file wins.

Describers' cache keys carry ``sha256_file()`` of the resolved file, so a model re-exported under the
same name never reuses descriptors cached for the old file.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

from .errors import HbvprError
from .paths import models_dir

__all__ = ["MODEL_SUFFIXES", "PAPER_DEPTH_MULTIPLIERS", "PAPER_MODELS", "PREPROCESS", "REFERENCE_MODEL",
           "CatalogModel", "bnn_structure", "catalog_model", "find_model_file", "is_bnn_family",
           "model_candidates", "paper_model_names", "resolve_model_file"]

MODEL_SUFFIXES = (".tflite", ".hbvpr")
PAPER_DEPTH_MULTIPLIERS = (1, 4, 8, 12, 24, 48)
REFERENCE_MODEL = "FloppyNet"  # the baseline the paper compares every HB{d}-FN with
# the engine's input: RGB, cv2.INTER_LINEAR resize to 227x227, float32(v) / float32(255)
PREPROCESS = "rgb cv2.INTER_LINEAR 227x227 /255 float32"

_HB_REPO = "bferrarini/Half-Binary-Depthwise-Separable-Module"
_HB_DIR = "HB-DS/pretrained/RPI4"
_FN_REPO = "bferrarini/FloppyNet_TRO"
_FN_PATH = "FloppyNet_TRO/TRO_pretrained/RPI4/floppyNet_places365.tflite"
_HB_PATTERN = re.compile(r"^HB(\d+)-FN$")


@dataclass(frozen=True)
class CatalogModel:
    """One of the paper's networks: name, first-stage structure, upstream file, sha256, preprocessing.

    ``file_name``: the local file under ``$HBVPR_MODELS/lce/``; ``upstream_repo``/``upstream_path``: where
    the authors publish it (``url`` joins them); ``input_shape`` HWC float32 in [0, 1]; output pool5
    [6, 6, 256].
    """

    name: str
    structure: str                 # "HB-DS" | "Conv 11x11/4"
    depth_multiplier: int | None   # d of HB{d}-FN, None for FloppyNet
    upstream_repo: str
    upstream_path: str
    sha256: str
    input_shape: tuple = (227, 227, 3)
    preprocess: str = PREPROCESS

    @property
    def file_name(self) -> str:
        """Local file name under ``$HBVPR_MODELS/lce/`` (``"HB12-FN.tflite"``)."""
        return f"{self.name}.tflite"

    @property
    def url(self) -> str:
        """The upstream file on GitHub."""
        return f"https://github.com/{self.upstream_repo}/blob/HEAD/{self.upstream_path}"


_SHA256 = {  # $HBVPR_MODELS/lce/SHA256SUMS of the authors' files
    "HB1-FN": "f36294a6ad485b6793b93f97da4d2a63737d5fcab76e849bda6f0534f4a367fa",
    "HB4-FN": "48dac224d1ec48d97126b3fb8e43ec7e406fd63a598d7b4c52b10d90672381c1",
    "HB8-FN": "2720bb5b2290095d9d57db8e6b506c5814b5ba445962d8d2a7353131de90f3e5",
    "HB12-FN": "5740991520d9a4957a353b5f3f8c3a8025b491d4cf7f68377aca3908de6e0f50",
    "HB24-FN": "254e12f7e228ae9a5d7bf0458719712044510ff438d2957ca040cba0211b5397",
    "HB48-FN": "177157e3590f044e12dc8df354bdac6132a769fd3a9e26756db1186a65cb5039",
    "FloppyNet": "31db1fdf13b106cd58a3ee8a9ea82fb488fcc3784990a05f4d00e02dd9622fc4",
}

PAPER_MODELS: tuple[CatalogModel, ...] = (
    *(CatalogModel(f"HB{d}-FN", "HB-DS", d, _HB_REPO, f"{_HB_DIR}/HB{d}-FN.tflite", _SHA256[f"HB{d}-FN"])
      for d in PAPER_DEPTH_MULTIPLIERS),
    CatalogModel("FloppyNet", "Conv 11x11/4", None, _FN_REPO, _FN_PATH, _SHA256["FloppyNet"]),
)
_BY_NAME = {m.name: m for m in PAPER_MODELS}


def paper_model_names() -> list[str]:
    """Return the paper's seven model names: HB1-FN ... HB48-FN, then FloppyNet."""
    return [m.name for m in PAPER_MODELS]


def catalog_model(name: str) -> CatalogModel | None:
    """Return the catalog entry of a paper model name, or None."""
    return _BY_NAME.get(name)


def bnn_structure(name: str) -> tuple[str, int | None] | None:
    """Return (first-stage structure, depth multiplier) for ``"FloppyNet"`` and any ``"HB{d}-FN"``, else None."""
    if name == "FloppyNet":
        return "Conv 11x11/4", None
    match = _HB_PATTERN.match(name)
    return ("HB-DS", int(match.group(1))) if match else None


def is_bnn_family(name: str) -> bool:
    """Return True for ``"FloppyNet"`` and any ``"HB{d}-FN"`` (the architectures hbvpr can build)."""
    return bnn_structure(name) is not None


def _is_path(source) -> bool:
    text = os.fspath(source)
    return (Path(text).suffix.lower() in MODEL_SUFFIXES or os.sep in text
            or (os.altsep is not None and os.altsep in text) or Path(text).expanduser().exists())


def model_candidates(name: str) -> list[Path]:
    """Return the files a model name is looked up as, in search order (see the module docstring)."""
    root = models_dir()
    return [root / "lce" / f"{name}.tflite", root / f"{name}.tflite",
            root / "hbvpr" / f"{name}.hbvpr", root / f"{name}.hbvpr"]


def find_model_file(source) -> Path | None:
    """Return the model file for a path or a model name (the documented search order), or None."""
    if isinstance(source, os.PathLike) or _is_path(source):
        path = Path(source).expanduser()
        return path if path.is_file() else None
    return next((c for c in model_candidates(str(source)) if c.is_file()), None)


def resolve_model_file(source) -> Path:
    """Return the model file for a path or a model name; raise HbvprError naming where it looked."""
    if not isinstance(source, (str, os.PathLike)):
        raise HbvprError(f"a model is a path or a model name, got {type(source).__name__}")
    found = find_model_file(source)
    if found is not None:
        return found
    if isinstance(source, os.PathLike) or _is_path(source):
        raise HbvprError(f"model file not found: {Path(source).expanduser()}")
    looked = ", ".join(str(c) for c in model_candidates(str(source)))
    if catalog_model(str(source)) is not None:  # one of the authors' files, not installed yet
        raise HbvprError(f"model {source!r} is not installed (looked for {looked}): run `hbvpr models fetch "
                         f"{source}`, or set HBVPR_MODELS to the directory holding it")
    raise HbvprError(f"unknown model {source!r}: looked for {looked} (set HBVPR_MODELS to the directory holding "
                     "the models)")
