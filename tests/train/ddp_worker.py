"""A torch.multiprocessing worker: one DDP step of HB1-FN on its half of a batch (for test_train.py)."""

from __future__ import annotations

import os

import torch
import torch.distributed as dist
import torch.nn.functional as F


def one_step_gradients(rank: int, world: int, port: int, x: torch.Tensor, y: torch.Tensor, out: str) -> None:
    """Compute DDP gradients of the mean cross-entropy for samples ``rank::world``; rank 0 saves them."""
    from hbvpr.models.registry import create_model
    from hbvpr.train.ddp import prepare_batchnorm
    from hbvpr.train.epoch import Classify as _Classify

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        torch.manual_seed(0)
        net = prepare_batchnorm(create_model("HB1-FN", num_classes=4), torch.device("cpu"),
                                distributed=True, sync=True)
        model = torch.nn.parallel.DistributedDataParallel(_Classify(net))
        F.cross_entropy(model(x[rank::world]), y[rank::world]).backward()
        if rank == 0:
            torch.save({n: p.grad for n, p in net.named_parameters()}, out)
    finally:
        dist.destroy_process_group()
