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

Describers (``create_describer``): VGG16/AlexNet resize the whole RGB image to 224x224 (cv2 bilinear, aspect
not kept, as the BNNs' 227x227 path; no centre crop) and scale to [0, 1]; CALC follows VPR-Bench's
``CALC.py``: BGR -> YUV, ``equalizeHist`` on Y, back to BGR, to gray, ``resize(160x120, INTER_CUBIC)``,
``/ 255``. The descriptor is the flattened layer output divided by its L2 norm (cosine matching).

Weights come from a user file: a torchvision-format state dict for VGG16/AlexNet (a Places365
``*.pth.tar`` checkpoint with ``state_dict`` and ``module.`` prefixes is accepted; classifier keys are
ignored); for CALC a converted encoder state dict or the original ``calc.caffemodel`` itself (from
``calc.tar.gz``; read with a minimal protobuf decoder, no Caffe needed). Without a file,
``create_describer`` refuses unless ``allow_random_weights=True`` (latency measurements only: timing does
not depend on weight values).
Importing this module registers the three networks in :mod:`hbvpr.models.registry`.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn

from ..errors import HbvprError
from ..fileio import sha256_file
from .registry import register_model

ARCHS = ("VGG16", "AlexNet", "CALC")
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
IMAGENET_SIZE_PX = 224
CALC_WIDTH_PX, CALC_HEIGHT_PX = 160, 120
_VGG16_CFG = (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M")
_RANDOM_SEED = 0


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


# --- Caffe .caffemodel (binary protobuf NetParameter) -> {layer name: [blobs]}, no caffe/protobuf needed ---
# Field numbers from caffe.proto: NetParameter.layer = 100 (LayerParameter: name 1, blobs 7) and the legacy
# NetParameter.layers = 2 (V1LayerParameter: name 4, blobs 6); BlobProto: shape 7 (BlobShape.dim 1),
# data 5 (packed float), legacy num/channels/height/width 1-4.
_NET_LAYER, _NET_V1_LAYERS = 100, 2
_LAYER_FIELDS = {_NET_LAYER: (1, 7), _NET_V1_LAYERS: (4, 6)}  # container field -> (name field, blobs field)


def _varint(buf: memoryview, pos: int) -> tuple[int, int]:
    """Decode a protobuf varint at ``pos``: return (value, next position)."""
    value = shift = 0
    while True:
        if pos >= len(buf) or shift > 63:
            raise ValueError("truncated varint")
        byte = buf[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, pos
        shift += 7


def _fields(buf: memoryview):
    """Yield (field number, wire type, value) of one protobuf message; value is an int or a memoryview."""
    pos = 0
    while pos < len(buf):
        key, pos = _varint(buf, pos)
        field, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(buf, pos)
        elif wire == 1:
            value, pos = buf[pos:pos + 8], pos + 8
        elif wire == 2:
            size, pos = _varint(buf, pos)
            value, pos = buf[pos:pos + size], pos + size
        elif wire == 5:
            value, pos = buf[pos:pos + 4], pos + 4
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        if pos > len(buf):
            raise ValueError("truncated message")
        yield field, wire, value


def _blob(buf: memoryview) -> np.ndarray:
    """Decode a BlobProto into a float32 array shaped by ``shape`` (or the legacy num/channels/height/width)."""
    data: list[bytes] = []
    dims: list[int] = []
    legacy = {}
    for field, wire, value in _fields(buf):
        if field == 5 and wire in (2, 5):  # packed run, or one unpacked float
            data.append(bytes(value))
        elif field == 7 and wire == 2:
            for sub, sub_wire, sub_value in _fields(value):
                if sub == 1 and sub_wire == 2:
                    pos = 0
                    while pos < len(sub_value):
                        dim, pos = _varint(sub_value, pos)
                        dims.append(dim)
                elif sub == 1 and sub_wire == 0:
                    dims.append(int(sub_value))
        elif field in (1, 2, 3, 4) and wire == 0:
            legacy[field] = int(value)
    raw = b"".join(data)
    if len(raw) % 4:
        raise ValueError("blob data is not a whole number of float32 values")
    values = np.frombuffer(raw, dtype="<f4").astype(np.float32)
    if not dims and legacy:
        dims = [legacy.get(f, 1) or 1 for f in (1, 2, 3, 4)]
    if dims and int(np.prod(dims)) != values.size:
        raise ValueError(f"blob shape {dims} does not hold its {values.size} values")
    return values.reshape(dims) if dims else values


def read_caffemodel_blobs(path: Path) -> dict[str, list[np.ndarray]]:
    """Read a ``.caffemodel``: {layer name: [float32 blobs]} for every layer that carries blobs."""
    try:
        buf = memoryview(path.read_bytes())
    except OSError as exc:
        raise HbvprError(f"cannot read Caffe model {path}: {exc}") from exc
    layers: dict[str, list[np.ndarray]] = {}
    try:
        for field, wire, value in _fields(buf):
            if field not in _LAYER_FIELDS or wire != 2:
                continue
            name_field, blobs_field = _LAYER_FIELDS[field]
            name, blobs = "", []
            for sub, sub_wire, sub_value in _fields(value):
                if sub == name_field and sub_wire == 2:
                    name = bytes(sub_value).decode("utf-8", "replace")
                elif sub == blobs_field and sub_wire == 2:
                    blobs.append(_blob(sub_value))
            if blobs:
                layers[name] = blobs
    except ValueError as exc:
        raise HbvprError(f"{path} is not a readable Caffe model (binary NetParameter): {exc}") from exc
    return layers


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
    """Describer: a reference CNN's flattened, L2-normalised layer output (float32 [N, D]); cosine matching."""

    kind = "CNN"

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
        image = np.asarray(image_rgb)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise HbvprError(f"{self.name}: expected an RGB uint8 image [H, W, 3], got {image.dtype} {image.shape}")
        return _calc_input(image) if self.name == "CALC" else _imagenet_input(image)

    def describe(self, batch: np.ndarray) -> np.ndarray:
        """Run the network: float32 [N, *input_shape] -> float32 [N, D], each row divided by its L2 norm."""
        batch = np.asarray(batch)
        if batch.ndim != 4 or tuple(batch.shape[1:]) != self.input_shape:
            raise HbvprError(
                f"{self.name}: describe() expects prepare() outputs stacked as "
                f"[N, {', '.join(map(str, self.input_shape))}], "
                f"got {batch.shape}"
            )
        with torch.inference_mode():
            features = self.network(torch.from_numpy(np.ascontiguousarray(batch, dtype=np.float32)))
            flat = features.reshape(features.shape[0], -1)
            norm = flat.norm(dim=1, keepdim=True).clamp_min(torch.finfo(torch.float32).tiny)
            return (flat / norm).numpy().astype(np.float32, copy=False)


def _canonical_arch(arch: str) -> str:
    """Return the canonical architecture name (case-insensitive match), or raise HbvprError."""
    for name in ARCHS:
        if str(arch).lower() == name.lower():
            return name
    raise HbvprError(f"unknown reference CNN {arch!r}; choose one of {', '.join(ARCHS)}")


def _build(arch: str, layer: str | None) -> tuple[nn.Module, str]:
    """Build a randomly initialised network (seeded, without touching the global RNG) and its layer name."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(_RANDOM_SEED)
        if arch == "VGG16":
            layer = layer or "pool5"
            return vgg16_features(layer), layer
        if arch == "AlexNet":
            layer = layer or "pool5"
            return alexnet_features(layer), layer
        if layer not in (None, "relu3"):
            raise HbvprError(f"unknown CALC descriptor layer {layer!r}; CALC's descriptor is relu3")
        return calc_encoder(), "relu3"


def create_describer(arch: str, weights: str | Path | None = None, allow_random_weights: bool = False,
                     layer: str | None = None) -> CnnDescriber:
    """Return the describer of a reference CNN ("VGG16", "AlexNet", "CALC") with weights from a file.

    ``weights=None`` raises HbvprError (accuracy needs real weights) unless ``allow_random_weights`` is set;
    then the network keeps its seeded random initialisation and ``describer.random_weights`` is True.
    """
    name = _canonical_arch(arch)
    network, layer = _build(name, layer)
    if weights is None:
        if not allow_random_weights:
            raise HbvprError(
                f"{name} needs real weights for accuracy: pass --weights FILE "
                + ("(calc.caffemodel from calc.tar.gz, or a converted encoder state dict with conv1/conv2/conv3 "
                   "weight and bias)" if name == "CALC"
                   else "(a torchvision-format state dict, e.g. a Places365 conversion)")
                + "; random weights are only allowed for latency benchmarks"
            )
        return CnnDescriber(name, network, layer, None, f"random-seed-{_RANDOM_SEED}")
    path = Path(weights).expanduser()
    load_weights(network, path, name)
    return CnnDescriber(name, network, layer, path, sha256_file(path))


register_model("VGG16", vgg16_features)
register_model("AlexNet", alexnet_features)
register_model("CALC", calc_encoder)
