"""BenchmarkConfig / StudyConfig: CLI options from the fields, errors by field (flags in the CLI)."""

from __future__ import annotations

import dataclasses

import pytest

from hbvpr.bench.config import BenchmarkConfig, StudyConfig
from hbvpr.cli import build_parser, main
from hbvpr.cli._options import config_from_args
from hbvpr.errors import ConfigError


def test_benchmark_cli_options_come_from_the_fields():
    args = build_parser().parse_args(["benchmark", "--model", "HB12-FN,FloppyNet", "--model", "HOG",
                                      "--threads", "1,2", "--batch", "4", "--no-cold-start"])
    config = config_from_args(BenchmarkConfig, args)
    assert config.model_list() == ["HB12-FN", "FloppyNet", "HOG"]
    assert (config.threads, config.batches, config.cold_start) == ((1, 2), (4,), False)
    defaults = BenchmarkConfig()
    assert (config.repeats, config.min_seconds, config.backends) == (defaults.repeats, defaults.min_seconds,
                                                                     defaults.backends)


def test_study_passes_a_benchmark_config():
    study = dataclasses.replace(StudyConfig(), repeats=7, warmup=2, min_seconds=0.5, power_watts=3.0)
    bench = study.benchmark_config(["HB1-FN"], [1, 2])
    assert isinstance(bench, BenchmarkConfig)
    assert (bench.models, bench.threads, bench.batches, bench.backends, bench.cold_start) == (
        ("HB1-FN",), (1, 2), (1,), ("engine",), False)
    assert (bench.repeats, bench.warmup, bench.max_seconds, bench.min_seconds, bench.power_watts) == (
        7, 2, study.max_seconds, 0.5, 3.0)
    bench.check()


@pytest.mark.parametrize("field,value,flag", [("map_size", 0, "--map-size"), ("max_seconds", 0.0, "--max-seconds"),
                                              ("backends", ("tensorrt",), "--backend"),
                                              ("power_watts", -1.0, "--power-watts")])
def test_bad_settings_name_the_field(field, value, flag):
    config = dataclasses.replace(BenchmarkConfig(models=("HB1-FN",)), **{field: value})
    with pytest.raises(ConfigError) as info:
        config.check()
    assert field in str(info.value) and flag not in str(info.value)
    flags = build_parser().parse_args(["benchmark"]).config_flags
    assert flag in info.value.render(flags)


def test_cli_names_flags(capsys):
    assert main(["benchmark", "--map-size", "0", "--model", "HB1-FN"]) == 2
    assert "hbvpr: error: --map-size must be >= 1, got 0" in capsys.readouterr().err
    assert main(["benchmark"]) == 2
    assert "hbvpr: error: --method is empty" in capsys.readouterr().err
