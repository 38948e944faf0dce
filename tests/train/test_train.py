"""End-to-end training on generated data: loss falls, checkpoints, bit-exact resume, 2-process DDP (gloo)."""

from __future__ import annotations

import csv
import os
import socket
import subprocess
import sys

import pytest
import torch

from hbvpr.cli import main
from hbvpr.errors import HbvprError
from hbvpr.train import checkpoint as ckpt_mod
from hbvpr.train.checkpoint import load_checkpoint, save_checkpoint
from hbvpr.train.config import TrainConfig
from hbvpr.train.loop import train

from .conftest import TRAIN_ARGS


def _states_equal(a: dict, b: dict) -> list[str]:
    return [k for k in a if not torch.equal(a[k], b[k])]


def test_loss_falls_and_checkpoints_written(trained_run):
    rows = list(csv.DictReader(open(trained_run / "log.csv")))
    assert [int(r["epoch"]) for r in rows] == [1, 2]
    assert float(rows[1]["train_loss"]) < float(rows[0]["train_loss"])
    assert float(rows[1]["train_acc"]) > 0.8
    # the synthetic classes are separable: the network must beat chance (0.25) clearly; after 16 steps
    # the batch-norm running statistics are still settling, so the validation loss is not monotone yet
    assert float(rows[1]["val_acc"]) > 0.5
    assert float(rows[0]["lr"]) == pytest.approx(2e-4)  # the hbds recipe
    for name in ("last.pt", "best.pt", "epoch_001.pt", "epoch_002.pt"):
        assert (trained_run / name).is_file(), name
    last = load_checkpoint(trained_run / "last.pt")
    assert last["epoch"] == 2 and last["model_name"] == "HB1-FN" and last["num_classes"] == 4
    assert last["classes"] == [f"class_{k}" for k in range(4)]
    assert set(last["rng"]) >= {"torch", "numpy", "python", "sampler_seed"}
    # latent weights of the binary layers are clipped to [-1, 1]; the authors' head is float (bias, no clip)
    for key in ("conv2.weight", "conv3.weight", "first_stage.pointwise.weight"):
        assert last["model"][key].abs().max() <= 1.0
    assert last["config"]["head"] == "authors" and last["model"]["head.fc6.weight"].shape == (256, 9216)
    assert last["model"]["head.fc6.bias"].abs().max() > 0
    assert not list(trained_run.glob(".*tmp*")), "temporary checkpoint files left behind"


def test_resume_reproduces_uninterrupted_run(trained_run, tmp_path):
    out = tmp_path / "resumed"
    assert main(["train", "--resume", str(trained_run / "epoch_001.pt"), "--out", str(out)]) == 0
    resumed = load_checkpoint(out / "last.pt")
    full = load_checkpoint(trained_run / "last.pt")
    assert resumed["epoch"] == 2
    assert _states_equal(full["model"], resumed["model"]) == []
    exp_avg = [s["exp_avg"] for s in full["optimizer"]["state"].values()]
    exp_avg_r = [s["exp_avg"] for s in resumed["optimizer"]["state"].values()]
    assert all(torch.equal(a, b) for a, b in zip(exp_avg, exp_avg_r))
    assert [r["train_loss"] for r in resumed["history"]] == [r["train_loss"] for r in full["history"]]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ddp_gradients_equal_single_process_gradients(synthetic_dataset, tmp_path):
    """One step: 2 processes x 12 images (gloo, synchronised batch norm) vs 1 process x 24 images."""
    import torch.multiprocessing as mp
    import torch.nn.functional as F

    from hbvpr.models.registry import create_model
    from hbvpr.train.augment import AugmentSettings
    from hbvpr.train.data import PlacesDataset, scan_dataset
    from hbvpr.train.ddp import prepare_batchnorm

    from .ddp_worker import one_step_gradients

    images = scan_dataset(synthetic_dataset, "train")
    ds = PlacesDataset(images, augment=AugmentSettings(), seed=1)
    idx = list(range(0, len(ds), len(ds) // 24))[:24]
    x = torch.stack([ds[i][0] for i in idx])
    y = torch.tensor([images.labels[i] for i in idx])
    out = tmp_path / "grads.pt"
    mp.spawn(one_step_gradients, args=(2, _free_port(), x, y, str(out)), nprocs=2)
    ddp_grads = torch.load(out, weights_only=True)
    torch.manual_seed(0)
    net = prepare_batchnorm(create_model("HB1-FN", num_classes=4), torch.device("cpu"),
                            distributed=False, sync=True)
    F.cross_entropy(net.classify(x), y).backward()
    # biases just before a training-mode batch norm (the head's pool5_bn shift and dense biases) have an
    # analytically zero gradient: compare those against the network's gradient scale, not their own noise
    scale = max(float(p.grad.abs().max()) for p in net.parameters())
    for name, p in net.named_parameters():
        rel = float((ddp_grads[name] - p.grad).abs().max()) / max(float(p.grad.abs().max()), 1e-3 * scale)
        assert rel < 1e-4, (name, rel)


def test_ddp_two_processes_agree_with_single_process(synthetic_dataset, trained_run, tmp_path):
    """`torchrun` 2 x 12 (gloo) vs the single-process 24-image-batch run, same seed, 2 epochs.

    Same global batches (DistributedSampler order) and synchronised batch norm give the same maths
    (see the gradient test); only the float summation order differs, which Adam's early updates
    (~ lr * sign(grad)) and sign flips of latent weights near 0 amplify. So the runs are compared by
    their losses and by the direction of the weight updates (cosine of w_end - w_init), not bit for bit:
    measured 0.98-0.99 here, against 0.24-0.44 for a run from the same init with another sample order.
    """
    from hbvpr.models.registry import create_model

    out = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc_per_node", "2",
           "--master_addr", "127.0.0.1", "--master_port", str(_free_port()),
           "-m", "hbvpr.cli", "train", "--data", str(synthetic_dataset), "--out", str(out),
           "--device", "cpu", *TRAIN_ARGS]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    ddp_state = load_checkpoint(out / "last.pt")
    single = load_checkpoint(trained_run / "last.pt")
    assert ddp_state["world_size"] == 2 and ddp_state["epoch"] == 2
    losses_d = [r["train_loss"] for r in ddp_state["history"]]
    losses_s = [r["train_loss"] for r in single["history"]]
    assert losses_d[0] == pytest.approx(losses_s[0], rel=0.02)
    assert losses_d[1] == pytest.approx(losses_s[1], rel=0.15)
    assert losses_d[1] < losses_d[0]
    torch.manual_seed(int(TRAIN_ARGS[TRAIN_ARGS.index("--seed") + 1]))  # the loop seeds, then builds
    init = create_model("HB1-FN", num_classes=4).state_dict()
    for key in ("first_stage.depthwise.weight", "first_stage.pointwise.weight", "conv2.weight",
                "conv3.weight", "head.fc6.weight", "head.fc8.weight"):
        assert not torch.equal(single["model"][key], init[key]), key
        step_s = (single["model"][key] - init[key]).flatten()
        step_d = (ddp_state["model"][key] - init[key]).flatten()
        cosine = float(step_s @ step_d / (step_s.norm() * step_d.norm()))
        assert cosine > 0.95, (key, cosine)


def test_interrupted_checkpoint_write_keeps_last_good(trained_run, tmp_path, monkeypatch):
    target = tmp_path / "last.pt"
    good = load_checkpoint(trained_run / "epoch_001.pt")
    save_checkpoint({k: v for k, v in good.items() if k not in ("format", "format_version")}, target)
    before = target.read_bytes()

    def crash(obj, fh, *args, **kwargs):
        fh.write(b"PK\x03\x04 half a checkpoint")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ckpt_mod.torch, "save", crash)
    with pytest.raises(HbvprError, match="cannot write checkpoint .*last.pt"):
        save_checkpoint({"model": {}, "epoch": 5, "config": {}}, target)
    assert target.read_bytes() == before
    assert load_checkpoint(target)["epoch"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]


def test_corrupt_checkpoint_is_a_clear_error(trained_run, tmp_path):
    data = (trained_run / "last.pt").read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(HbvprError, match="truncated.pt is corrupt"):
        load_checkpoint(truncated)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(os.urandom(4096))
    with pytest.raises(HbvprError, match="garbage.pt is corrupt"):
        load_checkpoint(garbage)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(HbvprError, match="not an hbvpr training checkpoint"):
        load_checkpoint(foreign)
    with pytest.raises(HbvprError, match="checkpoint not found"):
        load_checkpoint(tmp_path / "missing.pt")
    # through the CLI: exit status 2 and a one-line message, no traceback
    assert main(["train", "--resume", str(truncated)]) == 2


def test_pickled_code_is_not_executed(tmp_path):
    evil = tmp_path / "evil.pt"

    class Boom:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    torch.save({"format": "hbvpr-train-checkpoint", "payload": Boom()}, evil)
    with pytest.raises(HbvprError, match="evil.pt is corrupt"):
        load_checkpoint(evil)


def test_bad_options_are_clear_errors(synthetic_dataset, tmp_path, capsys):
    assert main(["train", "--data", str(synthetic_dataset), "--batch-size", "0"]) == 2
    assert "--batch-size must be >= 1, got 0" in capsys.readouterr().err  # the library's field, as its flag
    bad = tmp_path / "cfg.toml"
    bad.write_text("epochs = 3\nlearning_rate = 0.1\n")
    assert main(["train", "--data", str(synthetic_dataset), "--config", str(bad)]) == 2
    assert "unknown training option 'learning_rate'" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path / "nowhere")]) == 2
    assert "nowhere" in capsys.readouterr().err


def test_bad_image_reported_or_skipped(tmp_path):
    from .synthetic import make_dataset

    root = make_dataset(tmp_path / "ds", n_classes=2, n_train=12, n_val=2)
    broken = root / "train" / "class_1" / "broken.jpg"
    broken.write_bytes(b"this is not a jpeg")
    common = ["--model", "HB1-FN", "--epochs", "1", "--batch-size", "25", "--num-workers", "0",
              "--no-progress", "--out", str(tmp_path / "out"), "--max-train-batches", "1"]
    # 25 images, batch 25: the broken file is in the (only) batch
    with pytest.raises(HbvprError, match="cannot decode image .*broken.jpg"):
        train(TrainConfig(model="HB1-FN", data=str(root), out=str(tmp_path / "out"), epochs=1,
                          batch_size=25, num_workers=0, progress=False))
    with pytest.warns(UserWarning, match="skipping undecodable image .*broken.jpg"):
        assert main(["train", "--data", str(root), "--skip-bad-images", *common]) == 0


def test_finetune_from_authors_tflite(synthetic_dataset, lce_model_path, tmp_path, capsys):
    """--init HB1-FN.tflite: the body starts from the authors' binary weights, the head is new."""
    import numpy as np

    from hbvpr.formats.tflite_read import read_tflite
    from hbvpr.models.torch_bridge import torch_to_graph
    from hbvpr.train.loop import build_model

    path = lce_model_path("HB1-FN")
    model, name = build_model(TrainConfig(init=str(path), data="unused"), num_classes=4)
    assert name == "HB1-FN" and model.head.fc8.out_features == 4
    original = read_tflite(path)
    exported = torch_to_graph(model)
    for a, b in zip(original.ops, exported.ops):
        if a.kind == "bconv2d":
            assert np.array_equal(a.arrays["filter_bits"], b.arrays["filter_bits"]), a.name
        if a.kind in ("mul", "add"):
            np.testing.assert_allclose(a.arrays["constant"], b.arrays["constant"], rtol=1e-6, atol=1e-6)
    with pytest.raises(HbvprError, match="holds a HB1-FN network, but model is HB4-FN"):
        build_model(TrainConfig(init=str(path), model="HB4-FN", data="unused"), num_classes=4)
    out = tmp_path / "ft"
    assert main(["train", "--init", str(path), "--data", str(synthetic_dataset), "--out", str(out),
                 "--epochs", "1", "--max-train-batches", "1", "--num-workers", "0", "--no-progress",
                 "--lr", "1e-4"]) == 0
    summary = capsys.readouterr().out.splitlines()[0]  # the start-up summary comes first
    assert summary.startswith("training HB1-FN on cpu (1 process(es)): ") and " classes, " in summary
    assert f"checkpoints in {out}" in summary
    state = load_checkpoint(out / "last.pt")
    assert state["model_name"] == "HB1-FN" and state["config"]["init"] == str(path)
    # one small step from the authors' weights: the binary conv signs are still nearly all theirs
    tuned = torch_to_graph(_load_net(state))
    agree = np.mean(np.unpackbits(~(original.ops[7].arrays["filter_bits"] ^ tuned.ops[7].arrays["filter_bits"])
                                  .view(np.uint8)))
    assert agree > 0.99


def _load_net(state):
    from hbvpr.models.registry import create_model

    net = create_model(state["model_name"], num_classes=state["num_classes"])
    net.load_state_dict(state["model"])
    return net.eval()
