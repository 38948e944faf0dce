"""Count parameters and multiply-accumulates (MACs) per layer, split into 32-bit and 1-bit.

Counted by walking the module structure: every leaf module that runs in one forward pass of a
single ``[1, *model.input_shape]`` input is recorded with its output shape (forward hooks), and
its cost follows from its type and shapes -- nothing is typed in. Rules (those of the paper's
Table II, Ferrarini et al., IROS 2022):

- conv / dense: ``params = weights (+ bias)``, ``MACs = H_out * W_out * C_out * KH * KW * C_in / groups``
  (dense: ``in * out``). A layer is **1-bit** (params_1, macs_1) only when both its input and its
  weights are binarized (it runs as XNOR-popcount); otherwise it is 32-bit. So FloppyNet's first
  layer, with binary weights but a full-precision input, counts as 32-bit, as in the paper.
- batch norm: ``3 * C`` 32-bit parameters (the paper's count), 0 MACs (folded/elementwise).
- pooling, flatten, activations: 0.

``first_stage`` sums the layers of the ``first_stage`` submodule (HB-DS block or FloppyNet's
conv1); for networks without one, the first layer with parameters. ``total`` sums all layers.
The classification head is excluded unless ``include_head=True`` (the descriptor network is
what the LCE files and the engine run).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from torch import nn

from ..errors import HbvprError
from ..nn import BinaryConv2d, BinaryDense

COUNT_KEYS = ("params_32", "params_1", "macs_32", "macs_1")
BN_VALUES_PER_CHANNEL = 3
_FREE_MODULES = (nn.MaxPool2d, nn.AvgPool2d, nn.AdaptiveAvgPool2d, nn.AdaptiveMaxPool2d,
                 nn.Flatten, nn.ReLU, nn.ReLU6, nn.LeakyReLU, nn.Sigmoid, nn.Tanh, nn.Softmax,
                 nn.Dropout, nn.Identity, nn.LocalResponseNorm, nn.Hardtanh)


@dataclass
class LayerComplexity:
    """One layer's cost: ``params_*`` counts of values, ``macs_*`` per image (batch 1)."""

    name: str
    kind: str
    output_shape: list[int]
    params_32: int = 0
    params_1: int = 0
    macs_32: int = 0
    macs_1: int = 0


@dataclass
class ModelComplexity:
    """Per-layer costs of one model, with ``first_stage`` and ``total`` sums (dicts of COUNT_KEYS)."""

    model: str
    layers: list[LayerComplexity]
    first_stage: dict[str, int] = field(default_factory=dict)
    total: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict:
        """Return the JSON-able form ``{"model", "layers": [...], "first_stage", "total"}``."""
        return {"model": self.model, "layers": [asdict(layer) for layer in self.layers],
                "first_stage": dict(self.first_stage), "total": dict(self.total)}


_KIND_NAMES = {"MaxPool2d": "max_pool2d", "AvgPool2d": "avg_pool2d",
               "AdaptiveAvgPool2d": "adaptive_avg_pool2d", "AdaptiveMaxPool2d": "adaptive_max_pool2d",
               "LocalResponseNorm": "lrn", "LeakyReLU": "leaky_relu"}


def _kind_name(module: nn.Module) -> str:
    name = type(module).__name__
    return _KIND_NAMES.get(name, name.lower())


def _conv_macs(out_shape: torch.Size, out_channels: int, per_output: int) -> int:
    spatial = 1
    for s in out_shape[2:]:
        spatial *= int(s)
    return spatial * out_channels * per_output


def _layer_cost(name: str, module: nn.Module, out: torch.Tensor) -> LayerComplexity:
    shape = [int(s) for s in out.shape[1:]]
    if isinstance(module, BinaryConv2d):
        kh, kw = module.kernel_size
        params = module.weight.numel()
        macs = _conv_macs(out.shape, module.out_channels, module.in_channels * kh * kw)
        if module.binary_input and module.binary_kernel:
            return LayerComplexity(name, "bconv2d", shape, params_1=params, macs_1=macs)
        return LayerComplexity(name, "conv2d", shape, params_32=params, macs_32=macs)
    if isinstance(module, BinaryDense):
        params = module.weight.numel()
        if module.binary_input and module.binary_kernel:
            return LayerComplexity(name, "bdense", shape, params_1=params, macs_1=params)
        return LayerComplexity(name, "dense", shape, params_32=params, macs_32=params)
    if isinstance(module, nn.Conv2d):
        kh, kw = module.kernel_size
        params = sum(p.numel() for p in module.parameters(recurse=False))
        macs = _conv_macs(out.shape, module.out_channels, module.in_channels // module.groups * kh * kw)
        depthwise = module.groups == module.in_channels and module.groups > 1
        kind = "depthwise_conv2d" if depthwise else "conv2d"
        return LayerComplexity(name, kind, shape, params_32=params, macs_32=macs)
    if isinstance(module, nn.Linear):
        params = sum(p.numel() for p in module.parameters(recurse=False))
        return LayerComplexity(name, "dense", shape, params_32=params,
                               macs_32=module.in_features * module.out_features)
    if isinstance(module, nn.modules.batchnorm._BatchNorm):
        return LayerComplexity(name, "batch_norm", shape,
                               params_32=BN_VALUES_PER_CHANNEL * module.num_features)
    if isinstance(module, _FREE_MODULES) or not any(True for _ in module.parameters(recurse=False)):
        return LayerComplexity(name, _kind_name(module), shape)
    raise HbvprError(f"complexity: no counting rule for layer {name!r} ({type(module).__name__})")


def _sum(layers: list[LayerComplexity]) -> dict[str, int]:
    return {key: int(sum(getattr(layer, key) for layer in layers)) for key in COUNT_KEYS}


def model_complexity(model: nn.Module, include_head: bool = False) -> ModelComplexity:
    """Count params/MACs of ``model`` by running one ``[1, *model.input_shape]`` zero input.

    Returns a :class:`ModelComplexity` whose layers are in execution order, named by their
    qualified module names (``first_stage.depthwise``, ``conv2``, ...).
    """
    input_shape = getattr(model, "input_shape", None)
    if input_shape is None:
        raise HbvprError(f"complexity: model {type(model).__name__} has no input_shape")
    if include_head and not hasattr(model, "classify"):
        raise HbvprError(f"complexity: model {getattr(model, 'name', '?')!r} has no head")
    names = {module: name for name, module in model.named_modules()}
    records: list[LayerComplexity] = []

    def hook(module: nn.Module, _inputs, output) -> None:  # a module run twice counts twice
        records.append(_layer_cost(names[module], module, output))

    handles = [m.register_forward_hook(hook) for m in model.modules()
               if not any(True for _ in m.children())]
    was_training = model.training
    try:
        model.eval()
        with torch.no_grad():
            x = torch.zeros(1, *input_shape)
            model.classify(x) if include_head else model(x)
    finally:
        for handle in handles:
            handle.remove()
        model.train(was_training)
    if hasattr(model, "first_stage"):
        first = [r for r in records if r.name == "first_stage" or r.name.startswith("first_stage.")]
    else:
        first = next(([r] for r in records if r.params_32 or r.params_1), [])
    return ModelComplexity(getattr(model, "name", type(model).__name__), records,
                           first_stage=_sum(first), total=_sum(records))


def complexity_of(name: str, include_head: bool = False, head=None) -> ModelComplexity:
    """Build the registered model ``name`` and count it (see :func:`model_complexity`).

    ``head``: a :class:`~hbvpr.models.heads.HeadSpec` for the HB{d}-FN/FloppyNet family (default: the
    authors' full-precision head, counted as 32-bit dense layers with their biases).
    """
    from .registry import create_model

    model = create_model(name) if head is None else create_model(name, head=head)
    result = model_complexity(model, include_head=include_head)
    result.model = name
    return result


def format_millions(macs: int) -> str:
    """Format a MAC count in millions with one decimal, as the paper (``13176900 -> '13.2'``)."""
    return f"{macs / 1e6:.1f}"


def format_layer_table(result: ModelComplexity) -> str:
    """Render one model's per-layer table with first-stage and total rows (MACs in millions)."""
    header = (f"{'layer':<24} {'kind':<17} {'output':<14} {'params 32b':>10} {'params 1b':>10} "
              f"{'MAC 32b (M)':>11} {'MAC 1b (M)':>10}")
    lines = [f"{result.model}", header, "-" * len(header)]

    def row(name: str, kind: str, shape: str, counts: dict[str, int]) -> str:
        return (f"{name:<24} {kind:<17} {shape:<14} {counts['params_32']:>10} "
                f"{counts['params_1']:>10} {format_millions(counts['macs_32']):>11} "
                f"{format_millions(counts['macs_1']):>10}")

    for layer in result.layers:
        shape = "x".join(str(s) for s in layer.output_shape)
        lines.append(row(layer.name, layer.kind, shape, asdict(layer)))
    lines.append("-" * len(header))
    lines.append(row("first stage", "", "", result.first_stage))
    lines.append(row("total", "", "", result.total))
    return "\n".join(lines)


def format_summary_table(results: list[ModelComplexity]) -> str:
    """Render the paper's Table II layout: first-stage params and MACs per model."""
    header = (f"{'model':<12} {'params 32-bit':>13} {'params 1-bit':>12} "
              f"{'MAC 32-bit (M)':>14} {'MAC 1-bit (M)':>13}")
    lines = ["First-stage complexity (the paper's Table II; counted from the module structure)", header, "-" * len(header)]
    for r in results:
        f = r.first_stage
        lines.append(f"{r.model:<12} {f['params_32']:>13} {f['params_1']:>12} "
                     f"{format_millions(f['macs_32']):>14} {format_millions(f['macs_1']):>13}")
    return "\n".join(lines)
