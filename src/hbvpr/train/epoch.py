"""One pass over a data loader (training or validation), and the pieces it runs on.

``run_epoch``: for each batch ``logits = model(x)``, ``loss = cross_entropy(logits, y)`` (mean over the batch);
when training, the Adam step (with ``GradScaler`` under mixed precision) and the latent-weight clip to
[-1, 1]; returns (loss sum, correct, count) summed over all processes. ``Classify`` exposes
``net.classify`` as ``forward`` (so DDP's gradient hooks see the whole network), ``ShardSampler`` shards
evaluation without DistributedSampler's padding, ``make_loader`` builds the DataLoader with its own seeded
generator (never the global torch RNG).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader, Sampler

from ..errors import HbvprError
from ..nn import clip_latent_weights
from . import ddp
from .config import TrainConfig
from .data import check_batch

__all__ = ["Classify", "ShardSampler", "make_loader", "run_epoch"]


class Classify(nn.Module):
    """Expose ``net.classify`` as ``forward`` so that DDP's gradient hooks see the whole network."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net.classify(x)


class ShardSampler(Sampler):
    """Yield ``rank, rank + world, ...`` (evaluation sharding without DistributedSampler's padding)."""

    def __init__(self, n: int, info: ddp.DistInfo):
        self.indices = list(range(info.rank, n, info.world_size))

    def __iter__(self):
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


def make_loader(dataset, batch_size: int, sampler, config: TrainConfig, device: torch.device, seed: int,
            drop_last: bool) -> DataLoader:
    """Return the DataLoader of ``dataset`` (per-process ``batch_size``, ``sampler``, ``seed`` for its workers)."""
    generator = torch.Generator().manual_seed(seed)  # worker base seeds; never the global torch RNG
    return DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=config.num_workers,
                      pin_memory=device.type == "cuda", drop_last=drop_last, generator=generator,
                      persistent_workers=False)


def _progress(iterable, total: int, desc: str, enabled: bool):
    """Return ``iterable`` wrapped in a tqdm bar when ``enabled``."""
    if not enabled:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, leave=False, dynamic_ncols=True)


def run_epoch(model, loader, images, optimizer, scaler, config, device, info, train: bool, desc: str):
    """Return (loss sum, correct, count) over all processes for one pass over ``loader``."""
    totals = torch.zeros(3, dtype=torch.float64)
    use_amp = scaler is not None
    limit = config.max_train_batches if train and config.max_train_batches else None
    n_batches = len(loader) if limit is None else min(limit, len(loader))
    model.train(train)
    with torch.set_grad_enabled(train):
        for step, batch in enumerate(_progress(loader, n_batches, desc, config.progress and info.is_main)):
            if limit is not None and step >= limit:
                break
            x, y = check_batch(batch, images, skip_bad_images=config.skip_bad_images)
            if len(y) == 0:
                continue
            x = x.to(device, non_blocking=True)
            y = y.to(device, non_blocking=True)
            with torch.autocast(device_type=device.type, dtype=torch.float16, enabled=use_amp):
                logits = model(x)
                loss = F.cross_entropy(logits.float(), y)
            if train:
                optimizer.zero_grad(set_to_none=True)
                if use_amp:
                    scaler.scale(loss).backward()
                    scaler.step(optimizer)
                    scaler.update()
                else:
                    loss.backward()
                    optimizer.step()
                if config.clip_latent:
                    clip_latent_weights(model)
            loss_value = float(loss.detach())
            if not math.isfinite(loss_value):
                raise HbvprError(f"training diverged: loss is {loss_value} at {desc}, step {step}")
            correct = float((logits.detach().argmax(1) == y).sum())
            totals += torch.tensor([loss_value * len(y), correct, len(y)], dtype=torch.float64)
    return ddp.all_reduce_sum(totals.to(device), info).cpu()
