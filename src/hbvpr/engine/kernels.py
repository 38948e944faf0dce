"""Private numba kernels of the engine (``_name``); call them through ``engine/ops.py`` or the runner.

All kernels take preallocated, C-contiguous outputs and write into them (no allocation in the loops
over pixels, except one small scratch row per parallel iteration). Batch*rows are split over threads
with ``prange``. Float kernels are compiled without fastmath, so every multiply and add rounds on its
own in float32 (no FMA contraction) and each output's sum keeps TFLite's order; the loops are
vectorized ACROSS output channels or output pixels, never inside one sum.

Bit contract: see ``engine/packing.py`` (bit 1 = -1, channel c -> word c//32 bit c%32, LSB first).
Packed tensors are int32 in memory; kernels reinterpret them as uint32 where they shift.
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, prange, types
from numba.extending import intrinsic

FLT_MIN = np.float32(np.finfo(np.float32).tiny)
FLT_LOWEST = np.float32(np.finfo(np.float32).min)

_JIT = {"cache": True, "nogil": True}
_PJIT = {"cache": True, "nogil": True, "parallel": True}


@intrinsic
def _popcount(typingctx, x):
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


@njit(**_JIT)
def _ftz(v):
    """Flush a float32 subnormal to a signed zero (LCE-x86 runs with FTZ/DAZ)."""
    if abs(v) < FLT_MIN:
        return v * np.float32(0.0)
    return v


# ---------------------------------------------------------------------------------------------
# layout helpers
# ---------------------------------------------------------------------------------------------
@njit(**_PJIT)
def _phase_split(x, pad_top, pad_left, stride_w, out):
    """Pad and split columns by stride phase: x [N,H,W,C] -> out [N,C,Hp,sw,Wq].

    out[n, c, y, r, j] = xpad[n, y, j*sw + r, c] (0 outside the image), xpad = x padded by
    (pad_top, pad_left) before; so a stride-sw row of taps becomes a contiguous run over j.
    """
    n_img, h, w, c = x.shape
    hp, wq = out.shape[2], out.shape[4]
    for t in prange(n_img * hp):
        n = t // hp
        y = t % hp
        iy = y - pad_top
        for ch in range(c):
            for r in range(stride_w):
                for j in range(wq):
                    ix = j * stride_w + r - pad_left
                    if 0 <= iy < h and 0 <= ix < w:
                        out[n, ch, y, r, j] = x[n, iy, ix, ch]
                    else:
                        out[n, ch, y, r, j] = 0.0


@njit(**_PJIT)
def _pad_nhwc(x, pad_top, pad_left, out):
    """Copy x [N,H,W,C] into the zeroed interior of out [N,Hp,Wp,C] at (pad_top, pad_left)."""
    n_img, h, w, c = x.shape
    for t in prange(n_img * h):
        n = t // h
        y = t % h
        for xx in range(w):
            for ch in range(c):
                out[n, y + pad_top, xx + pad_left, ch] = x[n, y, xx, ch]


# ---------------------------------------------------------------------------------------------
# first-stage float convolutions
# ---------------------------------------------------------------------------------------------
@njit(**_JIT)
def _dw_row(xph, n, oy, weights, bias, stride_h, stride_w, mult, acc):
    """Depthwise conv of one output row into acc [C*M, OW]: acc = bias; for ky: for kx: acc += x*w.

    xph [N,C,Hp,sw,Wq] from ``_phase_split``; weights [KH,KW,C*M]; output channel oc reads c = oc // M.
    Vectorized across output pixels ox; each (oc, ox) sum keeps the ky-outer, kx-inner order.
    """
    kh, kw, cm = weights.shape
    ow = acc.shape[1]
    for oc in range(cm):
        b = bias[oc]
        for ox in range(ow):
            acc[oc, ox] = b
    for ky in range(kh):
        iy = oy * stride_h + ky
        for kx in range(kw):
            r = kx % stride_w
            q = kx // stride_w
            for oc in range(cm):
                wv = weights[ky, kx, oc]
                c = oc // mult
                for ox in range(ow):
                    acc[oc, ox] = acc[oc, ox] + xph[n, c, iy, r, q + ox] * wv


@njit(**_PJIT)
def _depthwise(xph, weights, bias, stride_h, stride_w, mult, out):
    """Depthwise conv: xph [N,C,Hp,sw,Wq] -> out float32 [N,OH,OW,C*M] (TFLite float32 order)."""
    n_img, oh, ow, cm = out.shape
    for t in prange(n_img * oh):
        n = t // oh
        oy = t % oh
        acc = np.empty((cm, ow), np.float32)
        _dw_row(xph, n, oy, weights, bias, stride_h, stride_w, mult, acc)
        for ox in range(ow):
            for oc in range(cm):
                out[n, oy, ox, oc] = acc[oc, ox]


@njit(**_JIT)
def _pack_columns(acc, ox, dst, n, y, x):
    """Pack the signs of acc[:, ox] (float32 [C, OW]) into dst[n, y, x, :] int32 [ceil(C/32)]."""
    c = acc.shape[0]
    words = dst.shape[3]
    for wd in range(words):
        v = np.uint32(0)
        for b in range(min(32, c - wd * 32)):
            if acc[wd * 32 + b, ox] <= -FLT_MIN:
                v |= np.uint32(1) << np.uint32(b)
        dst[n, y, x, wd] = np.int32(v)


@njit(**_PJIT)
def _depthwise_quantize(xph, weights, bias, stride_h, stride_w, mult, oh, ow, dst, dst_top, dst_left):
    """Depthwise conv [OH, OW] then sign-pack: writes dst int32 [N, *, *, ceil(C*M/32)] at the offset."""
    n_img = xph.shape[0]
    cm = weights.shape[2]
    for t in prange(n_img * oh):
        n = t // oh
        oy = t % oh
        acc = np.empty((cm, ow), np.float32)
        _dw_row(xph, n, oy, weights, bias, stride_h, stride_w, mult, acc)
        for ox in range(ow):
            _pack_columns(acc, ox, dst, n, oy + dst_top, ox + dst_left)


@njit(**_PJIT)
def _depthwise_quantize_bconv1x1(xph, weights, bias, stride_h, stride_w, mult, oh, ow,
                                 filt_t, out_mult, out_bias, k, x_lo, x_hi, out):
    """HB-DS first stage fused per row: depthwise -> sign-pack -> 1x1 binary conv -> float32 out.

    filt_t int32 [words, O] (1x1 filter, transposed); out float32 [N, OH, OW, O] with the bconv
    transform y = f32(f32(clamp(2*popc, x_lo, x_hi)) * out_mult + out_bias).
    """
    n_img = xph.shape[0]
    cm = weights.shape[2]
    words, o_ch = filt_t.shape
    for t in prange(n_img * oh):
        n = t // oh
        oy = t % oh
        acc = np.empty((cm, ow), np.float32)
        bits = np.empty((1, 1, ow, words), np.int32)
        popc = np.empty(o_ch, np.int32)
        _dw_row(xph, n, oy, weights, bias, stride_h, stride_w, mult, acc)
        for ox in range(ow):
            _pack_columns(acc, ox, bits, 0, 0, ox)
        for ox in range(ow):
            for o in range(o_ch):
                popc[o] = 0
            for wd in range(words):
                xw = bits[0, 0, ox, wd]
                for o in range(o_ch):
                    popc[o] += _popcount(xw ^ filt_t[wd, o])
            for o in range(o_ch):
                v = min(max(2 * popc[o], x_lo), x_hi)
                out[n, oy, ox, o] = np.float32(v) * out_mult[o] + out_bias[o]


@njit(**_PJIT)
def _conv2d(xpad, weights_t, bias, stride_h, stride_w, out):
    """Float conv: xpad [N,Hp,Wp,I], weights_t [KH,KW,I,O] -> out [N,OH,OW,O].

    acc = 0; for (ky, kx, ic): acc = f32(acc + f32(x*w)); y = acc + bias. Vectorized across O.
    """
    n_img, oh, ow, o_ch = out.shape
    kh, kw, ci = weights_t.shape[:3]
    for t in prange(n_img * oh):
        n = t // oh
        oy = t % oh
        a0 = np.empty(o_ch, np.float32)
        a1 = np.empty(o_ch, np.float32)
        for ox0 in range(0, ow, 2):
            two = ox0 + 1 < ow
            for o in range(o_ch):
                a0[o] = 0.0
                a1[o] = 0.0
            for ky in range(kh):
                iy = oy * stride_h + ky
                for kx in range(kw):
                    ix0 = ox0 * stride_w + kx
                    ix1 = ix0 + stride_w if two else ix0
                    for ic in range(ci):
                        x0 = xpad[n, iy, ix0, ic]
                        x1 = xpad[n, iy, ix1, ic]
                        for o in range(o_ch):
                            wv = weights_t[ky, kx, ic, o]
                            a0[o] = a0[o] + x0 * wv
                            a1[o] = a1[o] + x1 * wv
            for o in range(o_ch):
                out[n, oy, ox0, o] = a0[o] + bias[o]
            if two:
                for o in range(o_ch):
                    out[n, oy, ox0 + 1, o] = a1[o] + bias[o]


# ---------------------------------------------------------------------------------------------
# sign packing, pooling, batch norm
# ---------------------------------------------------------------------------------------------
@njit(**_PJIT)
def _quantize(x, dst, dst_top, dst_left):
    """Sign-pack x float32 [N,H,W,C] into dst int32 [N,*,*,ceil(C/32)] at (dst_top, dst_left)."""
    n_img, h, w, c = x.shape
    words = dst.shape[3]
    for t in prange(n_img * h):
        n = t // h
        y = t % h
        for xx in range(w):
            for wd in range(words):
                v = np.uint32(0)
                for b in range(min(32, c - wd * 32)):
                    if x[n, y, xx, wd * 32 + b] <= -FLT_MIN:
                        v |= np.uint32(1) << np.uint32(b)
                dst[n, y + dst_top, xx + dst_left, wd] = np.int32(v)


@njit(**_JIT)
def _pool_pixel(x, n, oy, ox, fh, fw, sh, sw, pad_top, pad_left, res):
    """Max over one pool window into res [C] (std::max from the lowest float; padded cells skipped)."""
    h, w, c = x.shape[1], x.shape[2], x.shape[3]
    for ch in range(c):
        res[ch] = FLT_LOWEST
    for fy in range(fh):
        iy = oy * sh + fy - pad_top
        if iy < 0 or iy >= h:
            continue
        for fx in range(fw):
            ix = ox * sw + fx - pad_left
            if ix < 0 or ix >= w:
                continue
            for ch in range(c):
                v = x[n, iy, ix, ch]
                res[ch] = v if res[ch] < v else res[ch]


@njit(**_PJIT)
def _max_pool(x, fh, fw, sh, sw, pad_top, pad_left, out):
    """Max-pool x [N,H,W,C] -> out [N,OH,OW,C]."""
    n_img, oh, ow, c = out.shape
    for t in prange(n_img * oh):
        n = t // oh
        oy = t % oh
        res = np.empty(c, np.float32)
        for ox in range(ow):
            _pool_pixel(x, n, oy, ox, fh, fw, sh, sw, pad_top, pad_left, res)
            for ch in range(c):
                out[n, oy, ox, ch] = res[ch]


@njit(**_PJIT)
def _scale_shift(x, scale, shift, do_mul, do_add, out):
    """Per-channel batch norm as two float32 ops: y = ftz(ftz(x)*s) then y = ftz(y + b) (each optional)."""
    n_img, h, w, c = x.shape
    for t in prange(n_img * h):
        n = t // h
        y = t % h
        for xx in range(w):
            for ch in range(c):
                v = _ftz(x[n, y, xx, ch])
                if do_mul:
                    v = _ftz(v * scale[ch])
                if do_add:
                    v = _ftz(v + shift[ch])
                out[n, y, xx, ch] = v


@njit(**_PJIT)
def _pool_bn_quantize(x, fh, fw, sh, sw, pad_top, pad_left, oh, ow, scale, shift, do_mul, do_add,
                      dst, dst_top, dst_left):
    """Fused max-pool -> [mul] -> [add] -> sign-pack: x float32 [N,H,W,C] -> dst int32 at offset."""
    n_img, c = x.shape[0], x.shape[3]
    words = dst.shape[3]
    for t in prange(n_img * oh):
        n = t // oh
        oy = t % oh
        res = np.empty(c, np.float32)
        for ox in range(ow):
            _pool_pixel(x, n, oy, ox, fh, fw, sh, sw, pad_top, pad_left, res)
            for ch in range(c):
                v = _ftz(res[ch])
                if do_mul:
                    v = _ftz(v * scale[ch])
                if do_add:
                    v = _ftz(v + shift[ch])
                res[ch] = v
            for wd in range(words):
                u = np.uint32(0)
                for b in range(min(32, c - wd * 32)):
                    if res[wd * 32 + b] <= -FLT_MIN:
                        u |= np.uint32(1) << np.uint32(b)
                dst[n, oy + dst_top, ox + dst_left, wd] = np.int32(u)


# ---------------------------------------------------------------------------------------------
# binary convolution
# ---------------------------------------------------------------------------------------------
@njit(**_JIT)
def _bconv_pixel_pair(xpad, n, iy0, ix0, ix1, filt_t, acc0, acc1):
    """Popcounts of two output pixels sharing a row: acc [O] = sum popcount(x XOR w) over taps, words.

    xpad int32 [N,Hp,Wp,words] (already padded with zero words), filt_t int32 [KH,KW,words,O].
    """
    kh, kw, words, o_ch = filt_t.shape
    for o in range(o_ch):
        acc0[o] = 0
        acc1[o] = 0
    for ky in range(kh):
        for kx in range(kw):
            for wd in range(words):
                x0 = xpad[n, iy0 + ky, ix0 + kx, wd]
                x1 = xpad[n, iy0 + ky, ix1 + kx, wd]
                for o in range(o_ch):
                    fo = filt_t[ky, kx, wd, o]
                    acc0[o] += _popcount(x0 ^ fo)
                    acc1[o] += _popcount(x1 ^ fo)


@njit(**_JIT)
def _bconv_transform(acc, out_mult, out_bias, x_lo, x_hi, dst, n, y, x):
    """LCE float output transform: dst[n,y,x,:] = f32(f32(clamp(2*popc, x_lo, x_hi)) * mult' + bias')."""
    for o in range(acc.shape[0]):
        v = min(max(2 * acc[o], x_lo), x_hi)
        dst[n, y, x, o] = np.float32(v) * out_mult[o] + out_bias[o]


@njit(**_PJIT)
def _bconv(xpad, filt_t, stride_h, stride_w, out_mult, out_bias, x_lo, x_hi, out):
    """Binary conv, float output: xpad int32 [N,Hp,Wp,words] -> out float32 [N,OH,OW,O]."""
    n_img, oh, ow, o_ch = out.shape
    for t in prange(n_img * oh):
        n = t // oh
        oy = t % oh
        acc0 = np.empty(o_ch, np.int32)
        acc1 = np.empty(o_ch, np.int32)
        for ox0 in range(0, ow, 2):
            ox1 = ox0 + 1 if ox0 + 1 < ow else ox0
            _bconv_pixel_pair(xpad, n, oy * stride_h, ox0 * stride_w, ox1 * stride_w, filt_t, acc0, acc1)
            _bconv_transform(acc0, out_mult, out_bias, x_lo, x_hi, out, n, oy, ox0)
            if ox1 != ox0:
                _bconv_transform(acc1, out_mult, out_bias, x_lo, x_hi, out, n, oy, ox1)


@njit(**_PJIT)
def _bconv_pool(xpad, filt_t, stride_h, stride_w, out_mult, out_bias, x_lo, x_hi, conv_h, conv_w,
                fh, fw, ph, pw, pad_top, pad_left, oh, ow, scale, shift, do_mul, do_add, do_quant,
                out, dst, dst_top, dst_left):
    """Fused binary conv -> max-pool -> [mul] -> [add] -> [sign-pack], computing only pooled pixels.

    Conv pixels are computed in horizontal pairs; the pool max is taken over the transformed float
    outputs (identical to pooling the conv's float output). Writes out float32 [N,OH,OW,O] when
    not do_quant, else dst int32 [N,*,*,ceil(O/32)] at (dst_top, dst_left).
    """
    n_img = xpad.shape[0]
    o_ch = filt_t.shape[3]
    words = dst.shape[3]
    for t in prange(n_img * oh):
        n = t // oh
        py = t % oh
        acc0 = np.empty(o_ch, np.int32)
        acc1 = np.empty(o_ch, np.int32)
        val = np.empty((2, 1, 1, o_ch), np.float32)
        res = np.empty(o_ch, np.float32)
        for px in range(ow):
            for o in range(o_ch):
                res[o] = FLT_LOWEST
            for fy in range(fh):
                cy = py * ph + fy - pad_top
                if cy < 0 or cy >= conv_h:
                    continue
                for fx0 in range(0, fw, 2):
                    cx0 = px * pw + fx0 - pad_left
                    cx1 = cx0 + 1 if fx0 + 1 < fw else cx0
                    ok0 = 0 <= cx0 < conv_w
                    ok1 = 0 <= cx1 < conv_w and cx1 != cx0
                    if not ok0 and not ok1:
                        continue
                    a0 = cx0 if ok0 else cx1
                    a1 = cx1 if ok1 else a0
                    _bconv_pixel_pair(xpad, n, cy * stride_h, a0 * stride_w, a1 * stride_w, filt_t, acc0, acc1)
                    _bconv_transform(acc0, out_mult, out_bias, x_lo, x_hi, val, 0, 0, 0)
                    _bconv_transform(acc1, out_mult, out_bias, x_lo, x_hi, val, 1, 0, 0)
                    for o in range(o_ch):
                        v0 = val[0, 0, 0, o]
                        r = v0 if res[o] < v0 else res[o]
                        v1 = val[1, 0, 0, o]
                        res[o] = v1 if r < v1 else r
            if do_mul or do_add:
                for o in range(o_ch):
                    v = _ftz(res[o])
                    if do_mul:
                        v = _ftz(v * scale[o])
                    if do_add:
                        v = _ftz(v + shift[o])
                    res[o] = v
            if do_quant:
                for wd in range(words):
                    u = np.uint32(0)
                    for b in range(min(32, o_ch - wd * 32)):
                        if res[wd * 32 + b] <= -FLT_MIN:
                            u |= np.uint32(1) << np.uint32(b)
                    dst[n, py + dst_top, px + dst_left, wd] = np.int32(u)
            else:
                for o in range(o_ch):
                    out[n, py, px, o] = res[o]
