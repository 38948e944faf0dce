"""Energy per image, E_i = P_w x T_i (paper Eq. 9), from Intel RAPL counters or a user-given power.

Sources, in order of preference:

1. ``--power-watts W`` when the user gives it (e.g. a Raspberry Pi 4 figure measured with a power
   meter): P_w = W for every run. An explicit figure wins because the user asked for it.
2. Intel RAPL, package domain(s): ``/sys/class/powercap/intel-rapl:N/energy_uj`` read before and
   after each timed call; P_w = (sum over calls and packages of delta energy_uj) / (sum of the calls'
   durations). The counter wraps at ``max_energy_range_uj``: delta = end - start
   (+ max_energy_range_uj when end < start). RAPL updates about every millisecond and measures the
   whole package, so other processes' work counts too (a busy machine inflates it).
3. Neither: energy is *unavailable* (``None`` in JSON, "n/a" in reports). No figure is ever invented.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import HbvprError
from .config import check_power_watts

POWERCAP_ROOT = Path("/sys/class/powercap")


@dataclass(frozen=True)
class RaplDomain:
    """One RAPL package zone: its sysfs directory, name ("package-0") and wrap range in microjoules."""

    path: Path
    name: str
    max_energy_range_uj: int

    def read_uj(self) -> int:
        """Return the current energy counter in microjoules (int, wraps at max_energy_range_uj)."""
        return int((self.path / "energy_uj").read_text().strip())


def energy_delta_uj(start_uj: int, end_uj: int, max_energy_range_uj: int) -> int:
    """Return the energy consumed between two counter reads, in microjoules, handling one wraparound.

    delta = end - start when end >= start, else end + max_energy_range_uj - start.
    """
    if end_uj >= start_uj:
        return end_uj - start_uj
    return end_uj + max_energy_range_uj - start_uj


def find_rapl_packages(root: Path = POWERCAP_ROOT) -> tuple[list[RaplDomain], str]:
    """Return (readable RAPL package domains under root, reason text when there are none).

    Package domains are the top-level zones ``intel-rapl:N`` whose ``name`` starts with "package";
    sub-zones (``intel-rapl:N:M``: core, uncore, dram) are not added, since the package includes them.
    """
    if not root.is_dir():
        return [], f"{root} does not exist (no powercap/RAPL interface on this machine)"
    domains: list[RaplDomain] = []
    problems: list[str] = []
    for zone in sorted(root.glob("intel-rapl:*")):
        if zone.name.count(":") != 1:
            continue
        try:
            name = (zone / "name").read_text().strip()
            if not name.startswith("package"):
                continue
            max_range = int((zone / "max_energy_range_uj").read_text().strip())
            domain = RaplDomain(zone, name, max_range)
            domain.read_uj()
        except (OSError, ValueError) as exc:
            problems.append(f"{zone}: {exc.__class__.__name__}: {exc}")
            continue
        domains.append(domain)
    if domains:
        return domains, ""
    if problems:
        return [], "RAPL package counters not readable: " + "; ".join(problems)
    return [], f"no RAPL package domain (intel-rapl:N with name package-*) under {root}"


@dataclass
class EnergyReading:
    """What a meter saw over one timed loop: energy in joules, duration in seconds, mean power in watts."""

    energy_j: float
    duration_s: float
    power_w: float


class RaplMeter:
    """Measure package energy around a code region from RAPL counters (sum over package domains)."""

    source = "rapl"

    def __init__(self, domains: list[RaplDomain]):
        if not domains:
            raise HbvprError("RaplMeter needs at least one readable RAPL package domain")
        self.domains = domains
        self._start_uj: list[int] = []
        self._start_ns = 0

    def describe(self) -> str:
        """Return a one-line description of the counters used."""
        return "Intel RAPL package energy counters: " + ", ".join(
            f"{d.name} ({d.path})" for d in self.domains
        )

    def start(self) -> None:
        """Record the counters and the time at the start of the region."""
        self._start_uj = [d.read_uj() for d in self.domains]
        self._start_ns = time.perf_counter_ns()

    def stop(self) -> EnergyReading:
        """Return the energy since start(): sum of wrap-corrected deltas, and mean power over the region."""
        end_uj = [d.read_uj() for d in self.domains]
        duration_s = (time.perf_counter_ns() - self._start_ns) / 1e9
        delta_uj = sum(
            energy_delta_uj(s, e, d.max_energy_range_uj)
            for s, e, d in zip(self._start_uj, end_uj, self.domains)
        )
        energy_j = delta_uj / 1e6
        power_w = energy_j / duration_s if duration_s > 0 else float("nan")
        return EnergyReading(energy_j, duration_s, power_w)


class FixedPowerMeter:
    """Energy from a user-given constant power: E = P_w x duration."""

    source = "power_watts"

    def __init__(self, power_watts: float):
        check_power_watts(power_watts)
        self.power_w = float(power_watts)
        self._start_ns = 0

    def describe(self) -> str:
        """Return a one-line description of the power figure used."""
        return f"user-given power --power-watts {self.power_w:g} W (not measured by hbvpr)"

    def start(self) -> None:
        """Record the start time of the region."""
        self._start_ns = time.perf_counter_ns()

    def stop(self) -> EnergyReading:
        """Return P_w x elapsed time since start()."""
        duration_s = (time.perf_counter_ns() - self._start_ns) / 1e9
        return EnergyReading(self.power_w * duration_s, duration_s, self.power_w)


@dataclass
class EnergySource:
    """The chosen energy source: meter (None when unavailable), its kind and a note for reports."""

    meter: RaplMeter | FixedPowerMeter | None
    source: str  # "rapl" | "power_watts" | "unavailable"
    note: str
    rapl_note: str = field(default="")

    def to_json(self) -> dict:
        """Return {"source", "note", "rapl"} for result files."""
        return {"source": self.source, "note": self.note, "rapl": self.rapl_note}


def choose_energy_source(power_watts: float | None = None, root: Path = POWERCAP_ROOT) -> EnergySource:
    """Pick --power-watts when given, else RAPL when readable, else "unavailable" (never a made-up figure)."""
    domains, reason = find_rapl_packages(root)
    rapl_note = (
        "readable: " + ", ".join(f"{d.name} ({d.path})" for d in domains) if domains else reason
    )
    if power_watts is not None:
        meter = FixedPowerMeter(power_watts)
        return EnergySource(meter, "power_watts", meter.describe(), rapl_note)
    if domains:
        meter = RaplMeter(domains)
        return EnergySource(meter, "rapl", meter.describe(), rapl_note)
    return EnergySource(
        None,
        "unavailable",
        f"energy unavailable: {reason}; pass --power-watts W to use a measured power figure",
        rapl_note,
    )


def energy_per_image_mj(power_w: float | None, time_per_image_ms: float) -> float | None:
    """Return E_i = P_w x T_i in millijoules (W x ms = mJ), or None when the power is unknown."""
    if power_w is None or power_w != power_w:
        return None
    return float(power_w) * float(time_per_image_ms)
