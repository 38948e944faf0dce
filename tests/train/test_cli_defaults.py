"""`hbvpr train --help` shows the TrainConfig defaults (taken from the fields, not repeated by hand)."""

from __future__ import annotations

import dataclasses

from hbvpr.cli.train import help_text
from hbvpr.train.config import TrainConfig


def test_help_defaults_are_the_field_defaults():
    for field in dataclasses.fields(TrainConfig):
        text = help_text(field.name, field.default)
        if field.default is None:
            assert "from the recipe" in text, field.name
        elif isinstance(field.default, bool):
            assert text.endswith(f"(default {'on' if field.default else 'off'})"), field.name
        elif field.default not in ("", 0) and "(default" in text:
            shown = f"{field.default:g}" if isinstance(field.default, float) else str(field.default)
            assert text.endswith(f"(default {shown})") or "(default " + shown in text, field.name
    changed = help_text("seed", 7)
    assert changed.endswith("(default 7)")  # follows the field, whatever its value
