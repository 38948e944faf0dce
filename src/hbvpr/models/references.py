"""CNN references of the paper's comparison: VGG-16, AlexNet (torchvision layout) and CALC (Merrill & Huang).

Networks (``torch.nn``, no torchvision needed; NCHW float):

- ``VGG16``: torchvision's ``vgg16().features`` (13 conv 3x3 + ReLU, 5 max-pools; keys ``features.N.*``).
  Input ``[N, 3, 224, 224]`` RGB in [0, 1]; the module applies the ImageNet mean/std itself. Descriptor layer
  ``pool5`` (default, ``[512, 7, 7]`` = 25088-D: the last conv block's output, the same layer as the BNNs'
  pool5 descriptor) or ``conv5_3`` (the last conv layer after its ReLU, ``[512, 14, 14]`` = 100352-D).
- ``AlexNet``: torchvision's ``alexnet().features`` (64/192/384/256/256 channels, no LRN; the layout of the
  Places365 PyTorch conversions). Same input convention. Descriptor ``pool5`` (default, ``[256, 6, 6]`` =
  9216-D) or ``conv5`` (after ReLU, ``[256, 13, 13]``).
- ``CALC``: the encoder of ``deploy.prototxt`` (spec section 5.2): conv1 64x5x5/2 pad 4 -> ReLU -> max-pool
  3/2 -> LRN(5, 1e-4, 0.75) -> conv2 128x4x4 pad 2 -> ReLU -> pool -> LRN -> conv3 4x3x3 -> ReLU. Caffe
  rounds pooling up, so ``ceil_mode=True``: input ``[N, 1, 120, 160]`` gray in [0, 1] -> ``[4, 14, 19]`` =
  1064-D (floor mode would give 936-D). Keys ``conv{1,2,3}.{weight,bias}``.

Their describers (preprocessing, L2-normalised descriptors) are in :mod:`hbvpr.models.reference_describers`.

Weights come from a user file: a torchvision-format state dict for VGG16/AlexNet (a Places365
``*.pth.tar`` checkpoint with ``state_dict`` and ``module.`` prefixes is accepted; classifier keys are
ignored); for CALC a converted encoder state dict or the original ``calc.caffemodel`` itself (from
``calc.tar.gz``; read by :mod:`hbvpr.formats.caffemodel`, no Caffe needed).
Importing this module registers the three networks in :mod:`hbvpr.models.registry`.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from ..errors import HbvprError
from ..formats.caffemodel import read_caffemodel_blobs
from .registry import register_model

ARCHS = ("VGG16", "AlexNet", "CALC")
RANDOM_SEED = 0  # the seeded initialisation of a network built without weights
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
IMAGENET_SIZE_PX = 224
CALC_WIDTH_PX, CALC_HEIGHT_PX = 160, 120
_VGG16_CFG = (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M")


class ImageNetFeatures(nn.Module):
    """Normalise [0, 1] RGB with the ImageNet mean/std, then run a truncated ``features`` stack."""

    def __init__(self, features: nn.Sequential, output_shape: tuple[int, int, int]):
        super().__init__()
        self.features = features
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.input_shape = (3, IMAGENET_SIZE_PX, IMAGENET_SIZE_PX)
        self.output_shape = output_shape

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Map float [N, 3, 224, 224] RGB in [0, 1] to the descriptor layer [N, *output_shape]."""
        return self.features((x - self.mean) / self.std)


def _vgg16_layers() -> list[nn.Module]:
    """Return torchvision's VGG-16 ``features`` layers (31 modules, conv5_3's ReLU at index 29)."""
    layers: list[nn.Module] = []
    channels = 3
    for item in _VGG16_CFG:
        if item == "M":
            layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
        else:
            layers += [nn.Conv2d(channels, int(item), kernel_size=3, padding=1), nn.ReLU(inplace=True)]
            channels = int(item)
    return layers


def _alexnet_layers() -> list[nn.Module]:
    """Return torchvision's AlexNet ``features`` layers (13 modules, conv5's ReLU at index 11)."""
    return [
        nn.Conv2d(3, 64, kernel_size=11, stride=4, padding=2), nn.ReLU(inplace=True),
        nn.MaxPool2d(kernel_size=3, stride=2),
        nn.Conv2d(64, 192, kernel_size=5, padding=2), nn.ReLU(inplace=True),
        nn.MaxPool2d(kernel_size=3, stride=2),
        nn.Conv2d(192, 384, kernel_size=3, padding=1), nn.ReLU(inplace=True),
        nn.Conv2d(384, 256, kernel_size=3, padding=1), nn.ReLU(inplace=True),
        nn.Conv2d(256, 256, kernel_size=3, padding=1), nn.ReLU(inplace=True),
        nn.MaxPool2d(kernel_size=3, stride=2),
    ]


# layer name -> (number of leading ``features`` modules kept, per-sample output shape at 224x224)
_LAYERS = {
    "VGG16": {"pool5": (31, (512, 7, 7)), "conv5_3": (30, (512, 14, 14))},
    "AlexNet": {"pool5": (13, (256, 6, 6)), "conv5": (12, (256, 13, 13))},
}


def vgg16_features(layer: str = "pool5") -> ImageNetFeatures:
    """Build VGG-16 up to ``layer`` ("pool5" or "conv5_3"): [N, 3, 224, 224] in [0, 1] -> [N, 512, 7|14, 7|14]."""
    keep, shape = _layer("VGG16", layer)
    return ImageNetFeatures(nn.Sequential(*_vgg16_layers()[:keep]), shape)


def alexnet_features(layer: str = "pool5") -> ImageNetFeatures:
    """Build AlexNet up to ``layer`` ("pool5" or "conv5"): [N, 3, 224, 224] in [0, 1] -> [N, 256, 6|13, 6|13]."""
    keep, shape = _layer("AlexNet", layer)
    return ImageNetFeatures(nn.Sequential(*_alexnet_layers()[:keep]), shape)


def _layer(arch: str, layer: str) -> tuple[int, tuple[int, int, int]]:
    """Return (modules kept, output shape) of a named descriptor layer, or raise HbvprError."""
    choices = _LAYERS[arch]
    if layer not in choices:
        raise HbvprError(f"unknown {arch} descriptor layer {layer!r}; choose one of {', '.join(choices)}")
    return choices[layer]


def _pooled(size: int, kernel: int, stride: int, ceil_mode: bool) -> int:
    """Return a max-pool's output size without padding (floor or ceil rounding, PyTorch's rule)."""
    if ceil_mode:
        out = -(-(size - kernel) // stride) + 1
        return out - 1 if (out - 1) * stride >= size else out
    return (size - kernel) // stride + 1


class CalcEncoder(nn.Module):
    """CALC's encoder: float [N, 1, 120, 160] gray in [0, 1] -> relu3 [N, 4, 14, 19] (ceil-mode pooling)."""

    def __init__(self, ceil_mode: bool = True):
        super().__init__()
        self.conv1 = nn.Conv2d(1, 64, kernel_size=5, stride=2, padding=4)
        self.pool1 = nn.MaxPool2d(kernel_size=3, stride=2, ceil_mode=ceil_mode)
        self.norm1 = nn.LocalResponseNorm(5, alpha=1e-4, beta=0.75, k=1.0)
        self.conv2 = nn.Conv2d(64, 128, kernel_size=4, stride=1, padding=2)
        self.pool2 = nn.MaxPool2d(kernel_size=3, stride=2, ceil_mode=ceil_mode)
        self.norm2 = nn.LocalResponseNorm(5, alpha=1e-4, beta=0.75, k=1.0)
        self.conv3 = nn.Conv2d(128, 4, kernel_size=3, stride=1, padding=0)
        self.input_shape = (1, CALC_HEIGHT_PX, CALC_WIDTH_PX)
        h, w = CALC_HEIGHT_PX, CALC_WIDTH_PX
        h, w = (h + 8 - 5) // 2 + 1, (w + 8 - 5) // 2 + 1  # conv1
        h, w = _pooled(h, 3, 2, ceil_mode), _pooled(w, 3, 2, ceil_mode)
        h, w = h + 4 - 4 + 1, w + 4 - 4 + 1  # conv2
        h, w = _pooled(h, 3, 2, ceil_mode), _pooled(w, 3, 2, ceil_mode)
        self.output_shape = (4, h - 2, w - 2)  # conv3

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Map [N, 1, 120, 160] to relu3 [N, *output_shape]."""
        x = self.norm1(self.pool1(torch.relu(self.conv1(x))))
        x = self.norm2(self.pool2(torch.relu(self.conv2(x))))
        return torch.relu(self.conv3(x))


def calc_encoder() -> CalcEncoder:
    """Build CALC's encoder with Caffe's ceil-mode pooling (1064-D descriptor)."""
    return CalcEncoder(ceil_mode=True)


def canonical_arch(arch: str) -> str:
    """Return the canonical architecture name (case-insensitive match), or raise HbvprError."""
    for name in ARCHS:
        if str(arch).lower() == name.lower():
            return name
    raise HbvprError(f"unknown reference CNN {arch!r}; choose one of {', '.join(ARCHS)}")


def build_network(arch: str, layer: str | None) -> tuple[nn.Module, str]:
    """Return a randomly initialised network (seeded, global RNG untouched) and its descriptor layer name."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(RANDOM_SEED)
        if arch == "VGG16":
            layer = layer or "pool5"
            return vgg16_features(layer), layer
        if arch == "AlexNet":
            layer = layer or "pool5"
            return alexnet_features(layer), layer
        if layer not in (None, "relu3"):
            raise HbvprError(f"unknown CALC descriptor layer {layer!r}; CALC's descriptor is relu3")
        return calc_encoder(), "relu3"


def calc_state_dict_from_caffemodel(path: Path) -> dict[str, torch.Tensor]:
    """Extract CALC's encoder from ``calc.caffemodel``: {conv{1,2,3}.{weight,bias}: float32 tensors}.

    Caffe stores a convolution's blobs as [weight (O, I, KH, KW), bias (O)], the layout of ``nn.Conv2d``.
    Shapes are checked by ``load_weights``; the decoder layers (fc4-fc6) are ignored.
    """
    layers = read_caffemodel_blobs(path)
    state = {}
    for conv in ("conv1", "conv2", "conv3"):
        blobs = layers.get(conv)
        if blobs is None or len(blobs) != 2:
            found = ", ".join(sorted(layers)) or "none"
            raise HbvprError(
                f"Caffe model {path} has no layer {conv!r} with weight and bias (layers with blobs: {found})"
            )
        state[f"{conv}.weight"] = torch.from_numpy(blobs[0].copy())
        state[f"{conv}.bias"] = torch.from_numpy(blobs[1].reshape(-1).copy())
    return state


def read_state_dict(path: Path, arch: str) -> dict[str, torch.Tensor]:
    """Read a weights file into {key: tensor}: unwraps ``{"state_dict": ...}`` and strips ``module.`` prefixes."""
    if not path.is_file():
        raise HbvprError(f"{arch} weights file not found: {path}")
    if path.suffix.lower() == ".caffemodel":
        if arch != "CALC":
            raise HbvprError(f"{arch} weights file {path}: .caffemodel files are read for CALC only")
        return calc_state_dict_from_caffemodel(path)
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch.load raises IndexError, UnpicklingError, ... on bad files
        raise HbvprError(f"cannot read {arch} weights file {path}: not a PyTorch state dict ({exc})") from exc
    if isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict):
        raise HbvprError(f"{arch} weights file {path} holds a {type(obj).__name__}, not a state dict")
    state = {}
    for key, value in obj.items():
        name = str(key)
        while name.startswith("module."):
            name = name[len("module."):]
        state[name] = value
    return state


def load_weights(model: nn.Module, path: Path, arch: str) -> None:
    """Copy a state-dict file's tensors into ``model``; HbvprError names the file and any missing/bad key."""
    state = read_state_dict(path, arch)
    hint = "keys like features.0.weight (torchvision format)" if arch != "CALC" else "keys conv1.weight ... conv3.bias"
    for key, target in model.state_dict().items():
        if key not in state:
            raise HbvprError(f"{arch} weights file {path} has no key {key!r} (expected {hint})")
        value = state[key]
        if not isinstance(value, torch.Tensor) or not value.is_floating_point():
            raise HbvprError(f"{arch} weights file {path}: key {key!r} is not a float tensor")
        if tuple(value.shape) != tuple(target.shape):
            raise HbvprError(
                f"{arch} weights file {path}: key {key!r} has shape {tuple(value.shape)}, "
                f"expected {tuple(target.shape)}"
            )
        if not torch.isfinite(value).all():
            raise HbvprError(f"{arch} weights file {path}: key {key!r} holds NaN or infinite values")
        with torch.no_grad():
            target.copy_(value.to(torch.float32))


register_model("VGG16", vgg16_features)
register_model("AlexNet", alexnet_features)
register_model("CALC", calc_encoder)
