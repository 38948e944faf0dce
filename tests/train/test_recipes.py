"""The authors' recipes: `--show-config`, precedence over the recipe, and the Keras-equivalent plateau."""

from __future__ import annotations

import json

import pytest
import torch

from hbvpr.cli import main
from hbvpr.train.config import TrainConfig
from hbvpr.train.recipes import make_plateau, resolve

from .keras_reference import keras_plateau_lrs


def _show(capsys, *args):
    assert main(["train", "--show-config", *args]) == 0
    return json.loads(capsys.readouterr().out)


def test_show_config_hbds_recipe(capsys):
    cfg = _show(capsys, "--model", "HB12-FN")
    assert (cfg["recipe"], cfg["lr"], cfg["batch_size"], cfg["epochs"]) == ("hbds", 2e-4, 32, 200)
    assert cfg["plateau"] == {"monitor": "val_loss", "factor": 0.5, "patience": 5, "min_delta": 5e-4,
                              "min_lr": 1e-5}
    assert cfg["optimizer"]["eps"] == 1e-7
    assert cfg["augment"] == {"horizontal_flip": True, "zoom_range": 0.2, "shear_range_deg": 0.2,
                              "width_shift_range": 0.3, "height_shift_range": 0.3, "rotation_range_deg": 35.0}
    head = cfg["head"]
    assert (head["kind"], head["units"], head["precision"], head["activation"]) == ("authors", 256, "float32", "relu")
    assert "Linear(9216, 256)" in head["layers"] and "Linear(256, 365)" in head["layers"]
    assert _show(capsys)["recipe"] == "hbds"  # default model HB12-FN


def test_show_config_floppynet_recipe_and_overrides(capsys, tmp_path):
    cfg = _show(capsys, "--model", "FloppyNet")
    assert (cfg["recipe"], cfg["lr"], cfg["batch_size"], cfg["epochs"], cfg["plateau"]) == \
        ("floppynet", 5e-4, 24, 150, None)
    # every recipe value is overridable: flags beat the config file, which beats the recipe
    conf = tmp_path / "c.json"
    conf.write_text(json.dumps({"epochs": 3, "lr": 1e-3, "recipe": "hbds"}))
    cfg = _show(capsys, "--model", "FloppyNet", "--config", str(conf), "--lr", "3e-4", "--head", "binary",
                "--head-units", "512", "--no-augment")
    assert (cfg["recipe"], cfg["lr"], cfg["epochs"], cfg["batch_size"]) == ("hbds", 3e-4, 3, 32)
    assert cfg["plateau"]["factor"] == 0.5 and cfg["augment"] is None
    assert (cfg["head"]["kind"], cfg["head"]["units"], cfg["head"]["activation"]) == ("binary", 512, None)
    assert main(["train", "--show-config", "--recipe", "adamw"]) == 2
    assert "unknown recipe 'adamw'" in capsys.readouterr().err


def test_show_config_of_an_init_file_uses_its_architecture(capsys, lce_model_path):
    cfg = _show(capsys, "--init", str(lce_model_path("FloppyNet")))
    assert (cfg["model"], cfg["recipe"], cfg["plateau"]) == ("FloppyNet", "floppynet", None)


@pytest.mark.parametrize("patience", [0, 1, 2, 5])
def test_plateau_reduces_like_keras(patience):
    """Same lr sequence as Keras' ReduceLROnPlateau (absolute min_delta, reduce when wait >= patience)."""
    losses = [1.0, 0.9, 0.8996, 0.8997, 0.85, 0.85, 0.8498, 0.86, 0.87, 0.88, 0.89, 0.9, 0.91, 0.7,
              0.70049, 0.71, 0.72, 0.73, 0.74, 0.75, 0.76, 0.77, 0.78, 0.79]
    config = resolve(TrainConfig(plateau_patience=patience))
    param = torch.nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.Adam([param], lr=config.lr)
    scheduler = make_plateau(optimizer, config)
    ours = []
    for loss in losses:
        scheduler.step(loss)
        ours.append(optimizer.param_groups[0]["lr"])
    expected = keras_plateau_lrs(losses, config.lr, config.plateau_factor, patience, config.plateau_min_delta,
                                 config.min_lr)
    assert ours == pytest.approx(expected, rel=1e-12)
    assert min(ours) < config.lr  # the sequence does trigger reductions
    assert make_plateau(optimizer, resolve(TrainConfig(model="FloppyNet"))) is None


@pytest.mark.slow
def test_floppynet_recipe_trains_at_constant_lr_and_resumes(synthetic_dataset, tmp_path):
    """No plateau: no scheduler state in the checkpoint, the lr stays 5e-4, and --resume extends the run."""
    from hbvpr.train.checkpoint import load_checkpoint

    out = tmp_path / "fn"
    args = ["train", "--model", "FloppyNet", "--data", str(synthetic_dataset), "--out", str(out), "--epochs", "1",
            "--batch-size", "24", "--max-train-batches", "1", "--num-workers", "0", "--no-progress"]
    assert main(args) == 0
    state = load_checkpoint(out / "last.pt")
    assert state["config"]["recipe"] == "floppynet" and state["config"]["plateau"] is False
    assert state["scheduler"] == {} and state["history"][0]["lr"] == 5e-4
    assert main(["train", "--resume", str(out / "last.pt"), "--epochs", "2"]) == 0
    resumed = load_checkpoint(out / "last.pt")
    assert resumed["epoch"] == 2 and [r["lr"] for r in resumed["history"]] == [5e-4, 5e-4]
