"""JIT settings, the parallel/serial kernel registry and the scalar helpers every kernel module uses.

``pkernel`` compiles a kernel twice: as a ``prange`` kernel (``PARALLEL``) and as a serial twin
(``SERIAL``, its own qualname and numba cache entry, no OpenMP region) for the 1-thread path and for
whole images run concurrently on Python threads (all kernels are nogil). ``kernel_set(parallel)``
returns one of the two sets as attributes by name.
"""

from __future__ import annotations

import os
import types as pytypes

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import config as numba_config
from numba.extending import intrinsic


def _prefer_512bit_vectors() -> None:
    """Let LLVM use 512-bit vectors on AVX-512 CPUs (it prefers 256-bit by default on Intel).

    Only takes effect if no numba function was compiled yet in this process; set
    ``HBVPR_VECTOR_WIDTH=256`` (or ``NUMBA_CPU_FEATURES``) to keep LLVM's default.
    """
    if os.environ.get("HBVPR_VECTOR_WIDTH") == "256" or numba_config.CPU_FEATURES is not None:
        return
    if numba_config.CPU_NAME not in (None, "host"):  # an explicit target CPU (e.g. haswell): its own features
        return
    try:
        import llvmlite.binding as llvm

        features = llvm.get_host_cpu_features()
    except (RuntimeError, ImportError):  # pragma: no cover - exotic LLVM builds
        return
    if features.get("avx512f") and numba_config.ENABLE_AVX:
        numba_config.CPU_FEATURES = features.flatten() + ",-prefer-256-bit"


def _cache_dir_per_cpu() -> None:
    """Give code built for an explicit ``NUMBA_CPU_NAME`` (e.g. haswell) its own subfolder of NUMBA_CACHE_DIR.

    Portability runs (``NUMBA_CPU_NAME=haswell``) then never load, or overwrite, the native build's cache
    files. Only takes effect before the kernels are decorated (this module is imported first).
    """
    if numba_config.CPU_NAME not in (None, "host") and numba_config.CACHE_DIR:
        sub = f"cpu-{numba_config.CPU_NAME}"
        if os.path.basename(os.path.normpath(numba_config.CACHE_DIR)) != sub:
            numba_config.CACHE_DIR = os.path.join(numba_config.CACHE_DIR, sub)


def _named_cpu_features() -> None:
    """Build for a named ``NUMBA_CPU_NAME`` (e.g. haswell) with that CPU's own instruction set.

    numba takes the *host's* features unless NUMBA_CPU_FEATURES is set, so NUMBA_CPU_NAME=haswell alone
    still emits AVX-512 on an AVX-512 host; an empty feature string makes LLVM use the named CPU's
    defaults (haswell: AVX2 + FMA, no AVX-512). Only takes effect before the first compilation.
    """
    if numba_config.CPU_NAME not in (None, "host") and numba_config.CPU_FEATURES is None:
        numba_config.CPU_FEATURES = ""


_named_cpu_features()
_prefer_512bit_vectors()
_cache_dir_per_cpu()

FLT_MIN = np.float32(np.finfo(np.float32).tiny)
FLT_LOWEST = np.float32(np.finfo(np.float32).min)

JIT = {"cache": True, "nogil": True}
PJIT = {"cache": True, "nogil": True, "parallel": True}

SERIAL: dict = {}  # name -> single-threaded twin of each parallel kernel (prange runs as range)
PARALLEL: dict = {}  # name -> the parallel kernel


def pkernel(func=None, *, name: str | None = None, **flags):
    """Compile ``func`` as a parallel kernel (returned) and as a serial twin in ``SERIAL[name]``.

    The twin (its own qualname, so its own numba cache entry) has no OpenMP region: it is what the
    1-thread path and the per-thread batch parts run, with no fork/join or spin-wait cost. ``name``
    (default: the function's) and extra numba ``flags`` (e.g. fastmath) register a variant of the same
    code under another name. Usable as ``@pkernel`` or ``pkernel(func, name=..., **flags)``.
    """
    if func is None:
        return lambda f: pkernel(f, name=name, **flags)
    name = name or func.__name__

    def clone(suffix):
        f = pytypes.FunctionType(func.__code__, func.__globals__, func.__name__, func.__defaults__,
                                 func.__closure__)
        f.__qualname__ = func.__qualname__ + suffix
        f.__doc__ = func.__doc__
        f.__module__ = func.__module__
        return f

    variant = "" if name == func.__name__ else f"__{name}"
    SERIAL[name] = njit(**JIT, **flags)(clone(variant + "__serial"))
    PARALLEL[name] = njit(**PJIT, **flags)(clone(variant) if variant else func)
    return PARALLEL[name]


def kernel_set(parallel: bool) -> pytypes.SimpleNamespace:
    """Return the parallel kernels (``parallel=True``) or their serial twins as attributes by name."""
    return pytypes.SimpleNamespace(**(PARALLEL if parallel else SERIAL))


@intrinsic
def popcount(typingctx, x):
    """Return popcount of the low 32 bits of integer x as int32 (LLVM ctpop; vpopcntd with AVX512-VPOPCNTDQ).

    numba widens int32 ^ int32 to int64 (sign-extended), so the value is truncated to 32 bits first.
    """
    if not isinstance(x, types.Integer):
        return None
    sig = types.int32(x)

    def codegen(context, builder, signature, args):
        i32 = ir.IntType(32)
        v = args[0]
        if x.bitwidth > 32:
            v = builder.trunc(v, i32)
        elif x.bitwidth < 32:
            v = builder.zext(v, i32)
        return builder.ctpop(v)

    return sig, codegen


if numba_config.DISABLE_JIT:  # pure-Python fallback (coverage runs with NUMBA_DISABLE_JIT=1)

    def popcount(x):  # noqa: F811
        """Return popcount of the low 32 bits of x as int32."""
        return np.int32(bin(int(x) & 0xFFFFFFFF).count("1"))


@njit(inline="always", **JIT)
def ftz(v):
    """Flush a float32 subnormal to a signed zero (LCE-x86 runs with FTZ/DAZ)."""
    if abs(v) < FLT_MIN:
        return v * np.float32(0.0)
    return v


def entry_point(kernel, *args):
    """Return ``kernel``'s compiled entry point for the types of ``args`` (compiled or loaded from cache now).

    Calling it skips numba's per-call type dispatch, which costs ~15 us for a named-tuple argument (the
    grouped parameters, ``params.py``): plans bind every step once. The caller must pass arguments of the
    same types later (the plan's buffers and parameters never change type). With NUMBA_DISABLE_JIT the
    plain Python function is returned.
    """
    if numba_config.DISABLE_JIT:
        return kernel
    from numba import typeof

    return kernel.compile(tuple(typeof(a) for a in args))


def bind(kernel, *args):
    """Return a zero-argument call of ``kernel(*args)`` through its compiled entry point (no type dispatch)."""
    fn = entry_point(kernel, *args)
    return lambda: fn(*args)


def bind_src(kernel, src, *args):
    """Like ``bind`` for a kernel whose first argument is ``src()`` (the graph input is bound at run time)."""
    fn = entry_point(kernel, src(), *args)
    return lambda: fn(src(), *args)
