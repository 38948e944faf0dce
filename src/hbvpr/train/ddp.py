"""Distributed data parallel helpers: ``torchrun`` (env://) setup, rank-0 gating, CPU-capable sync batch norm.

Launch (``hbvpr train`` reads ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``/``PORT`` that
``torchrun`` sets; the backend is NCCL on CUDA and gloo on CPU)::

    # one machine, 4 GPUs (global batch 24 = 4 x 6)
    torchrun --standalone --nproc_per_node 4 -m hbvpr.cli train --data places365 --out runs/hb12
    # two machines, 8 GPUs each; run on both, with NODE_RANK 0 and 1
    torchrun --nnodes 2 --node_rank $NODE_RANK --nproc_per_node 8 \\
        --rdzv_backend c10d --rdzv_endpoint HOST0:29500 -m hbvpr.cli train --data places365 --batch-size 192
    # CPU only, 2 processes (gloo)
    torchrun --standalone --nproc_per_node 2 -m hbvpr.cli train --data places365 --device cpu

The global batch (``--batch-size``) is split evenly across processes. Batch-norm statistics are computed
over the global batch (``sync_bn``, default on): ``torch.nn.SyncBatchNorm`` on CUDA, :class:`GlobalBatchNorm`
(float64 sums, differentiable all-reduce) on CPU, so an N-process run follows the same maths as
a single-process run with the same global batch.
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn

from ..errors import HbvprError


@dataclass(frozen=True)
class DistInfo:
    """Where this process stands: ``rank`` of ``world_size`` processes, ``local_rank`` on its node."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        """True on the process that writes checkpoints and logs (rank 0)."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        """True when more than one process takes part."""
        return self.world_size > 1


def env_int(name: str, default: int) -> int:
    """Return the integer environment variable ``name`` (``default`` if unset); HbvprError if not an int."""
    value = os.environ.get(name)
    if value is None:
        return default
    try:
        return int(value)
    except ValueError:
        raise HbvprError(f"environment variable {name}={value!r} is not an integer") from None


def resolve_device(spec: str, local_rank: int) -> torch.device:
    """Return the device for ``spec`` ("auto" | "cpu" | "cuda" | "cuda:N"); under DDP cuda means cuda:LOCAL_RANK."""
    if spec == "auto":
        spec = "cuda" if torch.cuda.is_available() else "cpu"
    if spec.startswith("cuda"):
        if not torch.cuda.is_available():
            raise HbvprError(f"device '{spec}' requested but CUDA is not available")
        return torch.device(spec if ":" in spec else f"cuda:{local_rank}")
    if spec != "cpu":
        raise HbvprError(f"unknown device '{spec}' (use auto, cpu, cuda or cuda:N)")
    return torch.device("cpu")


def init_distributed(device: torch.device) -> DistInfo:
    """Join the process group set up by ``torchrun`` (env://) if ``WORLD_SIZE`` > 1; else single-process."""
    world = env_int("WORLD_SIZE", 1)
    if world <= 1:
        return DistInfo()
    info = DistInfo(env_int("RANK", 0), world, env_int("LOCAL_RANK", 0))
    if not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group(backend=backend, init_method="env://",
                                timeout=datetime.timedelta(minutes=30))
    return info


def shutdown_distributed() -> None:
    """Leave the process group (if any)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def all_reduce_sum(values: torch.Tensor, info: DistInfo) -> torch.Tensor:
    """Return ``values`` summed over all processes (unchanged when single-process)."""
    if info.distributed:
        values = values.clone()
        dist.all_reduce(values, op=dist.ReduceOp.SUM)
    return values


def barrier(info: DistInfo) -> None:
    """Wait for all processes (no-op when single-process)."""
    if info.distributed:
        dist.barrier()


class GlobalBatchNorm(nn.modules.batchnorm._BatchNorm):
    """Batch norm with float64 training statistics, optionally over all DDP processes (CPU/gloo or CUDA).

    Training, input ``[N, C, ...]``: per-channel ``S1 = Σx``, ``S2 = Σx²``, ``n`` in float64 (exact for the
    integer-valued outputs of binary layers), summed over processes with a differentiable all-reduce when
    ``sync``; ``mean = S1/n``, ``var = S2/n − mean²`` (biased, as BatchNorm normalises), both rounded to the
    input dtype; ``y = (x − mean)·rsqrt(var + eps)·γ + β``; running stats updated with ``var·n/(n−1)``.
    Evaluation: the running statistics, exactly as ``nn.BatchNorm``. Same parameters and buffers.

    Why not ``nn.BatchNorm``: binary layers give integer activations, so ``x == mean`` ties are common
    (e.g. the head's ``BatchNorm1d`` over 24 samples) and the next ``ste_sign`` flips on the last bit of
    ``mean``. Exact float64 sums make a 1-process and an N-process run compute the same ``mean``.
    """

    def __init__(self, num_features: int, eps: float = 1e-5, momentum: float | None = 0.1,
                 affine: bool = True, track_running_stats: bool = True, sync: bool = True):
        super().__init__(num_features, eps, momentum, affine, track_running_stats)
        self.sync = bool(sync)

    def _check_input_dim(self, input: torch.Tensor) -> None:
        if input.dim() < 2:
            raise HbvprError(f"batch norm expects [N, C, ...], got {list(input.shape)}")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self._check_input_dim(x)
        if not self.training:
            return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias,
                                not self.track_running_stats, 0.0, self.eps)
        dims = [0, *range(2, x.dim())]
        xd = x.double()
        count = torch.tensor([x.numel() // x.shape[1]], dtype=torch.float64, device=x.device)
        stats = torch.cat([xd.sum(dims), (xd * xd).sum(dims), count])
        if self.sync and dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
            from torch.distributed.nn.functional import all_reduce

            stats = all_reduce(stats)
        c = x.shape[1]
        n = stats[-1]
        mean = stats[:c] / n
        var = (stats[c : 2 * c] / n - mean * mean).clamp_min(0)
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                unbiased = (var * (n / (n - 1).clamp_min(1))).to(self.running_var.dtype)
                self.running_mean.mul_(1 - m).add_(mean.detach().to(self.running_mean.dtype), alpha=m)
                self.running_var.mul_(1 - m).add_(unbiased.detach(), alpha=m)
        shape = [1, c] + [1] * (x.dim() - 2)
        mean, var = mean.to(x.dtype), var.to(x.dtype)
        y = (x - mean.view(shape)) * torch.rsqrt(var + self.eps).view(shape)
        if self.affine:
            y = y * self.weight.view(shape) + self.bias.view(shape)
        return y


def prepare_batchnorm(model: nn.Module, device: torch.device, *, distributed: bool, sync: bool) -> nn.Module:
    """Return ``model`` with the batch norms used for training on ``device``.

    CPU: every BatchNorm becomes a :class:`GlobalBatchNorm` (synchronised across processes when
    ``distributed and sync``), so 1-process and N-process runs agree. CUDA: ``torch.nn.SyncBatchNorm``
    when ``distributed and sync``, else unchanged. The state_dict keys do not change.
    """
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(model) if (distributed and sync) else model
    return _convert_cpu(model, sync=distributed and sync)


def _convert_cpu(module: nn.Module, sync: bool) -> nn.Module:
    if isinstance(module, nn.modules.batchnorm._BatchNorm) and not isinstance(module, GlobalBatchNorm):
        new = GlobalBatchNorm(module.num_features, module.eps, module.momentum, module.affine,
                              module.track_running_stats, sync=sync)
        if module.affine:
            with torch.no_grad():
                new.weight.copy_(module.weight)
                new.bias.copy_(module.bias)
        if module.track_running_stats:
            new.running_mean.copy_(module.running_mean)
            new.running_var.copy_(module.running_var)
            new.num_batches_tracked.copy_(module.num_batches_tracked)
        new.train(module.training)
        return new
    for name, child in list(module.named_children()):
        setattr(module, name, _convert_cpu(child, sync))
    return module
