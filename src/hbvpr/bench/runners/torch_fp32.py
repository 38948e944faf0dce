"""The ``torch_fp32`` backend: the same architecture in PyTorch float32 (binarization removed), random weights."""

from __future__ import annotations

import time

import numpy as np

from ...errors import HbvprError
from .base import INPUT_HW, RANDOM_WEIGHTS, Runner, engine_input

__all__ = ["TorchFp32Runner", "float_twin"]


def float_twin(model):
    """Return ``model`` with every ``BinaryConv2d`` replaced by a float32 ``nn.Conv2d`` of the same shape.

    SAME padding becomes explicit zero padding of the same size (TF rule, odd pixel bottom/right), so
    every layer's output shape is unchanged; quantizers disappear. Weights are the conv's default init.
    """
    from torch import nn

    from ...nn.layers import BinaryConv2d, same_padding

    class SamePadConv(nn.Module):
        """Zero-pad to TF SAME for a fixed input size, then a float conv (computed per forward)."""

        def __init__(self, conv: nn.Conv2d):
            super().__init__()
            self.conv = conv

        def forward(self, x):
            kh, kw = self.conv.kernel_size
            sh, sw = self.conv.stride
            top, bottom = same_padding(x.shape[-2], kh, sh)
            left, right = same_padding(x.shape[-1], kw, sw)
            if top == bottom == left == right == 0:
                return self.conv(x)
            return self.conv(nn.functional.pad(x, (left, right, top, bottom)))

    def replace(parent: nn.Module) -> None:
        for name, child in parent.named_children():
            if isinstance(child, BinaryConv2d):
                conv = nn.Conv2d(child.in_channels, child.out_channels, child.kernel_size,
                                 stride=child.stride, bias=False)
                if child.padding == "same":
                    kh, kw = child.kernel_size
                    if child.stride == (1, 1) and kh % 2 == 1 and kw % 2 == 1:
                        conv = nn.Conv2d(child.in_channels, child.out_channels, child.kernel_size,
                                         stride=1, padding=(kh // 2, kw // 2), bias=False)
                    else:
                        conv = SamePadConv(conv)
                setattr(parent, name, conv)
            else:
                replace(child)

    replace(model)
    return model


class TorchFp32Runner(Runner):
    """The same architecture in PyTorch float32 (binarization removed), random weights."""

    backend = "torch_fp32"
    weights = RANDOM_WEIGHTS

    def __init__(self, source: str, architecture: str):
        super().__init__(source)
        import torch

        from ...models import create_model

        self._torch = torch
        reference = create_model(architecture, num_classes=None).eval()
        self.net = float_twin(create_model(architecture, num_classes=None)).eval()
        x = torch.zeros(1, 3, *INPUT_HW)
        with torch.inference_mode():
            want, got = tuple(reference(x).shape), tuple(self.net(x).shape)
        if want != got:
            raise HbvprError(f"torch_fp32 twin of {architecture} changed the output shape {want} -> {got}")
        self.notes.append(
            f"torch_fp32 {self.model}: architecture {architecture} with float32 nn.Conv2d in place of "
            f"every binary conv, {RANDOM_WEIGHTS}, eval + inference_mode, NCHW float32 input"
        )
        self._starts: dict[str, int] = {}
        self._times: list[dict] = []
        self._hooks = []
        for name, module in self.net.named_modules():
            if name and not any(True for _ in module.children()):
                stage = "first" if name.startswith("first_stage") else "rest"
                self._hooks.append(module.register_forward_pre_hook(self._pre(name)))
                self._hooks.append(module.register_forward_hook(self._post(name, type(module).__name__, stage)))

    def _pre(self, name):
        def hook(module, args):
            self._starts[name] = time.perf_counter_ns()
        return hook

    def _post(self, name, kind, stage):
        def hook(module, args, output):
            ms = (time.perf_counter_ns() - self._starts[name]) / 1e6
            self._times.append({"name": name, "kind": kind, "stage": stage, "ms": ms})
        return hook

    def prepare(self, threads, batch):
        torch = self._torch
        torch.set_num_threads(threads)
        x = torch.from_numpy(np.ascontiguousarray(engine_input(batch).transpose(0, 3, 1, 2)))
        net = self.net

        def call():
            self._times = []
            with torch.inference_mode():
                return net(x)

        return call

    def layer_times(self):
        return list(self._times)

    def close(self):
        for h in self._hooks:
            h.remove()
        self._hooks = []
