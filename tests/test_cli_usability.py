"""The CLI's vocabulary and help: --method everywhere (old spellings hidden), did-you-mean, --version,
a real description for the program and every subcommand, a checkpoint as --method."""

from __future__ import annotations

import argparse

import pytest

from hbvpr import __version__
from hbvpr.cli import build_parser, main


def _subparsers(parser):
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return action.choices


def test_version_and_top_level_description(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"hbvpr {__version__}"
    help_text = build_parser().format_help()
    assert "Visual place recognition with the highly-efficient binary neural networks" in help_text
    assert "one module per subcommand" not in help_text and "add_parser" not in help_text


def test_every_subcommand_has_a_description():
    for name, sub in _subparsers(build_parser()).items():
        assert sub.description and len(sub.description) > 40, name


@pytest.mark.parametrize("command", ["evaluate", "benchmark", "study", "demo"])
def test_method_is_the_flag_everywhere_and_old_spellings_are_hidden_aliases(command):
    parser = build_parser()
    sub = _subparsers(parser)[command]
    help_text = sub.format_help()
    assert "--method" in help_text
    assert "--model " not in help_text and "--methods" not in help_text
    old = {"benchmark": "--model", "study": "--model", "demo": "--methods"}.get(command)
    if old:
        new_args = parser.parse_args([command, "--method", "HB12-FN"])
        old_args = parser.parse_args([command, old, "HB12-FN"])
        assert vars(new_args) == vars(old_args)


@pytest.mark.parametrize("argv, expected", [
    (["evaluate", "--tolerence", "3"], "hbvpr evaluate: error: unrecognized arguments: --tolerence (did you mean "
                                       "'--tolerance'?)"),
    (["benchmark", "--thread", "2", "--batchs", "4"], "unrecognized arguments: --batchs (did you mean '--batch'?)"),
    (["evalute"], "invalid choice: 'evalute'"),
    (["models", "fetch", "--form", "x"], "hbvpr models fetch: error: unrecognized arguments: --form (did you mean "
                                         "'--from'?)"),
])
def test_unknown_flags_and_commands_get_a_suggestion_and_the_subcommand_usage(argv, expected, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert expected in err
    if argv[0] == "evalute":
        assert "(did you mean 'evaluate'?)" in err
    else:
        assert err.startswith(f"usage: hbvpr {' '.join(a for a in argv[:2] if not a.startswith('-'))}")


@pytest.mark.parametrize("argv, expected", [
    (["evaluate", "--method", "HB12FN", "--dataset", "nordland_sample"], "unknown method 'HB12FN' (did you mean "
                                                                          "'HB12-FN'?)"),
    (["evaluate", "--method", "HOG", "--dataset", "nordland_smaple"], "unknown dataset 'nordland_smaple' (did you "
                                                                       "mean 'nordland_sample'?)"),
    (["evaluate", "--method", "runs/best.pt", "--dataset", "nordland_sample"],
     "runs/best.pt is a training checkpoint, not a model file: export it first with `hbvpr export runs/best.pt "
     "-o best.hbvpr`"),
])
def test_unknown_methods_and_datasets_and_checkpoints(argv, expected, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("hbvpr: error: ") and expected in err


@pytest.mark.parametrize("terminal", [True, False])
def test_benchmark_prints_one_table_per_run(terminal, capsys, monkeypatch, data_dir):
    import sys

    from hbvpr.bench.report import TABLE_HEADER

    if terminal:
        monkeypatch.setattr(sys.stdout, "isatty", lambda: True)
        monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    assert main(["benchmark", "--method", "HOG", "--repeats", "2", "--warmup", "1", "--min-seconds", "0",
                 "--max-seconds", "0.1", "--no-cold-start"]) == 0
    captured = capsys.readouterr()
    on_terminal = captured.out + captured.err
    assert on_terminal.count(TABLE_HEADER) == (1 if terminal else 2)  # piped: the full report on stdout too
    assert captured.out.count(TABLE_HEADER) == (0 if terminal else 1)


def test_warnings_reach_the_user_as_one_line_hbvpr_messages(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = """
import warnings
import hbvpr.cli.models as models_cli
from hbvpr.cli import main

def warn_and_list(args):
    warnings.warn("hbvpr: something odd\\n  about the input", UserWarning, stacklevel=1)
    warnings.warn("a library's own warning", DeprecationWarning, stacklevel=1)
    return 0

models_cli.run_list = warn_and_list
code = main(["models", "list"])
assert warnings.formatwarning.__module__ == "warnings", "main() restores Python's format"
raise SystemExit(code)
"""
    src = Path(__file__).resolve().parents[1] / "src"
    env = dict(os.environ, PYTHONPATH=str(src), PYTHONWARNINGS="always")
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.splitlines() == ["hbvpr: warning: something odd about the input",
                                        "hbvpr: warning: a library's own warning"]


def test_demo_prints_one_table_ii_title(capsys):
    assert main(["demo", "--complexity-only"]) == 0
    out = capsys.readouterr().out
    assert sum("Table II" in line for line in out.splitlines()) == 1


def test_plot_file_names_are_readable():
    from hbvpr.vpr.plots import _safe

    assert _safe("live->map") == "live_to_map"
    assert _safe("query dir->ref dir") == "query_dir_to_ref_dir"
    assert _safe("nordland_sample") == "nordland_sample"
