"""Training checkpoints: atomic writes, safe loading (``torch.load(weights_only=True)``), RNG capture.

A checkpoint is a dict of tensors and plain Python values only, so it loads with ``weights_only=True``
(no arbitrary unpickling):

- ``format``: ``"hbvpr-train-checkpoint"``, ``format_version``: 2
- ``payload_sha256``: hex SHA-256 of :func:`payload_sha256` over every other entry; loading recomputes it,
  so a bit flip in any weight, optimizer state or value is refused (``--resume``, ``hbvpr export``),
  not trained on. Version 1 files (no checksum) still load, with a warning that they cannot be verified.
- ``model``, ``optimizer``, ``scheduler`` (and ``scaler`` for CUDA mixed precision): ``state_dict()`` s
- ``epoch``: number of completed epochs; ``best_acc``: best validation top-1 so far; ``history``: list of
  per-epoch log rows (dicts of floats)
- ``config``: the :class:`~hbvpr.train.config.TrainConfig` as a dict; ``model_name``, ``classes``
- ``rng``: ``torch`` (ByteTensor), ``cuda`` (list of ByteTensors), ``numpy`` (keys/pos/gauss as tensors
  and floats), ``python`` (``random.getstate()`` as lists), ``sampler_seed`` (the DataLoader order is
  ``DistributedSampler(seed=sampler_seed)`` with ``set_epoch(epoch)``, so it is restored by the epoch).

Writes go to a temporary file in the same folder, are flushed and fsync'ed, then ``os.replace``-d over the
target: a crash mid-write leaves the previous checkpoint intact (and no half-written file under its name).
"""

from __future__ import annotations

import hashlib
import os
import pickle
import random
import struct
import warnings
import zipfile
from pathlib import Path

import numpy as np
import torch

from ..errors import HbvprError
from ..fileio import atomic_write

FORMAT = "hbvpr-train-checkpoint"
FORMAT_VERSION = 2
_CHECKSUM_KEY = "payload_sha256"
_MAX_DEPTH = 64


def payload_sha256(state: dict) -> str:
    """Return the hex SHA-256 of ``state`` (without ``payload_sha256``), walked in a canonical order.

    Dicts contribute their items sorted by ``repr(key)``; lists/tuples their items in order; a tensor its
    dtype, shape and raw bytes (on the CPU), a numpy array likewise; any other value its type name and ``repr``. Each item is
    framed by a type tag, so different structures cannot hash alike.
    """
    digest = hashlib.sha256()
    stack = [({k: v for k, v in state.items() if k != _CHECKSUM_KEY}, 0)]
    while stack:
        value, depth = stack.pop()
        if depth > _MAX_DEPTH:
            raise HbvprError(f"checkpoint state nests deeper than {_MAX_DEPTH} levels")
        if isinstance(value, dict):
            items = sorted(value.items(), key=lambda kv: repr(kv[0]))
            digest.update(b"D%d;" % len(items))
            for key, item in reversed(items):  # popped in sorted order
                stack.append((item, depth + 1))
                stack.append((_Key(repr(key)), depth + 1))
        elif isinstance(value, (list, tuple)):
            digest.update(b"L%d;" % len(value))
            stack.extend((item, depth + 1) for item in reversed(value))
        elif isinstance(value, torch.Tensor):
            t = value.detach().cpu().contiguous()
            digest.update(f"T{t.dtype};{list(t.shape)};".encode())
            digest.update(t.reshape(-1).view(torch.uint8).numpy().data)
        elif isinstance(value, np.ndarray):
            a = np.ascontiguousarray(value)
            digest.update(f"A{a.dtype.str};{list(a.shape)};".encode())
            digest.update(a.view(np.uint8).reshape(-1).data if a.dtype != object else repr(a.tolist()).encode())
        elif isinstance(value, _Key):
            digest.update(b"K" + value.text.encode("utf-8", "surrogatepass") + b";")
        else:
            digest.update(f"V{type(value).__name__};{value!r};".encode("utf-8", "surrogatepass"))
    return digest.hexdigest()


class _Key:
    """A dict key in the :func:`payload_sha256` walk."""

    def __init__(self, text: str):
        self.text = text


def capture_rng_state(sampler_seed: int) -> dict:
    """Return the torch / CUDA / numpy / python RNG states as tensors and plain values."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, py_state, gauss = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": {"kind": str(kind), "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
                  "pos": int(pos), "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "python": {"version": int(version), "state": [int(v) for v in py_state],
                   "gauss": None if gauss is None else float(gauss)},
        "sampler_seed": int(sampler_seed),
    }


def restore_rng_state(state: dict) -> int:
    """Restore the RNG states captured by :func:`capture_rng_state`; return the sampler seed."""
    try:
        torch.set_rng_state(state["torch"])
        if state["cuda"] and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state["cuda"])
        n = state["numpy"]
        np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                             n["cached_gaussian"]))
        p = state["python"]
        random.setstate((p["version"], tuple(p["state"]), p["gauss"]))
        return int(state["sampler_seed"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise HbvprError(f"checkpoint has an invalid RNG state: {exc}") from None


def save_checkpoint(state: dict, path: str | os.PathLike) -> Path:
    """Write ``state`` to ``path`` atomically (temp file in the same folder, fsync, ``os.replace``)."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise HbvprError(f"cannot create checkpoint folder {str(path.parent)!r}: {exc.strerror or exc}") from None
    payload = {**state, "format": FORMAT, "format_version": FORMAT_VERSION}
    payload[_CHECKSUM_KEY] = payload_sha256(payload)
    with atomic_write(path, "checkpoint") as fh:
        torch.save(payload, fh)
    return path


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict:
    """Load a checkpoint written by :func:`save_checkpoint` (``weights_only=True``).

    Raises ``HbvprError`` naming the file when it is missing, truncated/corrupt, or not an hbvpr
    training checkpoint.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "last.pt"
    if not path.is_file():
        raise HbvprError(f"checkpoint not found: {path}")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, EOFError, OSError, ValueError, pickle.UnpicklingError, zipfile.BadZipFile,
            AttributeError, KeyError, IndexError, TypeError, OverflowError, NotImplementedError,
            struct.error, RecursionError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise HbvprError(f"checkpoint {path} is corrupt or not a checkpoint ({first})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise HbvprError(f"{path} is not an hbvpr training checkpoint")
    version = state.get("format_version")
    if version not in (1, FORMAT_VERSION):
        raise HbvprError(f"checkpoint {path} has unsupported format version {version!r}")
    if _CHECKSUM_KEY in state or version == FORMAT_VERSION:  # a flip of the version cannot skip the check
        expected, actual = state.get(_CHECKSUM_KEY), payload_sha256(state)
        if expected != actual:
            raise HbvprError(f"checkpoint {path} is corrupt: its contents do not match the checksum it was "
                             f"saved with (sha256 {str(expected)[:16]}..., contents hash to {actual[:16]}...)")
    else:
        warnings.warn(f"hbvpr: checkpoint {path} has no checksum (format version 1); it cannot be verified",
                      stacklevel=2)
    for key in ("model", "epoch", "config"):
        if key not in state:
            raise HbvprError(f"checkpoint {path} lacks '{key}'")
    return state
