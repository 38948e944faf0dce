"""Energy sources (RAPL on a fake sysfs tree, --power-watts, unavailable) and the machine description."""

from pathlib import Path

import numpy as np
import pytest

from hbvpr.bench import energy as en
from hbvpr.bench.machine import cpu_model, describe_machine, library_versions, machine_summary
from hbvpr.errors import HbvprError


def make_zone(root: Path, zone: str, name: str, energy_uj: int, max_uj: int = 262143328850) -> Path:
    d = root / zone
    d.mkdir(parents=True)
    (d / "name").write_text(name + "\n")
    (d / "energy_uj").write_text(f"{energy_uj}\n")
    (d / "max_energy_range_uj").write_text(f"{max_uj}\n")
    return d


def test_energy_delta_without_and_with_wraparound():
    assert en.energy_delta_uj(1_000, 4_500, 10_000) == 3_500
    # counter wrapped: 9_000 -> 10_000 (= 0) -> 500: 1_000 + 500
    assert en.energy_delta_uj(9_000, 500, 10_000) == 1_500
    assert en.energy_delta_uj(7, 7, 10_000) == 0


def test_find_packages_keeps_only_top_level_package_zones(tmp_path):
    make_zone(tmp_path, "intel-rapl:0", "package-0", 100)
    make_zone(tmp_path, "intel-rapl:0:0", "core", 50)
    make_zone(tmp_path, "intel-rapl:1", "psys", 10)
    make_zone(tmp_path, "intel-rapl:2", "package-1", 200)
    domains, reason = en.find_rapl_packages(tmp_path)
    assert [d.name for d in domains] == ["package-0", "package-1"]
    assert reason == ""


def test_find_packages_reports_why_when_missing_or_unreadable(tmp_path):
    domains, reason = en.find_rapl_packages(tmp_path / "nope")
    assert domains == [] and "does not exist" in reason
    zone = make_zone(tmp_path, "intel-rapl:0", "package-0", 100)
    (zone / "energy_uj").write_text("not a number\n")
    domains, reason = en.find_rapl_packages(tmp_path)
    assert domains == [] and "not readable" in reason and "intel-rapl:0" in reason


def test_rapl_meter_sums_packages_with_wraparound(tmp_path):
    max_uj = 1_000_000
    z0 = make_zone(tmp_path, "intel-rapl:0", "package-0", 999_000, max_uj)
    z1 = make_zone(tmp_path, "intel-rapl:1", "package-1", 10_000, max_uj)
    source = en.choose_energy_source(root=tmp_path)
    assert source.source == "rapl"
    meter = source.meter
    meter.start()
    (z0 / "energy_uj").write_text("2000\n")  # wrapped: 1_000 + 2_000 = 3_000 uJ
    (z1 / "energy_uj").write_text("17000\n")  # 7_000 uJ
    reading = meter.stop()
    assert reading.energy_j == pytest.approx(0.010)
    assert reading.duration_s > 0
    assert reading.power_w == pytest.approx(0.010 / reading.duration_s)


def test_power_watts_wins_and_is_never_invented(tmp_path):
    make_zone(tmp_path, "intel-rapl:0", "package-0", 1)
    chosen = en.choose_energy_source(power_watts=6.4, root=tmp_path)
    assert chosen.source == "power_watts" and chosen.meter.power_w == 6.4
    assert "readable" in chosen.rapl_note
    none = en.choose_energy_source(root=tmp_path / "absent")
    assert none.source == "unavailable" and none.meter is None
    assert "--power-watts" in none.note
    assert en.energy_per_image_mj(None, 3.0) is None


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_power_watts_is_a_clear_error(bad):
    with pytest.raises(HbvprError, match="power_watts must be a positive"):
        en.choose_energy_source(power_watts=bad)


def test_energy_per_image_is_power_times_time():
    # Eq. 9: E_i = P_w x T_i; 5 W x 2 ms = 10 mJ
    assert en.energy_per_image_mj(5.0, 2.0) == pytest.approx(10.0)
    meter = en.FixedPowerMeter(4.0)
    meter.start()
    reading = meter.stop()
    assert reading.power_w == 4.0 and reading.energy_j == pytest.approx(4.0 * reading.duration_s)


def test_cpu_model_from_cpuinfo(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: GenuineIntel\nmodel name\t: Test CPU @ 1.00GHz\n")
    assert cpu_model(info) == "Test CPU @ 1.00GHz"
    assert isinstance(cpu_model(tmp_path / "missing"), str)


def test_machine_description_has_versions():
    machine = describe_machine()
    assert machine["libraries"]["numpy"] == np.__version__
    assert machine["libraries"]["larq-compute-engine"] is None or isinstance(
        machine["libraries"]["larq-compute-engine"], str)
    assert library_versions(("surely-not-installed-xyz",)) == {"surely-not-installed-xyz": None}
    assert machine["usable_cores"] >= 1 and machine["cpu_model"]
    assert machine["cpu_model"] in machine_summary(machine)
