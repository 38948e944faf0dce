"""Train an HB{d}-FN / FloppyNet classifier on Places365-style data (the authors' recipes by default).

One epoch: ``sampler.set_epoch(e)`` → for each global batch: ``logits = model.classify(x)``,
``loss = cross_entropy(logits, y)`` (mean over the batch), Adam step (Keras' eps 1e-7), latent-weight clip
to [-1, 1] (:func:`hbvpr.nn.clip_latent_weights`) → validation loss/top-1 → the Keras-equivalent plateau
scheduler's ``step(val_loss)`` if the recipe has one (:func:`hbvpr.train.recipes.make_plateau`) →
CSV row → checkpoints (``last.pt`` every epoch, ``best.pt`` when validation top-1 improves,
``epoch_NNN.pt`` every ``keep_every`` epochs), all written atomically by rank 0.

Reproducibility: the sample order is ``DistributedSampler(seed=config.seed)`` with ``set_epoch`` (also for a
single process: ``num_replicas=1``), augmentation draws depend only on ``(seed, epoch, index)``, and the
checkpoint holds model, optimizer, scheduler, scaler and RNG states, so ``resume`` from epoch k continues
bit-for-bit like the uninterrupted run (same device, thread count and world size).

Distributed: see :mod:`hbvpr.train.ddp` for the ``torchrun`` commands. Mixed precision
(``torch.autocast(float16)`` + ``GradScaler``) is used on CUDA when ``config.amp``; never on CPU.
"""

from __future__ import annotations

import csv
import io
import dataclasses
import math
import os
import random
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader, DistributedSampler, Sampler

from ..errors import HbvprError
from ..fileio import write_text
from ..nn import clip_latent_weights
from . import ddp
from .checkpoint import capture_rng_state, load_checkpoint, restore_rng_state, save_checkpoint
from .config import TrainConfig, augment_settings, head_spec, validate
from .data import ImageList, PlacesDataset, check_batch, read_file_list, scan_class_folders, scan_dataset
from .recipes import DEFAULT_MODEL, make_plateau, resolve

LOG_FIELDS = ["epoch", "train_loss", "train_acc", "val_loss", "val_acc", "lr", "epoch_s", "train_images_per_s"]


@dataclass
class TrainResult:
    """What a run produced: per-epoch ``history`` rows (see ``LOG_FIELDS``) and the files written."""

    history: list[dict]
    out_dir: Path
    last_checkpoint: Path | None
    best_checkpoint: Path | None
    best_acc: float
    model: nn.Module = field(repr=False)


class _Classify(nn.Module):
    """Expose ``net.classify`` as ``forward`` so that DDP's gradient hooks see the whole network."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net.classify(x)


class _ShardSampler(Sampler):
    """Yield ``rank, rank + world, ...`` (evaluation sharding without DistributedSampler's padding)."""

    def __init__(self, n: int, info: ddp.DistInfo):
        self.indices = list(range(info.rank, n, info.world_size))

    def __iter__(self):
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


# ---- model construction ---------------------------------------------------------------------

def _graph_model_name(graph) -> str:
    """Return the registry name of the architecture an engine graph encodes (HB{d}-FN or FloppyNet)."""
    first = graph.ops[0]
    if first.kind == "depthwise_conv2d":
        return f"HB{int(first.params['depth_multiplier'])}-FN"
    if first.kind == "conv2d":
        return "FloppyNet"
    raise HbvprError(f"model {graph.name}: cannot tell its architecture (first op {first.kind})")


def _init_state(path: Path) -> tuple[str | None, dict]:
    """Return (architecture name or None, body state_dict) of a ``--init`` source (.tflite/.hbvpr/.pt)."""
    suffix = path.suffix.lower()
    if not path.is_file():
        raise HbvprError(f"--init file not found: {path}")
    if suffix in (".tflite", ".hbvpr"):
        from ..formats.loader import read_model_graph
        from ..models.torch_bridge import graph_to_torch

        graph = read_model_graph(path)
        name = _graph_model_name(graph)
        return name, graph_to_torch(graph, name).state_dict()
    state = load_checkpoint(path)
    return state.get("model_name"), state["model"]


def init_architecture(path: str) -> str:
    """Return the registry name of the network in a ``--init`` file (.tflite / .hbvpr / checkpoint)."""
    name, _ = _init_state(Path(path))
    if not name:
        raise HbvprError(f"--init {path} does not name its model; pass --model")
    return name


def build_model(config: TrainConfig, num_classes: int) -> tuple[nn.Module, str]:
    """Create ``config.model`` with a ``num_classes`` head; load the ``config.init`` body weights if set.

    The head (``head.*``, built per ``config.head``/``head_units``) is always freshly initialised; every
    other parameter/buffer must come from the init source. Returns (model, model name).
    """
    from ..models.registry import create_model

    init_name, init_body = (None, None)
    if config.init:
        init_name, init_body = _init_state(Path(config.init))
    name = config.model or init_name or DEFAULT_MODEL
    if init_name and config.model and config.model != init_name:
        raise HbvprError(f"--init {config.init} holds a {init_name} network, but --model is {config.model}")
    model = create_model(name, num_classes=num_classes, head=head_spec(config))
    if init_body is not None:
        body = {k: v for k, v in init_body.items() if not k.startswith("head.")}
        expected = {k for k in model.state_dict() if not k.startswith("head.")}
        missing = sorted(expected - set(body))
        if missing:
            raise HbvprError(f"--init {config.init} lacks weights for {', '.join(missing[:5])}")
        try:
            model.load_state_dict(body, strict=False)
        except RuntimeError as exc:
            raise HbvprError(f"--init {config.init} does not fit {name}: {str(exc).splitlines()[0]}") from None
    return model, name


# ---- data -----------------------------------------------------------------------------------

def _val_images(config: TrainConfig, classes: list[str]) -> ImageList | None:
    if config.val_data:
        root = Path(config.val_data)
        if root.is_file():
            return read_file_list(root, root.parent, classes=classes)
        if (root / "val").is_dir() or any((root / n).is_file() for n in ("places365_val.txt",)):
            return scan_dataset(root, "val", skip_bad_images=config.skip_bad_images, classes=classes)
        return scan_class_folders(root, skip_bad_images=config.skip_bad_images, classes=classes)
    try:
        return scan_dataset(Path(config.data), "val", skip_bad_images=config.skip_bad_images, classes=classes)
    except HbvprError as exc:
        if "no 'val' split" not in str(exc):
            raise
        return None


def _loader(dataset, batch_size: int, sampler, config: TrainConfig, device: torch.device, seed: int,
            drop_last: bool) -> DataLoader:
    generator = torch.Generator().manual_seed(seed)  # worker base seeds; never the global torch RNG
    return DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=config.num_workers,
                      pin_memory=device.type == "cuda", drop_last=drop_last, generator=generator,
                      persistent_workers=False)


# ---- logging ----------------------------------------------------------------------------------

def _write_log(path: Path, history: list[dict]) -> None:
    """Rewrite the CSV log (header + one row per epoch of ``history``) atomically: never a torn row."""
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=LOG_FIELDS)
    writer.writeheader()
    for row in history:
        writer.writerow({k: row.get(k, "") for k in LOG_FIELDS})
    write_text(path, text.getvalue(), "training log")


def _tensorboard(out_dir: Path, enabled: bool):
    if not enabled:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        warnings.warn("tensorboard is not installed; logging to log.csv only", stacklevel=2)
        return None
    return SummaryWriter(str(out_dir / "tensorboard"))


def _progress(iterable, total: int, desc: str, enabled: bool):
    if not enabled:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, leave=False, dynamic_ncols=True)


# ---- the loop ---------------------------------------------------------------------------------

def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


def _run_epoch(model, loader, images, optimizer, scaler, config, device, info, train: bool, desc: str):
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


def train(config: TrainConfig, *, resume: str | None = None) -> TrainResult:
    """Train per ``config``, resuming from the checkpoint ``resume`` (file or output folder) if given.

    ``config`` is resolved against its recipe first (:func:`hbvpr.train.recipes.resolve`; with ``--init``
    and no ``model`` the file's architecture names the model); the CLI starts from the checkpoint's stored
    config and applies explicit flags on top, e.g. a larger ``epochs``. Returns the per-epoch history and
    the checkpoint paths.
    """
    if not config.model and config.init and resume is None:
        config = dataclasses.replace(config, model=init_architecture(config.init))
    config = resolve(config)
    validate(config)
    device = ddp.resolve_device(config.device, ddp.env_int("LOCAL_RANK", 0))
    info = ddp.init_distributed(device)
    try:
        return _train(config, resume, device, info)
    finally:
        ddp.shutdown_distributed()


def _train(config: TrainConfig, resume: str | None, device: torch.device, info: ddp.DistInfo) -> TrainResult:
    if config.batch_size % info.world_size:
        raise HbvprError(f"batch_size {config.batch_size} is not divisible by the {info.world_size} processes")
    if config.deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # required by deterministic cuBLAS
        torch.use_deterministic_algorithms(True)
    _seed_everything(config.seed)
    out_dir = Path(config.out)

    train_images = scan_dataset(Path(config.data), "train", skip_bad_images=config.skip_bad_images)
    val_images = _val_images(config, train_images.classes)
    num_classes = config.num_classes or len(train_images.classes)
    if max(train_images.labels) >= num_classes:
        raise HbvprError(f"num_classes {num_classes} is smaller than the dataset's {len(train_images.classes)}")
    local_batch = config.batch_size // info.world_size
    if len(train_images) < config.batch_size:
        raise HbvprError(f"dataset {config.data} has {len(train_images)} training images, fewer than one "
                         f"batch ({config.batch_size})")
    if val_images is None and info.is_main:
        warnings.warn(f"no validation split found in {config.data}; using the training loss/accuracy "
                      "for the learning-rate schedule and best.pt", stacklevel=2)

    state = load_checkpoint(resume) if resume else None
    if state is None:
        net, model_name = build_model(config, num_classes)
    else:  # the checkpoint supplies every weight: do not re-read --init
        stored_name = str(state.get("model_name") or "")
        net, model_name = build_model(dataclasses.replace(config, init="", model=config.model or stored_name),
                                      num_classes)
        if state.get("model_name") != model_name:
            raise HbvprError(f"checkpoint {resume} is for {state.get('model_name')}, not {model_name}")
        try:
            net.load_state_dict(state["model"])
        except RuntimeError as exc:
            raise HbvprError(f"checkpoint {resume} does not fit {model_name} with {num_classes} classes: "
                             f"{str(exc).splitlines()[0]}") from None
    net = ddp.prepare_batchnorm(net, device, distributed=info.distributed, sync=config.sync_bn)
    net.to(device)
    module: nn.Module = _Classify(net)
    if info.distributed:
        from torch.nn.parallel import DistributedDataParallel

        module = DistributedDataParallel(module, device_ids=[device.index] if device.type == "cuda" else None)

    optimizer = torch.optim.Adam(net.parameters(), lr=config.lr, betas=(0.9, 0.999), eps=config.adam_eps,
                                 weight_decay=config.weight_decay)
    scheduler = make_plateau(optimizer, config)
    scaler = torch.amp.GradScaler("cuda") if (config.amp and device.type == "cuda") else None

    start_epoch, best_acc, history = 0, -1.0, []
    sampler_seed = config.seed
    if state is not None:
        try:
            optimizer.load_state_dict(state["optimizer"])
            if scheduler is not None:
                scheduler.load_state_dict(state["scheduler"])
            if scaler is not None and state.get("scaler"):
                scaler.load_state_dict(state["scaler"])
        except (KeyError, ValueError, RuntimeError) as exc:
            raise HbvprError(f"checkpoint {resume}: cannot restore the optimizer/scheduler ({exc})") from None
        start_epoch = int(state["epoch"])
        best_acc = float(state.get("best_acc", -1.0))
        history = list(state.get("history", []))
        sampler_seed = restore_rng_state(state["rng"])
        if start_epoch >= config.epochs and info.is_main:
            warnings.warn(f"checkpoint {resume} has already completed {start_epoch} of {config.epochs} "
                          "epochs; nothing to do (raise --epochs to continue)", stacklevel=2)

    train_ds = PlacesDataset(train_images, augment=augment_settings(config), seed=config.seed)
    train_sampler = DistributedSampler(train_ds, num_replicas=info.world_size, rank=info.rank, shuffle=True,
                                       seed=sampler_seed, drop_last=True)
    val_ds = PlacesDataset(val_images, augment=None) if val_images is not None else None

    if info.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
        n_val = len(val_images) if val_images is not None else "no"
        print(f"training {model_name} on {device} ({info.world_size} process(es)): {len(train_images)} training "
              f"images, {num_classes} classes, {n_val} validation images; batch {config.batch_size}, epochs "
              f"{start_epoch + 1}-{config.epochs}, lr {config.lr:g}; checkpoints in {out_dir}"
              + (f" (resumed from {resume})" if state is not None else ""), flush=True)
    writer = _tensorboard(out_dir, config.tensorboard) if info.is_main else None
    last_path = best_path = None
    for epoch in range(start_epoch, config.epochs):
        t0 = time.perf_counter()
        train_sampler.set_epoch(epoch)
        train_ds.set_epoch(epoch)
        loader = _loader(train_ds, local_batch, train_sampler, config, device, config.seed + epoch, True)
        tr = _run_epoch(module, loader, train_images, optimizer, scaler, config, device, info, True,
                        f"epoch {epoch + 1}/{config.epochs} train")
        train_s = time.perf_counter() - t0
        if val_ds is not None:
            vloader = _loader(val_ds, local_batch, _ShardSampler(len(val_ds), info), config, device, 0, False)
            va = _run_epoch(module, vloader, val_images, None, None, config, device, info, False,
                            f"epoch {epoch + 1}/{config.epochs} val")
        else:
            va = tr
        row = {"epoch": epoch + 1, "train_loss": float(tr[0] / tr[2]), "train_acc": float(tr[1] / tr[2]),
               "val_loss": float(va[0] / max(va[2], 1)), "val_acc": float(va[1] / max(va[2], 1)),
               "lr": optimizer.param_groups[0]["lr"], "epoch_s": time.perf_counter() - t0,
               "train_images_per_s": float(tr[2]) / train_s if train_s > 0 else 0.0}
        if scheduler is not None:
            scheduler.step(row["val_loss"])
        history.append(row)
        improved = row["val_acc"] > best_acc
        best_acc = max(best_acc, row["val_acc"])
        if info.is_main:
            _write_log(out_dir / "log.csv", history)
            if writer is not None:
                for key in ("train_loss", "train_acc", "val_loss", "val_acc", "lr", "train_images_per_s"):
                    writer.add_scalar(key, row[key], epoch + 1)
            payload = {
                "model": {k: v.detach().cpu() for k, v in net.state_dict().items()},
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict() if scheduler is not None else {},
                "scaler": scaler.state_dict() if scaler is not None else {},
                "epoch": epoch + 1, "best_acc": best_acc, "history": history,
                "config": config.to_dict(), "model_name": model_name, "num_classes": num_classes,
                "classes": list(train_images.classes), "world_size": info.world_size,
                "rng": capture_rng_state(sampler_seed),
            }
            last_path = save_checkpoint(payload, out_dir / "last.pt")
            if improved:
                best_path = save_checkpoint(payload, out_dir / "best.pt")
            if config.keep_every and (epoch + 1) % config.keep_every == 0:
                save_checkpoint(payload, out_dir / f"epoch_{epoch + 1:03d}.pt")
            print(f"epoch {epoch + 1}/{config.epochs}: train loss {row['train_loss']:.4f} acc "
                  f"{row['train_acc']:.3f} | val loss {row['val_loss']:.4f} acc {row['val_acc']:.3f} | "
                  f"lr {row['lr']:.2e} | {row['train_images_per_s']:.1f} img/s", flush=True)
        ddp.barrier(info)
    if writer is not None:
        writer.close()
    if info.is_main and best_path is None and (out_dir / "best.pt").exists():
        best_path = out_dir / "best.pt"
    return TrainResult(history=history, out_dir=out_dir, last_checkpoint=last_path, best_checkpoint=best_path,
                       best_acc=best_acc, model=net)
