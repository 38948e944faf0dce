"""Checked public wrappers around the numba kernels, one per engine op kind (batch NHWC arrays).

Each wrapper validates dtypes and shapes (``HbvprError`` on bad input), allocates the output and calls
the kernel in ``engine/kernels/``. The semantics are those of ``ir/graph.py``; the slow
reference versions with the same names live in ``tests/naive.py``.
"""

from __future__ import annotations

import sys

import numpy as np

from ..errors import HbvprError
from . import kernels as K
from .kernels.params import BConvGeom, Depthwise, Pool, epilogue, out_transform
from ..ir.graph import conv_output_size
from .packing import packed_words

_ACT_RANGES = {"NONE": (None, None), "RELU": (0, None), "RELU6": (0, 6), "RELU_N1_TO_1": (-1, 1)}


def _nhwc(x, dtype, what: str) -> np.ndarray:
    if not isinstance(x, np.ndarray):
        raise HbvprError(f"{what}: expected a numpy array, got {type(x).__name__}")
    if x.dtype != dtype:
        raise HbvprError(f"{what}: expected dtype {np.dtype(dtype).name}, got {x.dtype}")
    if x.ndim != 4:
        raise HbvprError(f"{what}: expected a 4-D NHWC array, got shape {list(x.shape)}")
    return np.ascontiguousarray(x)


def _pair(v) -> tuple[int, int]:
    if isinstance(v, (int, np.integer)):
        return int(v), int(v)
    return int(v[0]), int(v[1])


def pad_amounts(h: int, w: int, kh: int, kw: int, stride, padding: str) -> tuple[int, int, int, int, int, int]:
    """Return (OH, OW, pad_top, pad_bottom, pad_left, pad_right) by TFLite's SAME/VALID rule."""
    sh, sw = _pair(stride)
    oh, pt = conv_output_size(h, kh, sh, padding)
    ow, pl = conv_output_size(w, kw, sw, padding)
    pb = max((oh - 1) * sh + kh - h - pt, 0)
    pr = max((ow - 1) * sw + kw - w - pl, 0)
    if oh < 1 or ow < 1:
        raise HbvprError(f"kernel {kh}x{kw} does not fit a {h}x{w} input")
    return oh, ow, pt, pb, pl, pr


def bconv_output_transform(post_multiplier, post_bias, k: int, activation: str):
    """Return LCE's folded float transform (mult' f32 [O], bias' f32 [O], x_lo, x_hi) for K = KH*KW*Cin.

    mult' = f32(-m), bias' = f32(b + K*m) (in double); x = clamp(2*popc, x_lo, x_hi) with
    x_lo = K - act_max, x_hi = K - act_min and the activation range intersected with [-K, K];
    y = f32(f32(x) * mult' + bias').
    """
    if activation not in _ACT_RANGES:
        raise HbvprError(f"bconv2d: unsupported activation {activation!r}")
    m = np.asarray(post_multiplier, np.float64)
    b = np.asarray(post_bias, np.float64)
    mult = (-m).astype(np.float32)
    bias = (b + k * m).astype(np.float32)
    lo, hi = _ACT_RANGES[activation]
    act_min = -k if lo is None else max(lo, -k)
    act_max = k if hi is None else min(hi, k)
    return mult, bias, int(k - act_max), int(k - act_min)


def phase_planes(x: np.ndarray, kh: int, kw: int, stride, padding: str):
    """Pad x [N,H,W,C] and split it by stride phase into flat planes for the depthwise kernel.

    Returns (planes float32 [N, C, sh, sw, P], OH, OW, row_len) with
    planes[n, c, ry, rx, i*row_len + j] = xpad[n, i*sh + ry, j*sw + rx, c]; row_len = ceil(Wp / sw);
    P covers every tile of flat output positions (see ``kernels/depthwise.py``).
    """
    n, h, w, c = x.shape
    sh, sw = _pair(stride)
    oh, ow, pt, pb, pl, pr = pad_amounts(h, w, kh, kw, stride, padding)
    row_len, plane = plane_geometry(oh, w + pl + pr, kh, kw, sh, sw)
    planes = np.zeros((n, c, sh, sw, plane), np.float32)
    K.layout.phase_planes(x, pt, pl, sh, sw, row_len, planes)
    return planes, oh, ow, row_len


def plane_geometry(oh: int, padded_w: int, kh: int, kw: int, sh: int, sw: int) -> tuple[int, int]:
    """Return (row_len, plane length P) of the depthwise phase planes.

    row_len = ceil(Wp / sw); P = ceil(OH*row_len / T)*T + (KH-1)//sh * row_len + (KW-1)//sw, T = DW_TILE.
    """
    row_len = -(-padded_w // sw)
    tiles = -(-(oh * row_len) // K.DW_TILE)
    return row_len, tiles * K.DW_TILE + (kh - 1) // sh * row_len + (kw - 1) // sw


def depthwise_conv2d(x, weights, bias, stride, padding, depth_multiplier) -> np.ndarray:
    """Depthwise conv: x f32 [N,H,W,C], weights f32 [KH,KW,C*M], bias f32 [C*M] -> f32 [N,OH,OW,C*M].

    y[.., c*M+m] = bias + sum_{ky,kx} x*w, float32, ky outer / kx inner, separate mul and add.
    """
    x = _nhwc(x, np.float32, "depthwise_conv2d input")
    kh, kw, cm = weights.shape
    if cm != x.shape[3] * depth_multiplier or bias.shape != (cm,):
        raise HbvprError(f"depthwise_conv2d: weights {list(weights.shape)} / bias {list(bias.shape)} do not "
                         f"match {x.shape[3]} input channels x multiplier {depth_multiplier}")
    sh, sw = _pair(stride)
    planes, oh, ow, row_len = phase_planes(x, kh, kw, stride, padding)
    out = np.empty((x.shape[0], oh, ow, cm), np.float32)
    dw = Depthwise(np.ascontiguousarray(weights, np.float32), np.ascontiguousarray(bias, np.float32), sh, sw,
                   int(depth_multiplier), row_len)
    K.depthwise.depthwise(planes, dw, out)
    return out


def conv2d(x, weights, bias, stride, padding) -> np.ndarray:
    """Float conv: x f32 [N,H,W,I], weights f32 [O,KH,KW,I], bias [O] -> f32 [N,OH,OW,O].

    acc = 0; for (ky, kx, ic): acc = f32(acc + f32(x*w)); y = acc + bias (zero padding).
    """
    x = _nhwc(x, np.float32, "conv2d input")
    o, kh, kw, ci = weights.shape
    if ci != x.shape[3] or bias.shape != (o,):
        raise HbvprError(f"conv2d: weights {list(weights.shape)} / bias {list(bias.shape)} do not match "
                         f"{x.shape[3]} input channels")
    n, h, w, _ = x.shape
    oh, ow, pt, pb, pl, pr = pad_amounts(h, w, kh, kw, stride, padding)
    xpad = pad_input(x, pt, pb, pl, pr)
    out = np.empty((n, oh, ow, o), np.float32)
    sh, sw = _pair(stride)
    K.conv2d.conv2d(xpad, conv_weights_t(weights), np.ascontiguousarray(bias, np.float32), sh, sw,
                    K.conv2d.products_exact(weights), out)
    return out


def conv_weights_t(weights: np.ndarray) -> np.ndarray:
    """Transpose float conv weights [O,KH,KW,I] -> [KH, KW*I, O'] (taps of a row, then output channels),
    zero-padded to O' = ``kernels.conv2d.padded_channels(O)`` (whole register blocks)."""
    o, kh, kw, ci = weights.shape
    out = K.layout.aligned_zeros((kh, kw * ci, K.conv2d.padded_channels(o)), np.float32)  # whole-line vector loads
    out[:, :, :o] = np.transpose(weights, (1, 2, 3, 0)).reshape(kh, kw * ci, o)
    return out


def bconv_filter_t(filter_bits: np.ndarray) -> np.ndarray:
    """Flatten and transpose packed filters int32 [O,KH,KW,words] -> [KH*KW*words, O] (taps, then O)."""
    o = filter_bits.shape[0]
    return np.ascontiguousarray(filter_bits.reshape(o, -1).T, np.int32)


def pad_input(x: np.ndarray, pt: int, pb: int, pl: int, pr: int) -> np.ndarray:
    """Return x [N,H,W,C] zero-padded spatially (a copy only when some padding is needed)."""
    if pt == pb == pl == pr == 0:
        return x
    n, h, w, c = x.shape
    out = np.zeros((n, h + pt + pb, w + pl + pr, c), x.dtype)
    K.layout.pad_nhwc(x, pt, pl, out)
    return out


def quantize(x) -> np.ndarray:
    """Sign-pack: f32 [N,H,W,C] -> int32 [N,H,W,ceil(C/32)], bit = (x <= -FLT_MIN)."""
    x = _nhwc(x, np.float32, "quantize input")
    n, h, w, c = x.shape
    out = np.empty((n, h, w, packed_words(c)), np.int32)
    K.epilogue.quantize(x, out, 0, 0)
    return out


def bconv2d(x_bits, filter_bits, post_multiplier, post_bias, channels_in, stride, padding,
            activation="NONE") -> np.ndarray:
    """Binary conv: int32 [N,H,W,words] * int32 [O,KH,KW,words] -> f32 [N,OH,OW,O].

    popc = sum over taps/words of popcount(x XOR w) (SAME pads with zero words = +1), K = KH*KW*Cin,
    y = LCE transform of clamp(2*popc) (see ``bconv_output_transform``).
    """
    x_bits = _nhwc(x_bits, np.int32, "bconv2d input")
    o, kh, kw, words = filter_bits.shape
    if filter_bits.dtype != np.int32 or words != x_bits.shape[3] or words != packed_words(channels_in):
        raise HbvprError(f"bconv2d: filter {list(filter_bits.shape)} {filter_bits.dtype} does not match input "
                         f"words {x_bits.shape[3]} / channels_in {channels_in}")
    n, h, w, _ = x_bits.shape
    oh, ow, pt, pb, pl, pr = pad_amounts(h, w, kh, kw, stride, padding)
    xpad = pad_input(x_bits, pt, pb, pl, pr)
    mult, bias, lo, hi = bconv_output_transform(post_multiplier, post_bias, kh * kw * channels_in, activation)
    out = np.empty((n, oh, ow, o), np.float32)
    sh, sw = _pair(stride)
    K.bconv.bconv(xpad, BConvGeom(kh, kw, sh, sw), bconv_filter_t(filter_bits), out_transform(mult, bias, lo, hi), out)
    return out


def max_pool2d(x, filter, stride, padding) -> np.ndarray:
    """Max-pool f32 [N,H,W,C] -> [N,OH,OW,C]; SAME-padded cells excluded (std::max from lowest float)."""
    x = _nhwc(x, np.float32, "max_pool2d input")
    n, h, w, c = x.shape
    pool = pool_params(h, w, filter, stride, padding)
    out = np.empty((n, pool.oh, pool.ow, c), np.float32)
    K.epilogue.max_pool(x, pool, epilogue(out=out))
    return out


def pool_params(h: int, w: int, filter, stride, padding: str) -> Pool:
    """Return the kernels' ``Pool`` record of a max-pool over an h x w input (TFLite's SAME/VALID rule)."""
    fh, fw = _pair(filter)
    sh, sw = _pair(stride)
    oh, ow, pt, _, pl, _ = pad_amounts(h, w, fh, fw, stride, padding)
    return Pool(fh, fw, sh, sw, pt, pl, int(h), int(w), oh, ow)


def ftz_array(a: np.ndarray) -> np.ndarray:
    """Return float32 a with subnormals flushed to signed zeros (LCE-x86 runs with DAZ)."""
    a = np.ascontiguousarray(a, np.float32)
    return np.where(np.abs(a) < np.finfo(np.float32).tiny, a * np.float32(0), a).astype(np.float32)


def _elementwise(x, constant, do_mul: bool, what: str) -> np.ndarray:
    x = _nhwc(x, np.float32, f"{what} input")
    constant = ftz_array(constant)
    if constant.shape != (x.shape[3],):
        raise HbvprError(f"{what}: constant of shape {list(constant.shape)} does not match {x.shape[3]} channels")
    out = np.empty_like(x)
    K.epilogue.scale_shift(x, constant, constant, do_mul, not do_mul, out)
    return out


def mul(x, constant) -> np.ndarray:
    """y = ftz(ftz(x) * ftz(c)), c f32 [C] broadcast over the last axis."""
    return _elementwise(x, constant, True, "mul")


def add(x, constant) -> np.ndarray:
    """y = ftz(ftz(x) + ftz(c)), c f32 [C] broadcast over the last axis."""
    return _elementwise(x, constant, False, "add")


def run_op(op, x: np.ndarray, impl=None) -> np.ndarray:
    """Run one ``graph.Op`` record on batch ``x`` with the unfused kernels.

    ``impl``: a module with the same op functions (default: this one); the slow references in
    ``tests/naive.py`` reuse this dispatch with ``impl=naive``.
    """
    m = impl if impl is not None else sys.modules[__name__]
    p, a = op.params, op.arrays
    if op.kind == "depthwise_conv2d":
        return m.depthwise_conv2d(x, a["weights"], a["bias"], p["stride"], p["padding"], p["depth_multiplier"])
    if op.kind == "conv2d":
        return m.conv2d(x, a["weights"], a["bias"], p["stride"], p["padding"])
    if op.kind == "quantize":
        return m.quantize(x)
    if op.kind == "bconv2d":
        return m.bconv2d(x, a["filter_bits"], a["post_multiplier"], a["post_bias"], p["channels_in"],
                         p["stride"], p["padding"], p["activation"])
    if op.kind == "max_pool2d":
        return m.max_pool2d(x, p["filter"], p["stride"], p["padding"])
    if op.kind in ("mul", "add"):
        return getattr(m, op.kind)(x, a["constant"])
    raise HbvprError(f"op {op.name!r}: unsupported kind {op.kind!r}")
