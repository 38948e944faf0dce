"""Slow, obviously-correct numpy references for the engine ops (same stems as hbvpr.engine.ops).

Written for clarity, not speed: explicit loops over taps/channels, float32 throughout, each
float op rounded on its own (numpy never fuses a multiply and an add). Shapes are NHWC with batch.
"""

from __future__ import annotations

import sys

import numpy as np

FLT_MIN = np.float32(np.finfo(np.float32).tiny)


def _pads(size: int, k: int, s: int, padding: str) -> tuple[int, int, int]:
    """Return (out, pad_before, pad_after) by TFLite's rule."""
    if padding == "VALID":
        return (size - k + s) // s, 0, 0
    out = -(-size // s)
    total = max((out - 1) * s + k - size, 0)
    return out, total // 2, total - total // 2


def quantize(x: np.ndarray) -> np.ndarray:
    """Pack signs: float32 [..., C] -> int32 [..., ceil(C/32)], bit c%32 of word c//32 = x[c] <= -FLT_MIN."""
    x = np.asarray(x, np.float32)
    c = x.shape[-1]
    words = np.zeros(x.shape[:-1] + ((c + 31) // 32,), np.uint32)
    for ch in range(c):
        bit = (x[..., ch] <= -FLT_MIN).astype(np.uint32)
        words[..., ch // 32] |= bit << np.uint32(ch % 32)
    return words.view(np.int32)


def unpack(bits: np.ndarray, channels: int) -> np.ndarray:
    """Unpack int32 words to float32 ±1: bit 1 -> -1.0, bit 0 -> +1.0."""
    u = bits.view(np.uint32)
    out = np.empty(bits.shape[:-1] + (channels,), np.float32)
    for ch in range(channels):
        out[..., ch] = np.where((u[..., ch // 32] >> np.uint32(ch % 32)) & 1, -1.0, 1.0)
    return out


def depthwise_conv2d(x, weights, bias, stride, padding, depth_multiplier):
    """acc = bias; for ky: for kx: acc = f32(acc + f32(x*w)); x [N,H,W,C], w [KH,KW,C*M] -> [N,OH,OW,C*M]."""
    n, h, w, c = x.shape
    kh, kw, cm = weights.shape
    m = depth_multiplier
    oh, pt, pb = _pads(h, kh, stride[0], padding)
    ow, pl, pr = _pads(w, kw, stride[1], padding)
    xp = np.pad(x, ((0, 0), (pt, pb), (pl, pr), (0, 0)))
    xr = np.repeat(xp, m, axis=3)  # channel oc = c*M + m reads input channel c
    acc = np.broadcast_to(bias.astype(np.float32), (n, oh, ow, cm)).copy()
    for ky in range(kh):
        for kx in range(kw):
            patch = xr[:, ky:ky + (oh - 1) * stride[0] + 1:stride[0], kx:kx + (ow - 1) * stride[1] + 1:stride[1], :]
            acc = acc + patch * weights[ky, kx]
    return acc.astype(np.float32)


def conv2d(x, weights, bias, stride, padding):
    """acc = 0; for (ky, kx, ic): acc = f32(acc + f32(x*w)); y = acc + bias. w [O,KH,KW,I]."""
    n, h, w, c = x.shape
    o, kh, kw, ci = weights.shape
    oh, pt, pb = _pads(h, kh, stride[0], padding)
    ow, pl, pr = _pads(w, kw, stride[1], padding)
    xp = np.pad(x, ((0, 0), (pt, pb), (pl, pr), (0, 0)))
    acc = np.zeros((n, oh, ow, o), np.float32)
    for ky in range(kh):
        for kx in range(kw):
            patch = xp[:, ky:ky + (oh - 1) * stride[0] + 1:stride[0], kx:kx + (ow - 1) * stride[1] + 1:stride[1], :]
            for ic in range(ci):
                acc = acc + patch[..., ic:ic + 1] * weights[:, ky, kx, ic]
    return (acc + bias).astype(np.float32)


def bconv_popcount(x_bits, filter_bits, stride, padding):
    """popc[n,oy,ox,o] = sum over taps and words of popcount(x XOR w); SAME pads with zero words (+1)."""
    n, h, w, words = x_bits.shape
    o, kh, kw, _ = filter_bits.shape
    oh, pt, pb = _pads(h, kh, stride[0], padding)
    ow, pl, pr = _pads(w, kw, stride[1], padding)
    xp = np.pad(x_bits, ((0, 0), (pt, pb), (pl, pr), (0, 0)))
    popc = np.zeros((n, oh, ow, o), np.int64)
    for ky in range(kh):
        for kx in range(kw):
            patch = xp[:, ky:ky + (oh - 1) * stride[0] + 1:stride[0], kx:kx + (ow - 1) * stride[1] + 1:stride[1], :]
            for wd in range(words):
                xor = patch[..., wd:wd + 1].view(np.uint32) ^ filter_bits[:, ky, kx, wd].view(np.uint32)
                popc += np.bitwise_count(xor)
    return popc


_ACT = {"NONE": (-np.inf, np.inf), "RELU": (0, np.inf), "RELU6": (0, 6), "RELU_N1_TO_1": (-1, 1)}


def bconv2d(x_bits, filter_bits, post_multiplier, post_bias, channels_in, stride, padding, activation="NONE"):
    """LCE float output: x = clamp(2*popc, K-act_max, K-act_min); y = f32(f32(x)*f32(-m) + f32(b + K*m))."""
    kh, kw = filter_bits.shape[1:3]
    k = kh * kw * channels_in
    popc = bconv_popcount(x_bits, filter_bits, stride, padding)
    lo, hi = _ACT[activation]
    act_min, act_max = max(lo, -k), min(hi, k)
    xs = np.clip(2 * popc, k - act_max, k - act_min).astype(np.float32)
    mult = np.float32(-post_multiplier.astype(np.float64))
    bias = (post_bias.astype(np.float64) + k * post_multiplier.astype(np.float64)).astype(np.float32)
    return (xs * mult + bias).astype(np.float32)


def max_pool2d(x, filter, stride, padding):
    """Max over each window (std::max order from lowest float); SAME-padded cells are excluded."""
    n, h, w, c = x.shape
    oh, pt, _ = _pads(h, filter[0], stride[0], padding)
    ow, pl, _ = _pads(w, filter[1], stride[1], padding)
    out = np.full((n, oh, ow, c), np.finfo(np.float32).min, np.float32)
    for oy in range(oh):
        for ox in range(ow):
            for fy in range(filter[0]):
                for fx in range(filter[1]):
                    iy, ix = oy * stride[0] + fy - pt, ox * stride[1] + fx - pl
                    if 0 <= iy < h and 0 <= ix < w:
                        v = x[:, iy, ix, :]
                        out[:, oy, ox, :] = np.where(out[:, oy, ox, :] < v, v, out[:, oy, ox, :])
    return out


def _ftz(a):
    a = np.asarray(a, np.float32)
    return np.where(np.abs(a) < FLT_MIN, a * np.float32(0), a).astype(np.float32)


def mul(x, constant):
    """y = ftz(ftz(x) * ftz(c)), c [C] broadcast over the last axis."""
    return _ftz(_ftz(x) * _ftz(constant))


def add(x, constant):
    """y = ftz(ftz(x) + ftz(c)), c [C] broadcast over the last axis."""
    return _ftz(_ftz(x) + _ftz(constant))


def run_op(op, x):
    """Run one engine ``Op`` record naively on batch ``x`` (the engine's dispatch, these references)."""
    from hbvpr.engine.ops import run_op as dispatch

    return dispatch(op, x, impl=sys.modules[__name__])


def run_graph(graph, x):
    """Run an ``EngineGraph`` op by op; return the list of every op's output."""
    outs = []
    for op in graph.ops:
        x = run_op(op, x)
        outs.append(x)
    return outs


def sequence_similarity(S, length, mode="causal", contrast=None, velocities=(1.0,)):
    """Sequence scores [n_query, n_ref] by the formula of hbvpr.vpr.sequence, one score at a time (float64)."""
    import math

    S = np.asarray(S, np.float64)
    n_q, n_r = S.shape
    C = S.copy()
    if contrast is not None:
        h = contrast // 2
        for q in range(n_q):
            for r in range(n_r):
                win = [float(S[q, k]) for k in range(max(0, r - h), min(n_r - 1, r + h) + 1)]
                mu = 0.0
                for v in win:
                    mu += v
                mu /= len(win)
                ss = 0.0
                for v in win:
                    ss += (v - mu) * (v - mu)
                if len(win) < 2 or ss <= 1e-20 * len(win) * mu * mu:
                    C[q, r] = 0.0
                else:
                    C[q, r] = (float(S[q, r]) - mu) / math.sqrt(ss / (len(win) - 1))
    a = length - 1 if mode == "causal" else length // 2
    out = np.empty((n_q, n_r), np.float32)
    for q in range(n_q):
        for r in range(n_r):
            best = -math.inf
            for v in velocities:
                total, count = 0.0, 0
                for j in range(length):
                    qq = q - a + j
                    rr = r + math.floor(j * v + 1e-9) - math.floor(a * v + 1e-9)
                    if 0 <= qq < n_q and 0 <= rr < n_r:
                        total += C[qq, rr]
                        count += 1
                best = max(best, total / count)
            out[q, r] = best
    return out


def hamming(query_bits, ref_bits):
    """Return int64 [n_q, n_r]: Hamming distances of packed codes by unpacking every bit (slow reference)."""
    q = np.unpackbits(np.asarray(query_bits, np.uint8), axis=1).astype(np.int64)
    r = np.unpackbits(np.asarray(ref_bits, np.uint8), axis=1).astype(np.int64)
    return (q[:, None, :] != r[None, :, :]).sum(2)
