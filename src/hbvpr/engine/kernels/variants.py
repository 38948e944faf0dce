"""The kernel-variant registry (the shape of LCE's ``KernelType`` registrations): per op, named kernels.

Each op the plan builds (``OPS``) has named implementations, each a ``Variant(op, name, priority,
supports, build, preferred)``: ``supports(job, isa)`` says whether it can run this step on this build
(``isa.build_isa()``: avx512-amx | avx512 | avx2 | neon | generic), ``priority`` orders the supported
ones (highest wins), ``build(kernels, job)`` returns the step's run() (None: the op has one
implementation and the runner builds it), ``preferred`` the builds on which the default pick may be
this variant (None: every build; the AVX2 kernels also run on AVX-512 builds, when forced or tested,
but the AVX-512 builds keep their own kernels by default). The plan picks per step at build time
(``choose``); a forced choice (``EngineModel(..., kernels={"bconv2d": "avx2-nibble"})`` or the environment variable
``HBVPR_KERNELS=bconv2d:avx2-nibble,...``) replaces the pick and raises ``HbvprError`` when the name is
unknown or the variant does not support a step.

bconv2d (plain, or fused with its max-pool and tail; ``BConvJob``):
- ``amx`` (30): AMX int8 tiles (``amx/step.py``); avx512-amx builds, pooled stride-1 convs that
  ``amx.amx_supports``, and only when the plan allows AMX (``use_amx``);
- ``vpopcntd`` (20): the 32-bit-lane popcount kernels (``bconv.py``) on builds with AVX-512
  VPOPCNTDQ, where LLVM's ctpop is one instruction per 16 lanes;
- ``avx2-table`` (15, the default on avx2 builds only): the XOR folded into the choice of ``vpshufb``
  table, one lookup + one byte add per 32 channels of an input nibble (``bconv_table.py``, ``popcount_table.table_popc``/``pair_popc``); x86 builds
  with AVX2 (avx2 and the avx512 ones), O a multiple of 32, 32*T < 65536 (16-bit sums);
- ``avx2-nibble`` (10, likewise): nibble words XORed, looked up and added into byte accumulators
  (``bconv_avx2.py``, ``popcount_avx2.nibble_popc``); the same builds, O a multiple of 16. One
  instruction more per lookup than avx2-table: 4-20% slower on Zen 3 (HB12-FN's conv2, best of 30
  calls, three times, on a shared machine);
- ``popcount32`` (0): ``bconv.py`` anywhere (the reference every build has).
first_stage (the HB-DS depthwise -> sign -> 1x1 bconv tile kernel, ``first_stage.py``; ``FirstStageJob``):
- ``avx2-table`` (10, the default on avx2 builds only): the 1x1 conv's popcounts as 8 nibble lookups
  per 32 channels and one byte compare (``popcount_table.table_ge_words``); x86 AVX2 builds, one summed
  word (HB-DS's 3d <= 36 channels with a <= 4-bit last word, or <= 32 channels), O a multiple of 32;
- ``popc-ge16`` (0): 32-bit-lane popcounts and 16-lane compare masks (``masks.popc_ge_words``) anywhere.
conv2d (a float conv, ``conv2d.py``, built from a ``Conv2dJob``): ``simd-regs`` (register blocks of FMAs
for +-1/0 weights, or multiplies and adds), anywhere.
Ops with one implementation: depthwise ``simd-regs``
(``simd.py``'s register blocks), pool and elementwise ``generic``.
"""

from __future__ import annotations

import os
from typing import Callable, NamedTuple

import numpy as np

from ...errors import HbvprError
from . import bconv, bconv_avx2, bconv_table, conv2d, first_stage
from .jit import bind_src
from .amx import amx_supports
from .amx import step as amx_step
from .isa import build_isa, has_vpopcntdq
from .params import BConvGeom, Epilogue, Pool

ENV = "HBVPR_KERNELS"
OPS = ("bconv2d", "first_stage", "depthwise", "conv2d", "pool", "elementwise")
_X86_AVX2 = ("avx2", "avx512", "avx512-amx")


class BConvJob(NamedTuple):
    """One binary conv step as the variants see it.

    x int32 [N,Hp,Wp,words] packed input (padded); filter_bits int32 [O,KH,KW,words]; filt int32 [T, O]
    its tap-major form (``ops.bconv_filter_t``); c_in input channels; transform (m', b', x_lo, x_hi)
    (``ops.bconv_output_transform``); pool and ep the fused max-pool and its ``Epilogue`` (None: plain
    conv into out float32 [N,OH,OW,O]); use_amx whether the plan allows AMX.
    """

    x: np.ndarray
    filter_bits: np.ndarray
    filt: np.ndarray
    c_in: int
    geom: BConvGeom
    transform: tuple
    pool: Pool | None
    ep: Epilogue | None
    out: np.ndarray | None
    use_amx: bool


class FirstStageJob(NamedTuple):
    """The HB-DS first stage as its variants see it: ``first_stage.depthwise_bconv1x1``'s arguments.

    src() returns the graph input; filt/thr from ``first_stage.sign_thresholds``; planes and dst the
    plan's buffers.
    """

    src: Callable
    pad_top: int
    pad_left: int
    dw: object
    oh: int
    filt: np.ndarray
    thr: np.ndarray
    planes: np.ndarray
    dst: np.ndarray


class Conv2dJob(NamedTuple):
    """A float conv step as its variants see it (``conv2d.build``).

    src() returns the input; xpad the zero-padded copy's buffer (None: no padding) at (pad_top, pad_left);
    weights float32 [O, KH, KW, I] as in the file, weights_t their ``ops.conv_weights_t`` form; out the
    step's float32 [N, OH, OW, O] buffer.
    """

    src: Callable
    xpad: np.ndarray | None
    pad_top: int
    pad_left: int
    weights: np.ndarray
    weights_t: np.ndarray
    bias: np.ndarray
    stride: tuple
    out: np.ndarray


def _first_stage_build(tabs_of):
    def build(k, job):
        return bind_src(k.depthwise_bconv1x1, job.src, job.pad_top, job.pad_left, job.dw, job.oh, job.filt, job.thr,
                        job.planes, job.dst, tabs_of(job))
    return build


class Variant(NamedTuple):
    """One registered kernel of an op (fields: the module docstring)."""

    op: str
    name: str
    priority: int
    supports: Callable[[object, str], bool]
    build: Callable | None
    preferred: tuple | None = None


_REGISTRY: dict[str, list[Variant]] = {op: [] for op in OPS}


def register(variant: Variant) -> Variant:
    """Add a variant to the registry (names are unique per op)."""
    if variant.op not in _REGISTRY or any(v.name == variant.name for v in _REGISTRY[variant.op]):
        raise ValueError(f"bad or duplicate kernel variant {variant.op}:{variant.name}")
    _REGISTRY[variant.op].append(variant)
    return variant


def variants(op: str) -> list[Variant]:
    """Return the registered variants of op, highest priority first."""
    return sorted(_REGISTRY[op], key=lambda v: -v.priority)


def supported(op: str, job=None, isa: str | None = None) -> list[Variant]:
    """Return op's variants that support job on this build (isa: default ``build_isa()``), best first."""
    isa = isa or build_isa()
    return [v for v in variants(op) if v.supports(job, isa)]


def parse_forced(spec: str | dict | None) -> dict[str, str]:
    """Return {op: variant name} from ``"op:name,..."`` or a dict; HbvprError for an unknown op or name."""
    if spec is None:
        return {}
    if isinstance(spec, str):
        pairs = [p.strip() for p in spec.split(",") if p.strip()]
        if any(p.count(":") != 1 for p in pairs):
            raise HbvprError(f"{ENV}: expected op:variant[,op:variant...], got {spec!r}")
        spec = dict(p.split(":") for p in pairs)
    if not isinstance(spec, dict):
        raise HbvprError(f"kernels must be a dict {{op: variant}} or 'op:variant,...', got {type(spec).__name__}")
    forced = {}
    for op, name in spec.items():
        op, name = str(op).strip(), str(name).strip()
        if op not in _REGISTRY:
            raise HbvprError(f"unknown kernel op {op!r} (known: {', '.join(OPS)})")
        names = [v.name for v in variants(op)]
        if name not in names:
            raise HbvprError(f"unknown {op} kernel variant {name!r} (known: {', '.join(names)})")
        forced[op] = name
    return forced


def forced_from_env() -> dict[str, str]:
    """Return the choices forced by ``HBVPR_KERNELS`` (empty when unset)."""
    return parse_forced(os.environ.get(ENV) or None)


def choose(op: str, job=None, forced: dict | None = None, step: str = "") -> Variant:
    """Return the variant that runs job: the forced one (HbvprError if it does not support job), else the best."""
    isa = build_isa()
    name = (forced or {}).get(op)
    if name is not None:
        v = next(v for v in variants(op) if v.name == name)
        if not v.supports(job, isa):
            raise HbvprError(f"{op} kernel variant {name!r} does not support step {step or op} on this "
                             f"{isa} build (supported: {', '.join(s.name for s in supported(op, job, isa))})")
        return v
    return next(v for v in supported(op, job, isa) if v.preferred is None or isa in v.preferred)


def _always(job, isa: str) -> bool:
    return True


def _amx_ok(job, isa: str) -> bool:
    return (isa == "avx512-amx" and job.use_amx and job.pool is not None
            and amx_supports(job.filter_bits, job.c_in, (job.geom.stride_h, job.geom.stride_w)))


def _nibble_ok(job, isa: str) -> bool:
    return isa in _X86_AVX2 and job.filt.shape[1] % bconv_avx2.BLOCK_CH == 0


def _table_ok(job, isa: str) -> bool:
    n_taps, o_ch = job.filt.shape
    return isa in _X86_AVX2 and o_ch % 32 == 0 and 32 * n_taps < 65536


register(Variant("bconv2d", "amx", 30, _amx_ok, amx_step.build))
register(Variant("bconv2d", "vpopcntd", 20, lambda job, isa: has_vpopcntdq(), bconv.build))
register(Variant("bconv2d", "avx2-table", 15, _table_ok, bconv_table.build, ("avx2",)))
register(Variant("bconv2d", "avx2-nibble", 10, _nibble_ok, bconv_avx2.build, ("avx2",)))
register(Variant("bconv2d", "popcount32", 0, _always, bconv.build))
register(Variant("first_stage", "avx2-table", 10,
                 lambda job, isa: isa in _X86_AVX2 and first_stage.table_signs_ok(job.filt, job.thr),
                 _first_stage_build(lambda job: first_stage.sign_tables(job.filt, job.thr)), ("avx2",)))
register(Variant("first_stage", "popc-ge16", 0, _always, _first_stage_build(lambda job: None)))
register(Variant("depthwise", "simd-regs", 0, _always, None))
register(Variant("conv2d", "simd-regs", 0, _always, conv2d.build))
register(Variant("pool", "generic", 0, _always, None))
register(Variant("elementwise", "generic", 0, _always, None))

__all__ = ["ENV", "OPS", "BConvJob", "Conv2dJob", "FirstStageJob", "Variant", "choose", "forced_from_env", "parse_forced", "register", "supported",
           "variants"]
