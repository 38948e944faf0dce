"""EvaluateConfig: one place for the settings; library errors name fields, the CLI shows its flags."""

from __future__ import annotations

import dataclasses

import pytest

from hbvpr.cli import build_parser, main
from hbvpr.cli._options import config_from_args
from hbvpr.errors import ConfigError, HbvprError
from hbvpr.vpr.config import EvaluateConfig
from hbvpr.vpr.evaluate import evaluate


def test_config_error_renders_fields_as_flags_whole_words_only():
    err = ConfigError("similarity needs gt FILE (the gt_rule of gt-like files)", "similarity", "gt")
    assert str(err) == "similarity needs gt FILE (the gt_rule of gt-like files)"
    assert err.render({"gt": "--gt", "similarity": "--similarity"}) == \
        "--similarity needs --gt FILE (the gt_rule of gt-like files)"


def test_library_errors_name_fields_and_the_cli_names_flags(small_folders, capsys, tiny):
    ref, query = small_folders
    with pytest.raises(ConfigError, match="^batch_size must be >= 1, got 0$"):
        evaluate([tiny], ref=ref, query=query, tolerance=1, batch_size=0, progress=False)
    with pytest.raises(HbvprError, match="unknown evaluate setting 'batchsize'"):
        evaluate([tiny], ref=ref, query=query, batchsize=4)
    with pytest.raises(ConfigError, match="^ref and query must be given together$"):
        evaluate([tiny], ref=ref)
    assert main(["evaluate", "-m", "HOG", "--ref", str(ref), "--query", str(query), "--tolerance", "1",
                 "--batch-size", "0"]) == 2
    assert "hbvpr: error: --batch-size must be >= 1, got 0" in capsys.readouterr().err
    assert main(["evaluate", "-m", "HOG", "--ref", str(ref)]) == 2
    assert "hbvpr: error: --ref and --query must be given together" in capsys.readouterr().err
    assert main(["evaluate", "--ref", str(ref), "--query", str(query)]) == 2
    assert "hbvpr: error: --method is empty" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="^ref/query need tolerance N"):
        evaluate([tiny], ref=ref, query=query)
    assert main(["evaluate", "-m", "HOG", "--ref", str(ref), "--query", str(query)]) == 2
    assert "hbvpr: error: --ref/--query need --tolerance N" in capsys.readouterr().err
    assert main(["evaluate", "-m", "HOG", "--ref", str(ref), "--query", str(query), "--tolerance", "1",
                 "--gt-meters", "25"]) == 2
    assert "hbvpr: error: give one ground-truth rule, not --tolerance and --gt-meters" in capsys.readouterr().err


def test_cli_options_and_defaults_come_from_the_fields():
    parser = build_parser()
    args = parser.parse_args(["evaluate", "-m", "HB12-FN,HOG", "-m", "CoHOG", "-d", "nordland_sample",
                              "--no-cache", "-q", "--plot", "out"])
    config = config_from_args(EvaluateConfig, args)
    assert config.methods == ("HB12-FN,HOG", "CoHOG") and config.dataset == ("nordland_sample",)
    assert (config.use_cache, config.progress, str(config.plot_dir)) == (False, False, "out")
    untouched = {f.name for f in dataclasses.fields(EvaluateConfig)} - {"methods", "dataset", "use_cache",
                                                                        "progress", "plot_dir"}
    assert all(getattr(config, name) == getattr(EvaluateConfig(), name) for name in untouched)
    evaluate_parser = parser._subparsers._group_actions[0].choices["evaluate"]
    help_text = " ".join(evaluate_parser.format_help().split())
    assert f"images per describe call (default: {EvaluateConfig().batch_size})" in help_text
    assert "with --ref/--query: correct when sorted positions" in help_text
