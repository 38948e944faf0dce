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

The parts: :mod:`.model` builds the network (``--init``), :mod:`.epoch` runs one pass over a loader; here a
run is started (``_start_run``: data, network, optimizer, or a checkpoint's state), then each epoch is
trained, validated and recorded (``_epoch``, ``_record``).
"""

from __future__ import annotations

import csv
import io
import dataclasses
import os
import random
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import DistributedSampler

from ..errors import ConfigError, HbvprError
from ..fileio import write_text
from . import ddp
from .checkpoint import capture_rng_state, load_checkpoint, restore_rng_state, save_checkpoint
from .config import TrainConfig, augment_settings, validate
from .data import ImageList, PlacesDataset, read_file_list, scan_class_folders, scan_dataset
from .epoch import Classify, ShardSampler, make_loader, run_epoch
from .model import build_model, init_architecture
from .recipes import make_plateau, resolve

__all__ = ["LOG_FIELDS", "TrainResult", "build_model", "init_architecture", "train"]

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


# ---- the loop ---------------------------------------------------------------------------------

def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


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


@dataclass
class _Run:
    """One training run's parts: settings, process group, data, network (``net``; ``module`` is what is
    called, DDP-wrapped when distributed), optimizer, scheduler, scaler, and what it has done so far."""

    config: TrainConfig
    device: torch.device
    info: ddp.DistInfo
    train_images: ImageList
    val_images: ImageList | None
    num_classes: int
    net: nn.Module
    model_name: str
    module: nn.Module = None
    optimizer: torch.optim.Optimizer = None
    scheduler: object = None
    scaler: object = None
    start_epoch: int = 0
    best_acc: float = -1.0
    history: list = field(default_factory=list)
    sampler_seed: int = 0


def _load_data(config: TrainConfig, info: ddp.DistInfo) -> tuple[ImageList, ImageList | None, int]:
    """Return (training images, validation images or None, number of classes); check them against the batch."""
    train_images = scan_dataset(Path(config.data), "train", skip_bad_images=config.skip_bad_images)
    val_images = _val_images(config, train_images.classes)
    num_classes = config.num_classes or len(train_images.classes)
    if max(train_images.labels) >= num_classes:
        raise ConfigError(f"num_classes {num_classes} is smaller than the dataset's {len(train_images.classes)}",
                          "num_classes")
    if len(train_images) < config.batch_size:
        raise ConfigError(f"dataset {config.data} has {len(train_images)} training images, fewer than one "
                          f"batch (batch_size {config.batch_size})", "batch_size")
    if val_images is None and info.is_main:
        warnings.warn(f"no validation split found in {config.data}; using the training loss/accuracy "
                      "for the learning-rate schedule and best.pt", stacklevel=3)
    return train_images, val_images, num_classes


def _network(config: TrainConfig, state: dict | None, resume: str | None, num_classes: int):
    """Return (network, model name): built per ``config``, or from the checkpoint ``state`` when resuming."""
    if state is None:
        return build_model(config, num_classes)
    # the checkpoint supplies every weight: do not re-read --init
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
    return net, model_name


def _prepare(run: _Run) -> None:
    """Place the network on its device (batch norm per DDP), wrap it, and create optimizer, scheduler, scaler."""
    config, device = run.config, run.device
    run.net = ddp.prepare_batchnorm(run.net, device, distributed=run.info.distributed, sync=config.sync_bn)
    run.net.to(device)
    run.module = Classify(run.net)
    if run.info.distributed:
        from torch.nn.parallel import DistributedDataParallel

        run.module = DistributedDataParallel(run.module, device_ids=[device.index] if device.type == "cuda" else None)
    run.optimizer = torch.optim.Adam(run.net.parameters(), lr=config.lr, betas=(0.9, 0.999), eps=config.adam_eps,
                                     weight_decay=config.weight_decay)
    run.scheduler = make_plateau(run.optimizer, config)
    run.scaler = torch.amp.GradScaler("cuda") if (config.amp and device.type == "cuda") else None
    run.sampler_seed = config.seed


def _restore(run: _Run, state: dict, resume: str) -> None:
    """Continue ``run`` from a checkpoint: optimizer, scheduler, scaler, epoch, history and RNG states."""
    try:
        run.optimizer.load_state_dict(state["optimizer"])
        if run.scheduler is not None:
            run.scheduler.load_state_dict(state["scheduler"])
        if run.scaler is not None and state.get("scaler"):
            run.scaler.load_state_dict(state["scaler"])
    except (KeyError, ValueError, RuntimeError) as exc:
        raise HbvprError(f"checkpoint {resume}: cannot restore the optimizer/scheduler ({exc})") from None
    run.start_epoch = int(state["epoch"])
    run.best_acc = float(state.get("best_acc", -1.0))
    run.history = list(state.get("history", []))
    run.sampler_seed = restore_rng_state(state["rng"])
    if run.start_epoch >= run.config.epochs and run.info.is_main:
        warnings.warn(f"checkpoint {resume} has already completed {run.start_epoch} of {run.config.epochs} "
                      "epochs; nothing to do (raise --epochs to continue)", stacklevel=3)


def _start_run(config: TrainConfig, resume: str | None, device: torch.device, info: ddp.DistInfo) -> _Run:
    """Return a prepared run: settings checked, data scanned, network built or restored from ``resume``."""
    if config.batch_size % info.world_size:
        raise ConfigError(f"batch_size {config.batch_size} is not divisible by the {info.world_size} processes",
                          "batch_size")
    if config.deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # required by deterministic cuBLAS
        torch.use_deterministic_algorithms(True)
    _seed_everything(config.seed)
    train_images, val_images, num_classes = _load_data(config, info)
    state = load_checkpoint(resume) if resume else None
    net, model_name = _network(config, state, resume, num_classes)
    run = _Run(config, device, info, train_images, val_images, num_classes, net, model_name)
    _prepare(run)
    if state is not None:
        _restore(run, state, resume)
    return run


def _epoch(run: _Run, epoch: int, train_ds, train_sampler, val_ds) -> dict:
    """Train one epoch and validate; return its log row (see ``LOG_FIELDS``)."""
    config, info = run.config, run.info
    local_batch = config.batch_size // info.world_size
    t0 = time.perf_counter()
    train_sampler.set_epoch(epoch)
    train_ds.set_epoch(epoch)
    loader = make_loader(train_ds, local_batch, train_sampler, config, run.device, config.seed + epoch, True)
    tr = run_epoch(run.module, loader, run.train_images, run.optimizer, run.scaler, config, run.device, info, True,
                    f"epoch {epoch + 1}/{config.epochs} train")
    train_s = time.perf_counter() - t0
    if val_ds is not None:
        vloader = make_loader(val_ds, local_batch, ShardSampler(len(val_ds), info), config, run.device, 0, False)
        va = run_epoch(run.module, vloader, run.val_images, None, None, config, run.device, info, False,
                        f"epoch {epoch + 1}/{config.epochs} val")
    else:
        va = tr
    return {"epoch": epoch + 1, "train_loss": float(tr[0] / tr[2]), "train_acc": float(tr[1] / tr[2]),
            "val_loss": float(va[0] / max(va[2], 1)), "val_acc": float(va[1] / max(va[2], 1)),
            "lr": run.optimizer.param_groups[0]["lr"], "epoch_s": time.perf_counter() - t0,
            "train_images_per_s": float(tr[2]) / train_s if train_s > 0 else 0.0}


def _payload(run: _Run, epoch: int) -> dict:
    """Return the checkpoint of ``run`` after ``epoch`` (0-based): weights, optimizer, RNG and the settings."""
    return {
        "model": {k: v.detach().cpu() for k, v in run.net.state_dict().items()},
        "optimizer": run.optimizer.state_dict(),
        "scheduler": run.scheduler.state_dict() if run.scheduler is not None else {},
        "scaler": run.scaler.state_dict() if run.scaler is not None else {},
        "epoch": epoch + 1, "best_acc": run.best_acc, "history": run.history,
        "config": run.config.to_dict(), "model_name": run.model_name, "num_classes": run.num_classes,
        "classes": list(run.train_images.classes), "world_size": run.info.world_size,
        "rng": capture_rng_state(run.sampler_seed),
    }


def _record(run: _Run, epoch: int, row: dict, improved: bool, writer) -> tuple[Path, Path | None]:
    """Write the log, TensorBoard scalars and checkpoints of one epoch (rank 0); return (last.pt, best.pt or None)."""
    out_dir, config = Path(run.config.out), run.config
    _write_log(out_dir / "log.csv", run.history)
    if writer is not None:
        for key in ("train_loss", "train_acc", "val_loss", "val_acc", "lr", "train_images_per_s"):
            writer.add_scalar(key, row[key], epoch + 1)
    payload = _payload(run, epoch)
    last_path = save_checkpoint(payload, out_dir / "last.pt")
    best_path = save_checkpoint(payload, out_dir / "best.pt") if improved else None
    if config.keep_every and (epoch + 1) % config.keep_every == 0:
        save_checkpoint(payload, out_dir / f"epoch_{epoch + 1:03d}.pt")
    print(f"epoch {epoch + 1}/{config.epochs}: train loss {row['train_loss']:.4f} acc "
          f"{row['train_acc']:.3f} | val loss {row['val_loss']:.4f} acc {row['val_acc']:.3f} | "
          f"lr {row['lr']:.2e} | {row['train_images_per_s']:.1f} img/s", flush=True)
    return last_path, best_path


def _announce(run: _Run, resume: str | None) -> None:
    """Create the output folder and print what the run will do (rank 0)."""
    config, out_dir = run.config, Path(run.config.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    n_val = len(run.val_images) if run.val_images is not None else "no"
    print(f"training {run.model_name} on {run.device} ({run.info.world_size} process(es)): {len(run.train_images)} "
          f"training images, {run.num_classes} classes, {n_val} validation images; batch {config.batch_size}, "
          f"epochs {run.start_epoch + 1}-{config.epochs}, lr {config.lr:g}; checkpoints in {out_dir}"
          + (f" (resumed from {resume})" if resume else ""), flush=True)


def _train(config: TrainConfig, resume: str | None, device: torch.device, info: ddp.DistInfo) -> TrainResult:
    run = _start_run(config, resume, device, info)
    train_ds = PlacesDataset(run.train_images, augment=augment_settings(config), seed=config.seed)
    train_sampler = DistributedSampler(train_ds, num_replicas=info.world_size, rank=info.rank, shuffle=True,
                                       seed=run.sampler_seed, drop_last=True)
    val_ds = PlacesDataset(run.val_images, augment=None) if run.val_images is not None else None
    out_dir = Path(config.out)
    if info.is_main:
        _announce(run, resume)
    writer = _tensorboard(out_dir, config.tensorboard) if info.is_main else None
    last_path = best_path = None
    for epoch in range(run.start_epoch, config.epochs):
        row = _epoch(run, epoch, train_ds, train_sampler, val_ds)
        if run.scheduler is not None:
            run.scheduler.step(row["val_loss"])
        run.history.append(row)
        improved = row["val_acc"] > run.best_acc
        run.best_acc = max(run.best_acc, row["val_acc"])
        if info.is_main:
            last_path, best = _record(run, epoch, row, improved, writer)
            best_path = best or best_path
        ddp.barrier(info)
    if writer is not None:
        writer.close()
    if info.is_main and best_path is None and (out_dir / "best.pt").exists():
        best_path = out_dir / "best.pt"
    return TrainResult(history=run.history, out_dir=out_dir, last_checkpoint=last_path, best_checkpoint=best_path,
                       best_acc=run.best_acc, model=run.net)
