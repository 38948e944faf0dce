"""The one epilogue of every fused kernel: pool -> [mul] -> [add] -> sign-pack or store.

Pooled values arrive in two ways: as floats (``pool_pixel`` over a float tensor, or the popcount bconv's
running max of its transformed cells) or as integers held per conv pixel (the AMX kernel's dot products), pooled by ``pool_ints_row`` through the monotone
``OutTransform`` (params.py). Either way ``finish_row`` applies the ``Epilogue`` to each pooled row. The kernels here are
the unfused pool / batch-norm / sign-pack ops and the pool step of the HB-DS first stage's pre-pool
signs (``pool_signs``: an OR per window, see ``first_stage``).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .jit import FLT_LOWEST, FLT_MIN, JIT, ftz, pkernel
from .params import EpMode
from .masks import ge_mask16, sign_mask32


@njit(inline="always", **JIT)
def scale_shift_pixel(res, c, scale, shift, do_mul, do_add):
    """In place on res f32 [>= c]: v = ftz(v); v = ftz(v*scale) if do_mul; v = ftz(v+shift) if do_add.

    MUL and ADD round separately (LCE runs them as two ops), never as one FMA.
    """
    for ch in range(c):
        v = ftz(res[ch])
        if do_mul:
            v = ftz(v * scale[ch])
        if do_add:
            v = ftz(v + shift[ch])
        res[ch] = v


@njit(inline="always", **JIT)
def pack_pixel(res, c, dst, n, y, x):
    """Sign-pack res[:c] into dst int32 [n, y, x, :]: bit b of word w is 1 iff res[32w+b] <= -FLT_MIN."""
    full = c // 32
    for wd in range(full):  # whole words: vector compares and mask moves
        dst[n, y, x, wd] = sign_mask32(res, wd * 32)
    for wd in range(full, dst.shape[3]):  # the last, partial word (and zero words past c)
        u = np.uint32(0)
        for b in range(max(0, c - wd * 32)):
            u |= np.uint32(res[wd * 32 + b] <= -FLT_MIN) << np.uint32(b)
        dst[n, y, x, wd] = np.int32(u)


@njit(inline="always", **JIT)
def finish_row(res_row, ow, scale, shift, out, dst, mode, n, y):
    """Apply an ``Epilogue`` (its arrays and ``EpMode`` mode) to pooled row y of image n: res_row f32 [>= ow, C].

    res_row is clobbered. The mode's branches sit outside the pixel loops (a loop-invariant branch inside
    them keeps LLVM from vectorizing the channel loops).
    """
    c = res_row.shape[1]
    if mode.do_mul or mode.do_add:
        for x in range(ow):
            scale_shift_pixel(res_row[x], c, scale, shift, mode.do_mul, mode.do_add)
    if mode.do_quant:
        for x in range(ow):
            pack_pixel(res_row[x], c, dst, n, y + mode.dst_top, x + mode.dst_left)
    else:
        for x in range(ow):
            row = out[n, y, x]
            src = res_row[x]
            for o in range(c):
                row[o] = src[o]


@njit(inline="always", **JIT)
def pick(lo, hi, mask):
    """Return lo where mask is -1, hi where it is 0 (int32; the ``OutTransform.take_min`` mask), branch-free."""
    return (lo & mask) | (hi & ~mask)


@njit(inline="always", **JIT)
def transform_q(mult, bias, qm, o, q):
    """LCE's float output transform of integer q for channel o (an ``OutTransform``'s arrays and ``QMap`` qm)."""
    v = np.float32(q) * qm.scale + qm.offset  # exact: small integers in float32 (see params.py)
    v = qm.x_lo if v < qm.x_lo else v
    v = qm.x_hi if v > qm.x_hi else v
    return v * mult[o] + bias[o]


@njit(**JIT)
def signs_of_q(mult, bias, qm, scale, shift, do_mul, do_add, qs, out):
    """out[0, o, j] = y = transform_q(o, qs[j]) and out[1, o, j] = [bn(y) <= -FLT_MIN] (1.0 / 0.0).

    bn = ``scale_shift_pixel``'s ftz, [ftz(v*scale)], [ftz(v+shift)]; mult/bias/qm an ``OutTransform``'s,
    qs int64 [J], out float32 [2, O, J]: the exact float chain from an integer to its stored sign bit.
    """
    for o in range(mult.shape[0]):
        for j in range(qs.shape[0]):
            y = transform_q(mult, bias, qm, o, qs[j])
            v = ftz(y)
            if do_mul:
                v = ftz(v * scale[o])
            if do_add:
                v = ftz(v + shift[o])
            out[0, o, j] = y
            out[1, o, j] = np.float32(1.0) if v <= -FLT_MIN else np.float32(0.0)


def monotone_threshold(bits: np.ndarray):
    """Return (1, t) if bits bool [J] = [j >= t], (-1, t) if bits = [-j >= t], or None (not monotone in j).

    t = the first set index (J if none) or minus the last set index (1 if none).
    """
    on = np.flatnonzero(bits)
    if np.all(bits[1:] >= bits[:-1]):
        return 1, int(on[0]) if len(on) else len(bits)
    if np.all(bits[1:] <= bits[:-1]):
        return -1, -int(on[-1])
    return None


def pooled_sign_thresholds(tr, ep, n_q: int):
    """Return int32 [2, O] (sgn, thr) for ``threshold_pixel``, or None where a channel's sign is not monotone.

    The pooled popcount q = pick(lo, hi, take_min) of ``tr`` (an ``OutTransform``) becomes, through
    ``transform_q`` and the ``Epilogue`` ep's batch norm and sign (``signs_of_q``), the stored bit
    [sgn * q >= thr] for every q in 0 .. n_q-1 (checked here, all of them): the float epilogue tabulated
    once per plan.
    """
    mult, bias, _, qm = tr
    o_ch = mult.shape[0]
    q = np.arange(n_q)
    ys = np.empty((2, o_ch, n_q), np.float32)
    signs_of_q(mult, bias, qm, ep.scale, ep.shift, ep.mode.do_mul, ep.mode.do_add, q, ys)
    out = np.empty((2, o_ch), np.int32)
    for o in range(o_ch):
        s = ys[1, o] > 0
        st = monotone_threshold(s)
        if st is None or not np.array_equal(s, st[0] * q >= st[1]):
            return None
        out[:, o] = st
    return out


@njit(inline="always", **JIT)
def threshold_pixel(lo, hi, take_min, sthr, v, dst, n, y, x):
    """Pack one window's pooled signs into dst int32 [n, y, x, :]: bit o = [sgn[o] * pick(lo, hi, take_min)[o] >= thr[o]].

    lo/hi int32 [O] the window's popcount min/max (O a multiple of 32, as the table variant requires),
    sthr int32 [2, O] (sgn row, thr row: ``pooled_sign_thresholds``), v int32 [O] scratch; 16 channels per
    vector compare (``masks.ge_mask16``).
    """
    o_ch = lo.shape[0]
    for o in range(o_ch):
        v[o] = sthr[0, o] * pick(lo[o], hi[o], take_min[o])
    for wd in range(o_ch // 32):
        m = ge_mask16(v, 32 * wd, sthr, o_ch + 32 * wd) | (ge_mask16(v, 32 * wd + 16, sthr, o_ch + 32 * wd + 16) << 16)
        dst[n, y, x, wd] = np.int32(m)


@njit(inline="always", **JIT)
def window_min_max(cells, pitch, row0, y0, x0, fh, fw, h, w, lo, hi):
    """Per channel min and max (int32) over a pool window of integer rows into lo/hi [C].

    Window cells (y, x) for y in [y0, y0+FH), x in [x0, x0+FW) inside [0, h) x [0, w) (padded cells
    skipped); cell (y, x) is the row cells[(y - row0) * pitch + x] of the 2-D array cells [*, C].
    """
    c = lo.shape[0]
    for ch in range(c):
        lo[ch] = 2147483647
        hi[ch] = -2147483647
    for y in range(max(y0, 0), min(y0 + fh, h)):
        for x in range(max(x0, 0), min(x0 + fw, w)):
            row = cells[(y - row0) * pitch + x]
            for ch in range(c):
                v = np.int32(row[ch])
                lo[ch] = min(lo[ch], v)
                hi[ch] = max(hi[ch], v)


@njit(inline="always", **JIT)
def _ints_2x2(cells, pitch, row0, y0, x0, mult, bias, take_min, qm, res):
    """The paper's 2x2 window at (y0, x0), inside the input: one pass over the channels."""
    r00 = cells[(y0 - row0) * pitch + x0]
    r01 = cells[(y0 - row0) * pitch + x0 + 1]
    r10 = cells[(y0 + 1 - row0) * pitch + x0]
    r11 = cells[(y0 + 1 - row0) * pitch + x0 + 1]
    for o in range(res.shape[0]):
        a, b, d, e = np.int32(r00[o]), np.int32(r01[o]), np.int32(r10[o]), np.int32(r11[o])
        top = max(max(a, b), max(d, e))
        bot = min(min(a, b), min(d, e))
        res[o] = transform_q(mult, bias, qm, o, pick(bot, top, take_min[o]))


@njit(inline="always", **JIT)
def _ints_window(cells, pitch, row0, y0, x0, pool, mult, bias, take_min, qm, lohi, res):
    """Any window at (y0, x0) (cells outside the input skipped), through the window's min/max."""
    lo = lohi[0]
    hi = lohi[1]
    window_min_max(cells, pitch, row0, y0, x0, pool.fh, pool.fw, pool.in_h, pool.in_w, lo, hi)
    for o in range(res.shape[0]):
        res[o] = transform_q(mult, bias, qm, o, pick(lo[o], hi[o], take_min[o]))


@njit(inline="always", **JIT)
def pool_ints_row(cells, pitch, row0, pool, py, mult, bias, take_min, qm, lohi, res_row):
    """res_row[px, o] = max over window (py, px) of T(q) = T(min q) or T(max q), for px < pool.ow.

    cells [*, C] integer rows, conv pixel (y, x) at row (y - row0)*pitch + x (see ``window_min_max``);
    ``OutTransform`` arrays mult/bias/take_min and ``QMap`` qm; lohi int32 [2, C] scratch. Windows of
    the paper's 2x2 pool inside the input take the one-pass ``_ints_2x2`` (its pixel range is found per
    row, so the pixel loops carry no branch).
    """
    y0 = py * pool.sh - pool.pad_top
    px_lo = px_hi = pool.ow  # [px_lo, px_hi): 2x2 windows inside the input
    if pool.fh == 2 and pool.fw == 2 and y0 >= 0 and y0 + 1 < pool.in_h:
        px_lo = min(pool.ow, (pool.pad_left + pool.sw - 1) // pool.sw)
        px_hi = max(px_lo, min(pool.ow, (pool.in_w - 2 + pool.pad_left) // pool.sw + 1))
    for px in range(px_lo):
        _ints_window(cells, pitch, row0, y0, px * pool.sw - pool.pad_left, pool, mult, bias, take_min, qm, lohi,
                     res_row[px])
    for px in range(px_lo, px_hi):
        _ints_2x2(cells, pitch, row0, y0, px * pool.sw - pool.pad_left, mult, bias, take_min, qm, res_row[px])
    for px in range(px_hi, pool.ow):
        _ints_window(cells, pitch, row0, y0, px * pool.sw - pool.pad_left, pool, mult, bias, take_min, qm, lohi,
                     res_row[px])


@njit(inline="always", **JIT)
def pool_pixel(x, n, oy, ox, pool, res, tmp):
    """Max over one pool window of x float32 [N,H,W,C] into res [C] (std::max from the lowest float).

    Per cell, b[ch] = (a[ch] < v) ? v : a[ch] with a, b alternating between res and the scratch tmp [C]:
    written back in place, LLVM turns the select into a masked store (``vmaskmovps``, slow on AMD: 4x
    the time of this on Zen 3).
    """
    h, w, c = x.shape[1], x.shape[2], x.shape[3]
    for ch in range(c):
        res[ch] = FLT_LOWEST
    flip = False  # the running max is in tmp
    for fy in range(pool.fh):
        iy = oy * pool.sh + fy - pool.pad_top
        if iy < 0 or iy >= h:
            continue
        for fx in range(pool.fw):
            ix = ox * pool.sw + fx - pool.pad_left
            if ix < 0 or ix >= w:
                continue
            src = x[n, iy, ix]
            a, b = (tmp, res) if flip else (res, tmp)
            for ch in range(c):
                v = src[ch]
                r = a[ch]
                b[ch] = v if r < v else r
            flip = not flip
    if flip:
        for ch in range(c):
            res[ch] = tmp[ch]


@pkernel
def quantize(x, dst, dst_top, dst_left):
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


@pkernel
def scale_shift(x, scale, shift, do_mul, do_add, out):
    """Per-channel batch norm as two float32 ops: y = ftz(ftz(x)*s) then y = ftz(y + b) (each optional)."""
    n_img, h, w, c = x.shape
    for t in prange(n_img * h):
        n = t // h
        y = t % h
        for xx in range(w):
            for ch in range(c):
                v = ftz(x[n, y, xx, ch])
                if do_mul:
                    v = ftz(v * scale[ch])
                if do_add:
                    v = ftz(v + shift[ch])
                out[n, y, xx, ch] = v


@pkernel
def max_pool(x, pool, ep):
    """Max-pool x float32 [N,H,W,C] (``Pool``) then the ``Epilogue`` (plain pool: no mul/add, store)."""
    n_img, c = x.shape[0], x.shape[3]
    scale, shift, out, dst, (do_mul, do_add, do_quant, dst_top, dst_left) = ep
    for t in prange(n_img * pool.oh):
        n = t // pool.oh
        oy = t % pool.oh
        mode = EpMode(do_mul, do_add, do_quant, dst_top, dst_left)  # (numba's parfors: no nested tuple args)
        res_row = np.empty((pool.ow, c), np.float32)
        tmp = np.empty(c, np.float32)
        for ox in range(pool.ow):
            pool_pixel(x, n, oy, ox, pool, res_row[ox], tmp)
        finish_row(res_row, pool.ow, scale, shift, out, dst, mode, n, oy)


@njit(inline="always", **JIT)
def _or_window(cs, n, ya, yb, xa, xb, inv, dst, oy, ox):
    """dst[n, oy, ox, w] = (OR of cs[n, y, x, w], ya <= y < yb, xa <= x < xb) ^ inv[w]."""
    for wd in range(cs.shape[3]):
        acc = np.int32(0)
        for y in range(ya, yb):
            for x in range(xa, xb):
                acc |= cs[n, y, x, wd]
        dst[n, oy, ox, wd] = acc ^ inv[wd]


@njit(inline="always", **JIT)
def _or_2x2(cs, n, y0, x0, inv, dst, oy, ox, wd):
    """dst[n, oy, ox, wd] = (OR of the 2x2 cells of cs[n] at (y0, x0), word wd) ^ inv[wd]."""
    dst[n, oy, ox, wd] = (cs[n, y0, x0, wd] | cs[n, y0, x0 + 1, wd] | cs[n, y0 + 1, x0, wd]
                          | cs[n, y0 + 1, x0 + 1, wd]) ^ inv[wd]


@njit(**JIT)
def _pool_signs_row(cs, n, py, pool, inv, dst, oy, dst_left):
    """Pooled row py of ``pool_signs`` into dst[n, oy, dst_left:]; the 2x2 windows inside the input
    (their pixel range found per row) take a loop of their own, the word loop unrolled for 3 words."""
    words = cs.shape[3]
    y0 = py * pool.sh - pool.pad_top
    ya, yb = max(y0, 0), min(y0 + pool.fh, pool.in_h)
    px_lo = pool.ow  # [px_lo, px_hi): 2x2 windows inside the input
    px_hi = pool.ow
    if pool.fh == 2 and pool.fw == 2 and yb - ya == 2:
        px_lo = min(pool.ow, (pool.pad_left + pool.sw - 1) // pool.sw)
        px_hi = max(px_lo, min(pool.ow, (pool.in_w - 2 + pool.pad_left) // pool.sw + 1))
    for px in range(px_lo):
        x0 = px * pool.sw - pool.pad_left
        _or_window(cs, n, ya, yb, max(x0, 0), min(x0 + pool.fw, pool.in_w), inv, dst, oy, px + dst_left)
    if words == 3:  # HB-DS's 96 channels (3x faster than a 3-trip word loop)
        for px in range(px_lo, px_hi):
            x0 = px * pool.sw - pool.pad_left
            _or_2x2(cs, n, ya, x0, inv, dst, oy, px + dst_left, 0)
            _or_2x2(cs, n, ya, x0, inv, dst, oy, px + dst_left, 1)
            _or_2x2(cs, n, ya, x0, inv, dst, oy, px + dst_left, 2)
    else:
        for px in range(px_lo, px_hi):
            x0 = px * pool.sw - pool.pad_left
            for wd in range(words):
                _or_2x2(cs, n, ya, x0, inv, dst, oy, px + dst_left, wd)
    for px in range(px_hi, pool.ow):
        x0 = px * pool.sw - pool.pad_left
        _or_window(cs, n, ya, yb, max(x0, 0), min(x0 + pool.fw, pool.in_w), inv, dst, oy, px + dst_left)


@pkernel
def pool_signs(cs, pool, inv, dst, dst_top, dst_left):
    """Max-pool -> [mul] -> [add] -> sign-pack through the first stage's pre-pool signs (``first_stage``).

    cs int32 [N, UH, UW, words] (packed c per conv pixel, covering every cell a window reads), ``Pool``,
    inv int32 [words]: dst[n, py + dst_top, px + dst_left, w] = (OR over window cells of cs[..., w]) ^ inv[w].
    """
    for t in prange(cs.shape[0] * pool.oh):
        _pool_signs_row(cs, t // pool.oh, t % pool.oh, pool, inv, dst, t % pool.oh + dst_top, dst_left)
