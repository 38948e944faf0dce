"""Checkpoint payload checksum: bit flips are refused by load_checkpoint, `--resume` and `hbvpr export`."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hbvpr.cli import main
from hbvpr.errors import HbvprError
from hbvpr.train import checkpoint as ckpt


def _state():
    gen = torch.Generator().manual_seed(0)
    return {"model": {"conv.weight": torch.randn(4000, generator=gen), "bn.running_var": torch.ones(8)},
            "optimizer": {"state": {0: {"momentum_buffer": torch.zeros(3)}}, "param_groups": [{"lr": 0.1}]},
            "epoch": 3, "best_acc": 0.5, "config": {"data": "x", "epochs": 4}, "model_name": "HB1-FN"}


def _flip_weight_bits(path, n_flips: int, seed: int = 0) -> None:
    """Flip one bit in each of ``n_flips`` float32 values of the stored ``conv.weight`` tensor."""
    weights = _state()["model"]["conv.weight"].numpy().tobytes()
    data = bytearray(path.read_bytes())
    start = bytes(data).index(weights)  # storages are stored uncompressed in torch's zip
    rng = np.random.default_rng(seed)
    for i in rng.choice(len(weights) // 4, n_flips, replace=False):
        data[start + 4 * int(i) + int(rng.integers(0, 4))] ^= 1 << int(rng.integers(0, 8))
    path.write_bytes(bytes(data))


def test_checksum_roundtrip_and_canonical(tmp_path):
    path = ckpt.save_checkpoint(_state(), tmp_path / "last.pt")
    state = ckpt.load_checkpoint(path)
    assert state["format_version"] == 2 and state["payload_sha256"] == ckpt.payload_sha256(_state() | {
        "format": ckpt.FORMAT, "format_version": 2})
    changed = _state()
    changed["model"]["conv.weight"][17] += 1e-7
    assert ckpt.payload_sha256(changed) != ckpt.payload_sha256(_state())
    assert ckpt.payload_sha256({"a": [1, 2]}) != ckpt.payload_sha256({"a": [[1], 2]})


@pytest.mark.parametrize("n_flips", [1, 1000])
def test_bit_flips_are_refused(tmp_path, n_flips):
    path = ckpt.save_checkpoint(_state(), tmp_path / "last.pt")
    _flip_weight_bits(path, n_flips)
    with pytest.raises(HbvprError, match="last.pt is corrupt: its contents do not match the checksum"):
        ckpt.load_checkpoint(path)


def test_bit_flip_refused_by_resume_and_export(tmp_path, capsys):
    path = ckpt.save_checkpoint(_state(), tmp_path / "last.pt")
    _flip_weight_bits(path, 1, seed=3)
    assert main(["train", "--resume", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hbvpr: error: checkpoint") and "do not match the checksum" in err
    assert main(["export", str(path), "--format", "engine", "-o", str(tmp_path / "x.hbvpr")]) == 2
    assert "do not match the checksum" in capsys.readouterr().err
    assert not (tmp_path / "x.hbvpr").exists()


def test_version_1_without_checksum_loads_with_a_warning(tmp_path):
    path = tmp_path / "old.pt"
    torch.save({**_state(), "format": ckpt.FORMAT, "format_version": 1}, path)
    with pytest.warns(UserWarning, match="no checksum"):
        assert ckpt.load_checkpoint(path)["epoch"] == 3


def test_version_flipped_to_1_is_still_verified(tmp_path):
    path = tmp_path / "last.pt"
    state = ckpt.load_checkpoint(ckpt.save_checkpoint(_state(), path))
    torch.save({**state, "format_version": 1, "epoch": 4}, path)  # checksum kept, content changed
    with pytest.raises(HbvprError, match="do not match the checksum"):
        ckpt.load_checkpoint(path)


def test_truncated_legacy_pickle_is_a_clear_error(tmp_path):
    path = tmp_path / "legacy.pt"
    path.write_bytes(b"\x80\x02\x8a\x0a" + b"l\xfc\x9cF\xf9 j\xa8P\x19." [:3])  # a legacy torch file, cut short
    with pytest.raises(HbvprError, match="legacy.pt is corrupt"):
        ckpt.load_checkpoint(path)
    path.write_bytes(b"MB")  # found by atheris: struct.error inside torch's legacy loader
    with pytest.raises(HbvprError, match="legacy.pt is corrupt"):
        ckpt.load_checkpoint(path)
