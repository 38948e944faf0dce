"""`hbvpr train`'s options are generated from TrainConfig's fields: help and defaults are declared once there."""

from __future__ import annotations

import argparse
import dataclasses

import pytest

from hbvpr.cli import build_parser, main
from hbvpr.errors import ConfigError
from hbvpr.train.config import TrainConfig, validate


def _train_parser() -> argparse.ArgumentParser:
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices["train"]


def test_every_field_is_an_option_with_its_own_default_in_the_help():
    parser = _train_parser()
    actions = {a.dest: a for a in parser._actions}
    for field in dataclasses.fields(TrainConfig):
        assert field.metadata.get("help"), f"{field.name} has no help (declare it with settings.option)"
        action = actions[field.name]
        assert action.default is None  # "not given": the config's (or the checkpoint's) value stays
        assert action.option_strings[0] == "--" + field.name.replace("_", "-")
        text = action.help
        if field.default is None:
            assert text.endswith("(default: from the recipe; see --show-config)"), field.name
        elif isinstance(field.default, bool):
            assert isinstance(action, argparse.BooleanOptionalAction), field.name
            assert text.endswith(f"(default: {'on' if field.default else 'off'})"), field.name
        elif field.default != "":
            assert text.endswith(f"(default: {field.default})"), (field.name, text)


def test_flags_reach_the_fields_and_errors_name_them(tmp_path, capsys):
    args = build_parser().parse_args(["train", "--no-augment", "--plateau", "--lr", "0.01", "--keep-every", "2"])
    assert (args.augment, args.plateau, args.lr, args.keep_every, args.epochs) == (False, True, 0.01, 2, None)
    with pytest.raises(ConfigError, match=r"training option: lr must be > 0, got -1.0") as err:
        validate(dataclasses.replace(TrainConfig(data="d", epochs=1, batch_size=1, lr=-1.0, plateau=False,
                                                 plateau_factor=0.5, plateau_patience=1, plateau_min_delta=0.0,
                                                 min_lr=0.0)))
    assert err.value.fields == ("lr",)
    assert main(["train", "--epochs", "1"]) == 2  # no --data: the field's error, shown with its flag
    assert "hbvpr: error: --data is required" in capsys.readouterr().err


def test_export_options_come_from_export_config(capsys):
    from hbvpr.train.config import ExportConfig

    args = build_parser().parse_args(["export", "runs/x/best.pt", "-o", "m.tflite"])
    assert (args.source, args.output, args.output_format) == ("runs/x/best.pt", "m.tflite", None)
    assert ExportConfig("a.pt", "m.tflite").resolved_format() == "tflite"
    with pytest.raises(ConfigError, match="cannot tell the format from m.onnx: set output_format") as err:
        ExportConfig("a.pt", "m.onnx").resolved_format()
    assert err.value.fields == ("output_format",)
    assert main(["export", "a.pt", "-o", "m.onnx"]) == 2
    assert "hbvpr: error: cannot tell the format from m.onnx: set --format (engine or tflite)" in capsys.readouterr().err
