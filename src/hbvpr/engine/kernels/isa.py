"""The instruction set the engine's kernels are built for: one name per build, used by the kernel
variants' ``supports`` predicates, the ceilings and the benchmark's ``machine.isa``.

``build_isa()`` is one of ``avx512-amx``, ``avx512``, ``avx2``, ``neon``, ``generic``. It describes the
code numba emits in this process, not only the host: ``NUMBA_CPU_NAME=haswell`` on an AVX-512 host is an
``avx2`` build (``jit._named_cpu_features`` gives a named CPU its own features), and AMX counts only when
``amx_available()`` (CPU flags, the kernel's permission, ``HBVPR_AMX``).
"""

from __future__ import annotations

import functools
import platform
from typing import NamedTuple

from numba.core import config as numba_config

from . import jit  # noqa: F401 - applies NUMBA_CPU_NAME's own features before they are read here

ISAS = ("avx512-amx", "avx512", "avx2", "neon", "generic")

# Named LLVM CPUs (NUMBA_CPU_NAME) by the widest vector ISA their default features have.
_NAMED_AVX512 = ("skylake-avx512", "cascadelake", "cooperlake", "cannonlake", "icelake-client",
                 "icelake-server", "tigerlake", "rocketlake", "sapphirerapids", "graniterapids",
                 "emeraldrapids", "znver4", "znver5", "x86-64-v4")
_NAMED_AVX2 = ("haswell", "broadwell", "skylake", "alderlake", "raptorlake", "meteorlake", "znver1",
               "znver2", "znver3", "x86-64-v3", "core-avx2")


def _feature_set() -> set[str] | None:
    """The build's target features as names without '+' (None: a named CPU's defaults, see below)."""
    features = numba_config.CPU_FEATURES
    if features is None:
        try:
            import llvmlite.binding as llvm

            return {k for k, v in llvm.get_host_cpu_features().items() if v}
        except (RuntimeError, ImportError):  # pragma: no cover - exotic LLVM builds
            return set()
    if features == "":
        return None
    return {f[1:] for f in features.split(",") if f.startswith("+")}


@functools.lru_cache(maxsize=1)
def _vector_isa() -> str:
    """``build_isa()`` without the AMX check (no import of the AMX kernels: ``simd`` sizes blocks by it)."""
    machine = platform.machine().lower()
    if machine in ("aarch64", "arm64"):
        return "neon"
    if machine not in ("x86_64", "amd64"):
        return "generic"
    features = _feature_set()
    if features is None:  # NUMBA_CPU_NAME=<cpu> with that CPU's default features
        name = (numba_config.CPU_NAME or "").lower()
        if name in _NAMED_AVX512:
            return "avx512"
        return "avx2" if name in _NAMED_AVX2 else "generic"
    if "avx512f" in features and "avx512bw" in features:
        return "avx512"
    if "avx2" in features and "fma" in features:
        return "avx2"
    return "generic"


@functools.lru_cache(maxsize=1)
def build_isa() -> str:
    """Return the vector ISA of this process's engine build (one of ``ISAS``)."""
    isa = _vector_isa()
    if isa == "avx512":
        from .amx import amx_available

        return "avx512-amx" if amx_available() else "avx512"
    return isa


class RegisterFile(NamedTuple):
    """``count`` vector registers of ``bits`` bits each (what register blocks and calibration chains fit in)."""

    count: int
    bits: int

    @property
    def f32_lanes(self) -> int:
        """float32 lanes of one register."""
        return self.bits // 32


def register_file() -> RegisterFile:
    """Return the vector register file of this build: AVX-512 32 x 512 bit (zmm), AVX2 16 x 256 (ymm),
    NEON 32 x 128 (q), other x86 (SSE2) 16 x 128, anything else 32 x 128."""
    isa = _vector_isa()
    if isa == "avx512":
        return RegisterFile(32, 512)
    if isa == "avx2":
        return RegisterFile(16, 256)
    if isa == "neon":
        return RegisterFile(32, 128)
    return RegisterFile(16, 128) if platform.machine().lower() in ("x86_64", "amd64") else RegisterFile(32, 128)


def has_vpopcntdq() -> bool:
    """True when the build has AVX-512 VPOPCNTDQ (a native 16-lane int32 popcount)."""
    features = _feature_set()
    if features is None:
        return (numba_config.CPU_NAME or "").lower() in ("icelake-client", "icelake-server", "tigerlake",
                                                          "rocketlake", "sapphirerapids", "graniterapids",
                                                          "emeraldrapids", "znver4", "znver5")
    return "avx512vpopcntdq" in features
