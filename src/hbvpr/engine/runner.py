"""Compile an ``EngineGraph`` into a fused execution plan for one batch size and run it.

A ``Plan`` preallocates every buffer once (activations, bit-packed buffers with their zero-word
padding border for the next binary conv, the phase-split input of the depthwise conv) and turns the
op list into a few fused steps. By default fusion never crosses a stage boundary (``"first"``/``"rest"``),
so per-step times add up to the per-stage times; with ``fuse_stages=True`` it may (HB-DS's 1x1
binary conv then runs inside the pool1 step, whose stage is reported as ``"first"``). Fused patterns
(all exact, see kernels.py):

- ``depthwise_conv2d -> quantize [-> bconv2d 1x1 stride 1]``  (the HB-DS first stage); when a
  ``max_pool2d [-> mul] [-> add] -> quantize`` follows, the first stage stores the bconv's small
  integers clamp(2*popc) and the pool step pools those and applies the bconv's float transform
  (exact: the transform is monotone per channel; 4x fewer bytes cross the stage boundary)
- ``bconv2d -> max_pool2d [-> mul] [-> add] [-> quantize]``  (only the pooled pixels are computed)
- ``max_pool2d [-> mul] [-> add] [-> quantize]``
- ``mul [-> add]``
Everything else runs as single ops.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from . import amx
from . import kernels as K
from ..ir.graph import EngineGraph
from .ops import bconv_filter_t, bconv_output_transform, conv_weights_t, ftz_array, pad_amounts, plane_geometry
from .packing import packed_words

_DUMMY_F = np.zeros(1, np.float32)
_DUMMY_BITS = np.zeros((1, 1, 1, 1), np.int32)
_DUMMY_F4 = np.zeros((1, 1, 1, 1), np.float32)


@dataclass
class Step:
    """One executed kernel call: ``name`` (op names joined by '+'), ``kind``, ``stage``, ``run()``.

    ``amx``: the step runs on AMX tiles (see ``engine/amx.py``).
    """

    name: str
    kind: str
    stage: str
    run: object
    amx: bool = False


class _Tensor:
    """The running tensor: a float32 buffer or a bit-packed buffer with a zero border for padding."""

    def __init__(self, array, h, w, c, packed=False, top=0, left=0):
        self.array, self.h, self.w, self.c = array, h, w, c
        self.packed, self.top, self.left = packed, top, left
        self.transform = None  # (mult', bias', use_min) when array holds a 1x1 bconv's clamp(2*popc) ints


class Plan:
    """Fused kernels with preallocated buffers for ``graph`` at batch size ``batch``.

    ``parallel=False`` runs the serial twins of the kernels (one thread, the caller's; nogil, so several
    plans can run at once on different Python threads). ``use_amx`` (default: when available) runs
    the stride-1 binary convs that feed a max-pool on AMX int8 tiles (``engine/amx.py``; same results).
    """

    def __init__(self, graph: EngineGraph, batch: int, fuse_stages: bool = False, parallel: bool = True,
                 use_amx: bool | None = None):
        self.graph = graph
        self.use_amx = amx.amx_available() if use_amx is None else (use_amx and amx.amx_available())
        self.batch = batch
        self.fuse_stages = fuse_stages
        self.parallel = parallel
        self.kernels = K.kernel_set(parallel)  # prange kernels, or their serial twins (no OpenMP region)
        self.ops = graph.ops
        self.shapes = graph.validate()
        h, w, c = graph.input_shape
        self._input = [np.zeros((batch, h, w, c), np.float32)]  # holder: run() puts the caller's array here
        self.steps: list[Step] = []
        cur = _Tensor(None, h, w, c)
        i = 0
        while i < len(self.ops):
            i, cur = self._compile(i, cur)
        self.output = cur.array if cur.array is not None else self._input[0]
        self.times_ms = [0.0] * len(self.steps)

    # ---- helpers --------------------------------------------------------------------------
    def _chain(self, i: int, kinds: tuple) -> list:
        """Return the ops following i (same stage) whose kinds match ``kinds`` in order (prefix)."""
        stage = self.ops[i].stage
        got = []
        for k, kind in enumerate(kinds):
            j = i + 1 + k
            if j >= len(self.ops) or self.ops[j].kind != kind or not self._same_stage(self.ops[j].stage, stage):
                break
            got.append(self.ops[j])
        return got

    def _same_stage(self, a: str, b: str) -> bool:
        return self.fuse_stages or a == b

    def _bits_buffer(self, after: int, h: int, w: int, c: int):
        """Allocate the packed buffer for the tensor produced by op ``after``: padded for its consumer."""
        pt = pb = pl = pr = 0
        nxt = self.ops[after + 1] if after + 1 < len(self.ops) else None
        if nxt is not None and nxt.kind == "bconv2d":
            kh, kw = nxt.arrays["filter_bits"].shape[1:3]
            _, _, pt, pb, pl, pr = pad_amounts(h, w, kh, kw, nxt.params["stride"], nxt.params["padding"])
        buf = np.zeros((self.batch, h + pt + pb, w + pl + pr, packed_words(c)), np.int32)
        return _Tensor(buf, h, w, c, packed=True, top=pt, left=pl)

    def _source(self, cur: _Tensor):
        """Return a zero-argument getter of the tensor's array (the graph input is bound at run time)."""
        if cur.array is None:
            holder = self._input
            return lambda: holder[0]
        arr = cur.array
        return lambda: arr

    def _float_buffer(self, h: int, w: int, c: int) -> _Tensor:
        return _Tensor(np.empty((self.batch, h, w, c), np.float32), h, w, c)

    def _add(self, ops: list, run, on_amx: bool = False) -> None:
        stage = "first" if any(o.stage == "first" for o in ops) else "rest"
        self.steps.append(Step("+".join(o.name for o in ops), "+".join(o.kind for o in ops), stage, run, on_amx))

    # ---- compilation ------------------------------------------------------------------------
    def _compile(self, i: int, cur: _Tensor):
        k = self.kernels
        op = self.ops[i]
        if op.kind == "depthwise_conv2d":
            return self._depthwise(i, cur)
        if op.kind == "conv2d":
            return self._conv2d(i, cur)
        if op.kind == "bconv2d":
            return self._bconv(i, cur)
        if op.kind == "max_pool2d":
            return self._pool(i, cur)
        if op.kind == "quantize":
            out = self._bits_buffer(i, cur.h, cur.w, cur.c)
            src, d = self._source(cur), out.array
            self._add([op], lambda: k._quantize(src(), d, out.top, out.left))
            return i + 1, out
        # mul / add (+ add)
        ops = [op] + (self._chain(i, ("add",)) if op.kind == "mul" else [])
        do_mul = op.kind == "mul"
        scale = op.arrays["constant"] if do_mul else _DUMMY_F
        shift = ops[-1].arrays["constant"] if ops[-1].kind == "add" else _DUMMY_F
        scale, shift = ftz_array(scale), ftz_array(shift)
        out = self._float_buffer(cur.h, cur.w, cur.c)
        src, d, do_add = self._source(cur), out.array, ops[-1].kind == "add"
        self._add(ops, lambda: k._scale_shift(src(), scale, shift, do_mul, do_add, d))
        return i + len(ops), out

    def _depthwise(self, i: int, cur: _Tensor):
        k = self.kernels
        op = self.ops[i]
        p = op.params
        wts = np.ascontiguousarray(op.arrays["weights"], np.float32)
        bias = np.ascontiguousarray(op.arrays["bias"], np.float32)
        kh, kw, cm = wts.shape
        sh, sw = p["stride"]
        mult = int(p["depth_multiplier"])
        oh, ow, pt, pb, pl, pr = pad_amounts(cur.h, cur.w, kh, kw, p["stride"], p["padding"])
        row_len, plane = plane_geometry(oh, cur.w + pl + pr, kh, kw, sh, sw)
        src = self._source(cur)
        tail = self._chain(i, ("quantize", "bconv2d"))
        if len(tail) == 2:
            b = tail[1]
            fb = b.arrays["filter_bits"]
            pooled = self.fuse_stages and self._chain(i + 2, ("max_pool2d",))
            if fb.shape[1:3] != (1, 1) or list(b.params["stride"]) != [1, 1] or pooled:
                tail = tail[:1]  # (with fuse_stages, a pooled 1x1 bconv fuses with its pool instead)
        if len(tail) == 2 and self._pools_to_bits(i + 3):
            return self._depthwise_bconv_ints(i, cur, tail[1], pt, pl, oh, ow, row_len)
        planes = np.zeros((self.batch, cur.c, sh, sw, plane), np.float32)  # border cells stay 0

        def split():
            k._phase_planes(src(), pt, pl, sh, sw, row_len, planes)
        if len(tail) == 2:  # depthwise -> quantize (packed buffer) -> 1x1 bconv, one step
            b = tail[1]
            fb = b.arrays["filter_bits"]
            filt = bconv_filter_t(fb)
            m2, b2, lo, hi = bconv_output_transform(b.arrays["post_multiplier"], b.arrays["post_bias"],
                                                    b.params["channels_in"], b.params["activation"])
            bits = np.zeros((self.batch, oh, ow, packed_words(cm)), np.int32)
            out = self._float_buffer(oh, ow, fb.shape[0])
            d = out.array

            def run():
                split()
                k._depthwise_quantize(planes, wts, bias, sh, sw, mult, row_len, oh, ow, bits, 0, 0)
                k._bconv(bits, 1, 1, filt, 1, 1, m2, b2, lo, hi, d)
            self._add([op, *tail], run)
            return i + 3, out
        if len(tail) == 1:
            out = self._bits_buffer(i + 1, oh, ow, cm)
            d = out.array

            def run():
                split()
                k._depthwise_quantize(planes, wts, bias, sh, sw, mult, row_len, oh, ow, d, out.top, out.left)
            self._add([op, tail[0]], run)
            return i + 2, out
        out = self._float_buffer(oh, ow, cm)
        d = out.array

        def run():
            split()
            k._depthwise(planes, wts, bias, sh, sw, mult, row_len, d)
        self._add([op], run)
        return i + 1, out

    def _pools_to_bits(self, j: int) -> bool:
        """True if op j is a max-pool whose [mul] [add] tail ends in a quantize (the pooled-ints pattern)."""
        if j >= len(self.ops) or self.ops[j].kind != "max_pool2d":
            return False
        return self._bn_tail(j)[5]

    def _depthwise_bconv_ints(self, i: int, cur: _Tensor, b, pt: int, pl: int, oh: int, ow: int, row_len: int):
        """Step for depthwise -> quantize -> 1x1 bconv storing clamp(2*popc) (pooled and transformed next)."""
        k = self.kernels
        op = self.ops[i]
        p = op.params
        wts = np.ascontiguousarray(op.arrays["weights"], np.float32)
        bias = np.ascontiguousarray(op.arrays["bias"], np.float32)
        sh, sw = p["stride"]
        mult = int(p["depth_multiplier"])
        fb = b.arrays["filter_bits"]
        filt = bconv_filter_t(fb)
        m2, b2, lo, hi = bconv_output_transform(b.arrays["post_multiplier"], b.arrays["post_bias"],
                                                b.params["channels_in"], b.params["activation"])
        dtype = np.uint8 if hi <= 255 else np.int16 if hi <= 32767 else np.int32
        ints = np.zeros((self.batch, oh, ow, fb.shape[0]), dtype)

        src = self._source(cur)

        def run():
            k._depthwise_bconv1x1(src(), pt, pl, wts, bias, sh, sw, mult, row_len, oh, ow, filt, lo, hi, ints)
        self._add([op, *self.ops[i + 1:i + 3]], run)
        out = _Tensor(ints, oh, ow, fb.shape[0])
        out.transform = (m2, b2, m2 < 0)  # y = T(x) of the ints, monotone per channel (see kernels.py)
        return i + 3, out

    def _conv2d(self, i: int, cur: _Tensor):
        k = self.kernels
        op = self.ops[i]
        wts = op.arrays["weights"]
        o, kh, kw, _ = wts.shape
        oh, ow, pt, pb, pl, pr = pad_amounts(cur.h, cur.w, kh, kw, op.params["stride"], op.params["padding"])
        wt = conv_weights_t(wts)
        bias = np.ascontiguousarray(op.arrays["bias"], np.float32)
        sh, sw = op.params["stride"]
        src = self._source(cur)
        padded = (pt, pb, pl, pr) != (0, 0, 0, 0)
        xpad = np.zeros((self.batch, cur.h + pt + pb, cur.w + pl + pr, cur.c), np.float32) if padded else None
        out = self._float_buffer(oh, ow, o)
        d = out.array

        def run():
            if padded:
                k._pad_nhwc(src(), pt, pl, xpad)
                k._conv2d(xpad, wt, bias, sh, sw, d)
            else:
                k._conv2d(src(), wt, bias, sh, sw, d)
        self._add([op], run)
        return i + 1, out

    def _bn_tail(self, i: int):
        """Return (ops, scale, shift, do_mul, do_add, quantize?) for [mul] [add] [quantize] after op i."""
        ops = []
        j = i
        scale, shift = _DUMMY_F, _DUMMY_F
        do_mul = do_add = do_quant = False
        for kind in ("mul", "add", "quantize"):
            nxt = self.ops[j + 1] if j + 1 < len(self.ops) else None
            if nxt is None or nxt.kind != kind or not self._same_stage(nxt.stage, self.ops[i].stage):
                continue
            ops.append(nxt)
            j += 1
            if kind == "mul":
                do_mul, scale = True, ftz_array(nxt.arrays["constant"])
            elif kind == "add":
                do_add, shift = True, ftz_array(nxt.arrays["constant"])
            else:
                do_quant = True
        return ops, scale, shift, do_mul, do_add, do_quant

    def _bconv(self, i: int, cur: _Tensor):
        k = self.kernels
        op = self.ops[i]
        p = op.params
        fb = op.arrays["filter_bits"]
        o, kh, kw, _ = fb.shape
        oh, ow, pt, _, pl, _ = pad_amounts(cur.h, cur.w, kh, kw, p["stride"], p["padding"])
        if not (cur.packed and cur.top == pt and cur.left == pl):  # pragma: no cover - plan invariant
            raise AssertionError("bconv input buffer is not padded for it")
        filt = bconv_filter_t(fb)
        m2, b2, lo, hi = bconv_output_transform(op.arrays["post_multiplier"], op.arrays["post_bias"],
                                                kh * kw * p["channels_in"], p["activation"])
        sh, sw = p["stride"]
        x = cur.array  # packed tensors are always plan buffers, never the graph input
        pool = self._chain(i, ("max_pool2d",))
        if not pool:
            out = self._float_buffer(oh, ow, o)
            d = out.array
            self._add([op], lambda: k._bconv(x, kh, kw, filt, sh, sw, m2, b2, lo, hi, d))
            return i + 1, out
        pop = pool[0]
        fh, fw = pop.params["filter"]
        ph, pw = pop.params["stride"]
        qh, qw, qt, _, ql, _ = pad_amounts(oh, ow, fh, fw, pop.params["stride"], pop.params["padding"])
        tail, scale, shift, do_mul, do_add, do_quant = self._bn_tail(i + 1)
        if do_quant:
            out = self._bits_buffer(i + 1 + len(tail), qh, qw, o)
            dst, fout = out.array, _DUMMY_F4
        else:
            out = self._float_buffer(qh, qw, o)
            dst, fout = _DUMMY_BITS, out.array
        top, left = out.top, out.left
        if self.use_amx and amx.amx_supports(fb, p["channels_in"], p["stride"]):
            c_in = p["channels_in"]
            tiles = amx.amx_filter(fb, c_in)
            b_tiles = amx.aligned_zeros(tiles.shape, np.int8)  # tile loads want 64-byte-aligned rows
            b_tiles[...] = tiles
            _, hp, wp, _ = x.shape
            length = -(-amx.unpacked_length(hp, wp, c_in, kh, kw, oh, fh, ph, qt, qh) // 64) * 64
            x_i8 = amx.aligned_zeros((self.batch, 2 if amx.parity_split(c_in) else 1, length), np.int8)
            cfg = amx.TILE_CONFIG

            def run_amx():
                k._unpack_pm1(x, c_in, amx.BYTE_TABLE, x_i8)
                k._amx_bconv_pool(x_i8, wp, c_in, kh, kw, b_tiles, m2, b2, lo, hi, oh, ow, fh, fw, ph, pw, qt, ql,
                                  qh, qw, scale, shift, do_mul, do_add, do_quant, cfg, fout, dst, top, left)
            self._add([op, pop, *tail], run_amx, on_amx=True)
            return i + 2 + len(tail), out

        def run():
            k._bconv_pool(x, kh, kw, filt, sh, sw, m2, b2, lo, hi, oh, ow, fh, fw, ph, pw, qt, ql, qh, qw,
                          scale, shift, do_mul, do_add, do_quant, fout, dst, top, left)
        self._add([op, pop, *tail], run)
        return i + 2 + len(tail), out

    def _pool(self, i: int, cur: _Tensor):
        k = self.kernels
        op = self.ops[i]
        fh, fw = op.params["filter"]
        sh, sw = op.params["stride"]
        oh, ow, pt, _, pl, _ = pad_amounts(cur.h, cur.w, fh, fw, op.params["stride"], op.params["padding"])
        tail, scale, shift, do_mul, do_add, do_quant = self._bn_tail(i)
        src = self._source(cur)
        if cur.transform is not None:  # pooled ints of a fused 1x1 bconv (do_quant: see _pools_to_bits)
            m2, b2, use_min = cur.transform
            out = self._bits_buffer(i + len(tail), oh, ow, cur.c)
            x, d = cur.array, out.array

            def run_ints():
                k._xpool_bn_quantize(x, fh, fw, sh, sw, pt, pl, oh, ow, m2, b2, use_min, scale, shift,
                                     do_mul, do_add, d, out.top, out.left)
            self._add([op, *tail], run_ints)
            return i + 1 + len(tail), out
        if do_quant:
            out = self._bits_buffer(i + len(tail), oh, ow, cur.c)
            d = out.array

            def run():
                k._pool_bn_quantize(src(), fh, fw, sh, sw, pt, pl, oh, ow, scale, shift, do_mul, do_add,
                                    d, out.top, out.left)
            self._add([op, *tail], run)
            return i + 1 + len(tail), out
        out = self._float_buffer(oh, ow, cur.c)
        d = out.array
        self._add([op], lambda: k._max_pool(src(), fh, fw, sh, sw, pt, pl, d))
        return i + 1, out

    # ---- execution --------------------------------------------------------------------------
    def run(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Run the plan on x float32 [batch, H, W, C]; return a fresh copy of the output (or fill ``out``)."""
        if x.shape != self._input[0].shape or x.dtype != np.float32 or not x.flags.c_contiguous:
            raise ValueError("plan input must be C-contiguous float32 of the planned shape")
        self._input[0] = x
        clock = time.perf_counter
        times = self.times_ms
        t0 = clock()
        for k, step in enumerate(self.steps):
            step.run()
            t1 = clock()
            times[k] = (t1 - t0) * 1e3
            t0 = t1
        if out is None:
            return self.output.copy()
        out[...] = self.output
        return out
