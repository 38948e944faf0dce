"""The README's two commands: `make demo` and `make test` exist, dry-run cleanly, and demo's job works."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from hbvpr.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_readme_names_the_two_commands_and_the_makefile_has_them():
    readme = (ROOT / "README.md").read_text()
    assert "make demo" in readme and "make test" in readme
    targets = set(re.findall(r"^([a-z]+):", (ROOT / "Makefile").read_text(), flags=re.M))
    assert {"demo", "test"} <= targets
    assert "make test" in (ROOT / ".ci" / "run").read_text()


@pytest.mark.skipif(shutil.which("make") is None, reason="make not installed")
@pytest.mark.parametrize("target", ["demo", "test"])
def test_make_targets_dry_run(target):
    # -n prints the recipe without running it; the venv/install steps must be part of the chain.
    out = subprocess.run(["make", "-n", "-B", target], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert "pip install" in out and "-c constraints.txt" in out
    assert ("hbvpr demo" if target == "demo" else "pytest") in out


def test_demo_evaluates_hb12_on_nordland_sample_and_prints_table_ii(capsys, data_dir, models_dir):
    assert main(["demo", "--method", "HB12-FN"]) == 0
    out = capsys.readouterr().out
    row = next(line for line in out.splitlines() if line.startswith("HB12-FN ") and "BNN" in line)
    cells = row.split()
    # method, type, T_i, EP, AUC, TP%, ...: the paper's authors' model on the sample
    assert cells[3:6] == ["0.633", "0.917", "90.9"]
    table_ii = next(line for line in out.splitlines() if line.startswith("FloppyNet ") and "34848" in line)
    assert table_ii.split()[1:] == ["34848", "0", "105.4", "0.0"]
