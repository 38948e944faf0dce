"""Describe the machine a benchmark ran on: CPU model, core counts, OS, Python and library versions.

Nothing here imports torch or numba: versions come from package metadata
(``importlib.metadata``), so describing the machine costs milliseconds and changes no state.
"""

from __future__ import annotations

import os
import platform
import sys
from importlib import metadata
from pathlib import Path

from ..util import usable_cpus

# Distribution names whose versions a benchmark result should carry.
LIBRARIES = (
    "hbvpr",
    "numpy",
    "numba",
    "llvmlite",
    "torch",
    "opencv-python-headless",
    "scikit-image",
    "flatbuffers",
    "tflite",
    "larq-compute-engine",
)


def cpu_model(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """Return the CPU model string ("Intel(R) Xeon(R) ...") from /proc/cpuinfo, or platform's guess."""
    try:
        for line in cpuinfo.read_text(errors="replace").splitlines():
            key, _, value = line.partition(":")
            if key.strip() in ("model name", "Model", "Hardware") and value.strip():
                return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


SIMD_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512bw", "avx512_vpopcntdq", "amx_tile", "amx_int8",
              "neon", "asimd")


def cpu_simd_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> list[str]:
    """Return the SIMD feature flags of interest (popcount/vector width) listed in /proc/cpuinfo."""
    try:
        for line in cpuinfo.read_text(errors="replace").splitlines():
            key, _, value = line.partition(":")
            if key.strip() in ("flags", "Features"):
                present = set(value.split())
                return [f for f in SIMD_FLAGS if f in present]
    except OSError:
        pass
    return []


def library_versions(names: tuple[str, ...] = LIBRARIES) -> dict[str, str | None]:
    """Return {distribution name: installed version or None when not installed}."""
    versions: dict[str, str | None] = {}
    for name in names:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def usable_cores() -> int:
    """Return the number of CPU cores this process may run on (sched affinity, else os.cpu_count)."""
    return usable_cpus()


def describe_machine() -> dict:
    """Return a JSON-able description of this machine: cpu_model, logical/usable cores, os, python, libraries."""
    return {
        "cpu_model": cpu_model(),
        "architecture": platform.machine(),
        "simd_flags": cpu_simd_flags(),
        "logical_cores": os.cpu_count(),
        "usable_cores": usable_cores(),
        "os": f"{platform.system()} {platform.release()}",
        "python": sys.version.split()[0],
        "numba_num_threads_env": os.environ.get("NUMBA_NUM_THREADS"),
        "engine_amx": engine_uses_amx(),
        "isa": engine_isa(),
        "libraries": library_versions(),
    }


def engine_isa() -> str | None:
    """The engine build's vector ISA (``engine.kernels.isa.ISAS``), None if the engine cannot load."""
    try:
        from ..engine.kernels.isa import build_isa
    except ImportError:
        return None
    return build_isa()


def engine_uses_amx() -> bool | None:
    """True if the engine runs its binary convs on AMX tiles here (CPU, OS, HBVPR_AMX); None if unknown."""
    try:
        from ..engine.kernels.amx import amx_available
    except ImportError:
        return None
    return amx_available()


def machine_summary(machine: dict) -> str:
    """Return a one-line human summary of a describe_machine() dict."""
    libs = machine.get("libraries", {})
    shown = ", ".join(f"{k} {v}" for k, v in libs.items() if v is not None)
    return (
        f"{machine.get('cpu_model')} ({machine.get('usable_cores')} usable of "
        f"{machine.get('logical_cores')} logical cores, {machine.get('architecture')}"
        f"{', engine on AMX tiles' if machine.get('engine_amx') else ''}), "
        f"{machine.get('os')}, Python {machine.get('python')}; {shown}"
    )
