"""Describers of the CNN references (VGG16, AlexNet, CALC): preprocessing + L2-normalised layer output.

VGG16/AlexNet resize the whole RGB image to 224x224 (cv2 bilinear, aspect not kept, as the BNNs' 227x227
path; no centre crop) and scale to [0, 1]; CALC follows VPR-Bench's ``CALC.py``: BGR -> YUV,
``equalizeHist`` on Y, back to BGR, to gray, ``resize(160x120, INTER_CUBIC)``, ``/ 255``. The descriptor is
the flattened layer output divided by its L2 norm (cosine matching).

Weights come from a user file (:func:`hbvpr.models.references.load_weights`). Without a file,
``create_describer`` refuses unless ``allow_random_weights=True`` (latency measurements only: timing does
not depend on weight values). The method registry (:mod:`hbvpr.vpr.describers.registry`) reaches
``create_describer`` by module name: ``vpr`` never imports torch.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn

from ..contracts import prepared_batch, rgb_uint8
from ..errors import HbvprError
from ..util import l2_normalize_rows
from ..fileio import sha256_file
from .references import (CALC_HEIGHT_PX, CALC_WIDTH_PX, IMAGENET_SIZE_PX, RANDOM_SEED, build_network,
                         canonical_arch, load_weights)

__all__ = ["CnnDescriber", "create_describer"]


def _calc_input(image_rgb: np.ndarray) -> np.ndarray:
    """Preprocess for CALC: uint8 RGB [H, W, 3] -> float32 [1, 120, 160] (VPR-Bench ``CALC.py``)."""
    yuv = cv2.cvtColor(cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), cv2.COLOR_BGR2YUV)
    yuv[:, :, 0] = cv2.equalizeHist(np.ascontiguousarray(yuv[:, :, 0]))
    gray = cv2.cvtColor(cv2.cvtColor(yuv, cv2.COLOR_YUV2BGR), cv2.COLOR_BGR2GRAY)
    small = cv2.resize(gray, (CALC_WIDTH_PX, CALC_HEIGHT_PX), interpolation=cv2.INTER_CUBIC)
    return (small.astype(np.float32) * np.float32(1.0 / 255.0))[None]


def _imagenet_input(image_rgb: np.ndarray) -> np.ndarray:
    """Preprocess for VGG16/AlexNet: uint8 RGB [H, W, 3] -> float32 [3, 224, 224] in [0, 1] (bilinear resize)."""
    small = cv2.resize(image_rgb, (IMAGENET_SIZE_PX, IMAGENET_SIZE_PX), interpolation=cv2.INTER_LINEAR)
    return np.ascontiguousarray(small.transpose(2, 0, 1), dtype=np.float32) * np.float32(1.0 / 255.0)


class CnnDescriber:
    """Describer: a reference CNN's flattened, L2-normalised layer output (float32 [N, D]); cosine matching.

    Follows ``hbvpr.vpr.describers.base.Describer`` without subclassing it (models does not import vpr).
    """

    kind = "CNN"
    hooks = frozenset()  # no optional hooks

    def __init__(self, name: str, network: nn.Module, layer: str, weights_path: Path | None, weights_sha256: str):
        self.name = name
        self.network = network.eval()
        self.layer = layer
        self.weights_path = weights_path
        self.weights_sha256 = weights_sha256
        self.random_weights = weights_path is None
        self.input_shape = tuple(network.input_shape)
        self.descriptor_dim = int(np.prod(network.output_shape))

    def cache_key(self) -> dict:
        """Return the method, layer, weights hash and preprocessing (JSON-able)."""
        preprocessing = (
            "bgr>yuv equalizeHist(y)>gray resize 160x120 cubic /255" if self.name == "CALC"
            else "rgb resize 224x224 bilinear /255 imagenet mean/std"
        )
        return {
            "method": self.name, "layer": self.layer, "weights_sha256": self.weights_sha256,
            "random_weights": self.random_weights, "preprocessing": preprocessing, "normalise": "l2",
        }

    def prepare(self, image_rgb: np.ndarray) -> np.ndarray:
        """Resize/convert an RGB image: uint8 [H, W, 3] -> float32 ``input_shape`` (untimed)."""
        image = rgb_uint8(image_rgb, self.name)
        return _calc_input(image) if self.name == "CALC" else _imagenet_input(image)

    def describe(self, batch: np.ndarray) -> np.ndarray:
        """Run the network: float32 [N, *input_shape] -> float32 [N, D], each row divided by its L2 norm."""
        batch = prepared_batch(batch, self.name, self.input_shape)
        with torch.inference_mode():
            features = self.network(torch.from_numpy(np.ascontiguousarray(batch, dtype=np.float32)))
            flat = features.reshape(features.shape[0], -1).numpy().astype(np.float32, copy=False)
        return l2_normalize_rows(flat)


def create_describer(arch: str, weights: str | Path | None = None, allow_random_weights: bool = False,
                     layer: str | None = None) -> CnnDescriber:
    """Return the describer of a reference CNN ("VGG16", "AlexNet", "CALC") with weights from a file.

    ``weights=None`` raises HbvprError (accuracy needs real weights) unless ``allow_random_weights`` is set;
    then the network keeps its seeded random initialisation and ``describer.random_weights`` is True.
    """
    name = canonical_arch(arch)
    network, layer = build_network(name, layer)
    if weights is None:
        if not allow_random_weights:
            raise HbvprError(
                f"{name} needs real weights for accuracy: pass --weights FILE "
                + ("(calc.caffemodel from calc.tar.gz, or a converted encoder state dict with conv1/conv2/conv3 "
                   "weight and bias)" if name == "CALC"
                   else "(a torchvision-format state dict, e.g. a Places365 conversion)")
                + "; random weights are only allowed for latency benchmarks"
            )
        return CnnDescriber(name, network, layer, None, f"random-seed-{RANDOM_SEED}")
    path = Path(weights).expanduser()
    load_weights(network, path, name)
    return CnnDescriber(name, network, layer, path, sha256_file(path))
