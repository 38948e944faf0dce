"""Compile an ``EngineGraph`` into a fused execution plan for one batch size and run it.

A ``Plan`` preallocates every buffer once (activations, bit-packed buffers with their zero-word
padding border for the next binary conv, the phase-split input of the depthwise conv) and turns the
op list into a few fused steps. By default fusion never crosses a stage boundary (``"first"``/``"rest"``),
so per-step times add up to the per-stage times; with ``fuse_stages=True`` it may (HB-DS's 1x1
binary conv then runs inside the pool1 step, whose stage is reported as ``"first"``). Fused patterns
(all exact, see ``engine/kernels/``):

- ``depthwise_conv2d -> quantize [-> bconv2d 1x1 stride 1]``  (the HB-DS first stage); when a
  ``max_pool2d [-> mul] [-> add] -> quantize`` follows, the first stage stores one sign bit per
  channel, a popcount threshold that folds the bconv's transform, the batch norm and the sign, and the
  pool step ORs those bits per window (exact: the chain is monotone per channel; ``first_stage``)
- ``bconv2d -> max_pool2d [-> mul] [-> add] [-> quantize]``  (only the pooled pixels are computed)
- ``max_pool2d [-> mul] [-> add] [-> quantize]``
- ``mul [-> add]``
Everything else runs as single ops.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from . import kernels as K
from ..ir.graph import EngineGraph
from .kernels import amx, variants
from .kernels.conv2d import products_exact
from .kernels.first_stage import sign_thresholds, tile_split
from .kernels.jit import bind as _bind, bind_src as _bind_src
from .kernels.params import BConvGeom, Depthwise, epilogue
from .kernels.variants import BConvJob
from .ops import (bconv_filter_t, bconv_output_transform, conv_weights_t, ftz_array, pad_amounts, plane_geometry,
                  pool_params)
from .packing import packed_words

_DUMMY_F = np.zeros(1, np.float32)


@dataclass
class Step:
    """One executed kernel call: ``name`` (op names joined by '+'), ``kind``, ``stage``, ``run()``.

    ``variant``: the kernel variant that runs it (``kernels/variants.py``), e.g. ``"avx2-nibble"``;
    ``amx``: the step runs on AMX tiles (see ``engine/kernels/amx/``).
    """

    name: str
    kind: str
    stage: str
    run: object
    variant: str = "generic"

    @property
    def amx(self) -> bool:
        return self.variant == "amx"


class _Tensor:
    """The running tensor: a float32 buffer or a bit-packed buffer with a zero border for padding."""

    def __init__(self, array, h, w, c, packed=False, top=0, left=0):
        self.array, self.h, self.w, self.c = array, h, w, c
        self.packed, self.top, self.left = packed, top, left
        self.signs_inv = None  # int32 [words] when array holds the first stage's pre-pool signs


class Plan:
    """Fused kernels with preallocated buffers for ``graph`` at batch size ``batch``.

    ``parallel=False`` runs the serial twins of the kernels (one thread, the caller's; nogil, so several
    plans can run at once on different Python threads). ``use_amx`` (default: when available) runs
    the stride-1 binary convs that feed a max-pool on AMX int8 tiles (``engine/kernels/amx/``; same results).
    ``kernels``: {op: variant name} forced choices (``variants.parse_forced``); other steps get the best
    variant their op has on this build.
    """

    def __init__(self, graph: EngineGraph, batch: int, fuse_stages: bool = False, parallel: bool = True,
                 use_amx: bool | None = None, kernels: dict | None = None):
        self.graph = graph
        self.use_amx = amx.amx_available() if use_amx is None else (use_amx and amx.amx_available())
        self.forced = dict(kernels or {})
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
        self._runs = tuple(step.run for step in self.steps)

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

    def _add(self, ops: list, run, op: str = "elementwise", job=None) -> None:
        """Append the step of ``ops`` (run: its call, or None: the ``op`` variant's build(job))."""
        name = "+".join(o.name for o in ops)
        variant = variants.choose(op, job, self.forced, name)
        if run is None:
            run = variant.build(self.kernels, job)
        stage = "first" if any(o.stage == "first" for o in ops) else "rest"
        self.steps.append(Step(name, "+".join(o.kind for o in ops), stage, run, variant.name))

    def _bconv_job(self, b, x, geom, pool=None, ep=None, out=None) -> BConvJob:
        """Return the ``BConvJob`` of bconv2d op b on packed input x (pooled by pool/ep, or into out)."""
        fb = b.arrays["filter_bits"]
        kh, kw = fb.shape[1:3]
        c_in = b.params["channels_in"]
        transform = bconv_output_transform(b.arrays["post_multiplier"], b.arrays["post_bias"], kh * kw * c_in,
                                           b.params["activation"])
        return BConvJob(x, fb, bconv_filter_t(fb), c_in, geom, transform, pool, ep, out, self.use_amx)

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
            self._add([op], lambda: k.quantize(src(), d, out.top, out.left))
            return i + 1, out
        # mul / add (+ add)
        ops = [op] + (self._chain(i, ("add",)) if op.kind == "mul" else [])
        do_mul = op.kind == "mul"
        scale = op.arrays["constant"] if do_mul else _DUMMY_F
        shift = ops[-1].arrays["constant"] if ops[-1].kind == "add" else _DUMMY_F
        scale, shift = ftz_array(scale), ftz_array(shift)
        out = self._float_buffer(cur.h, cur.w, cur.c)
        src, d, do_add = self._source(cur), out.array, ops[-1].kind == "add"
        self._add(ops, lambda: k.scale_shift(src(), scale, shift, do_mul, do_add, d))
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
        dw = Depthwise(wts, bias, sh, sw, mult, row_len)
        tail = self._chain(i, ("quantize", "bconv2d"))
        if len(tail) == 2:
            b = tail[1]
            fb = b.arrays["filter_bits"]
            pooled = self.fuse_stages and self._chain(i + 2, ("max_pool2d",))
            if fb.shape[1:3] != (1, 1) or list(b.params["stride"]) != [1, 1] or pooled:
                tail = tail[:1]  # (with fuse_stages, a pooled 1x1 bconv fuses with its pool instead)
        planes = np.zeros((self.batch, cur.c, sh, sw, plane), np.float32)  # border cells stay 0
        if len(tail) == 2 and self._pools_to_bits(i + 3):
            return self._depthwise_bconv_ints(i, cur, tail[1], dw, pt, pl, oh, ow, planes)

        def split():
            k.phase_planes(src(), pt, pl, sh, sw, row_len, planes)
        if len(tail) == 2:  # depthwise -> quantize (packed buffer) -> 1x1 bconv, one step
            b = tail[1]
            bits = np.zeros((self.batch, oh, ow, packed_words(cm)), np.int32)
            out = self._float_buffer(oh, ow, b.arrays["filter_bits"].shape[0])
            job = self._bconv_job(b, bits, BConvGeom(1, 1, 1, 1), out=out.array)
            conv = variants.choose("bconv2d", job, self.forced, b.name).build(k, job)
            quant = _bind(k.depthwise_quantize, planes, dw, oh, ow, bits, 0, 0)

            def run():
                split()
                quant()
                conv()
            self._add([op, *tail], run, "depthwise")
            return i + 3, out
        if len(tail) == 1:
            out = self._bits_buffer(i + 1, oh, ow, cm)
            d = out.array

            quant = _bind(k.depthwise_quantize, planes, dw, oh, ow, d, out.top, out.left)

            def run():
                split()
                quant()
            self._add([op, tail[0]], run, "depthwise")
            return i + 2, out
        out = self._float_buffer(oh, ow, cm)
        d = out.array

        conv = _bind(k.depthwise, planes, dw, d)

        def run():
            split()
            conv()
        self._add([op], run, "depthwise")
        return i + 1, out

    def _pools_to_bits(self, j: int) -> bool:
        """True if op j is a max-pool whose [mul] [add] tail ends in a quantize (the pooled-ints pattern)."""
        if j >= len(self.ops) or self.ops[j].kind != "max_pool2d":
            return False
        return self._bn_tail(j)[3]

    def _depthwise_bconv_ints(self, i: int, cur: _Tensor, b, dw: Depthwise, pt: int, pl: int, oh: int, ow: int,
                              planes: np.ndarray):
        """Step for depthwise -> quantize -> 1x1 bconv storing its pre-pool signs (pooled by an OR next).

        The pool -> [mul] -> [add] -> quantize that follows (``_pools_to_bits``) is folded into per-channel
        popcount thresholds (``first_stage.sign_thresholds``); the pool step ORs the stored signs.
        """
        k = self.kernels
        op = self.ops[i]
        filt = bconv_filter_t(b.arrays["filter_bits"])
        m2, b2, lo, hi = bconv_output_transform(b.arrays["post_multiplier"], b.arrays["post_bias"],
                                                b.params["channels_in"], b.params["activation"])
        pop = self.ops[i + 3]
        pp = pool_params(oh, ow, pop.params["filter"], pop.params["stride"], pop.params["padding"])
        _, scale, shift, _ = self._bn_tail(i + 3)
        filt2, thr, inv = sign_thresholds(filt, dw.weights.shape[2], m2, b2, lo, hi, scale, shift)
        uh = min(oh, (pp.oh - 1) * pp.sh - pp.pad_top + pp.fh)  # the conv rows/columns the pool reads
        uw = min(ow, (pp.ow - 1) * pp.sw - pp.pad_left + pp.fw)
        signs = np.zeros((self.batch, uh, uw, inv.shape[0]), np.int32)
        kh, kw, _ = dw.weights.shape
        n_tiles, tile_len = tile_split(min(oh, uh) * dw.row_len)
        need = n_tiles * tile_len + (kh - 1) // dw.stride_h * dw.row_len + (kw - 1) // dw.stride_w
        if planes.shape[4] < need:  # the kernel's tiles may end past plane_geometry's DW_TILE multiple
            planes = np.zeros((*planes.shape[:4], need), np.float32)
        src = self._source(cur)

        self._add([op, *self.ops[i + 1:i + 3]],
                  _bind_src(k.depthwise_bconv1x1, src, pt, pl, dw, oh, filt2, thr, planes, signs), "first_stage")
        out = _Tensor(signs, oh, ow, filt.shape[1])
        out.signs_inv = inv  # pre-pool signs (see kernels/first_stage.py): the pool ORs and XORs inv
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

        fused = products_exact(wts)  # one FMA per tap: the same bits for these weights (kernels/conv2d.py)
        conv = k.conv2d

        def run():
            if padded:
                k.pad_nhwc(src(), pt, pl, xpad)
                conv(xpad, wt, bias, sh, sw, fused, d)
            else:
                conv(src(), wt, bias, sh, sw, fused, d)
        self._add([op], run, "conv2d")
        return i + 1, out

    def _bn_tail(self, i: int):
        """Return (ops, scale, shift, quantize?) for [mul] [add] [quantize] after op i (scale/shift None if absent)."""
        ops = []
        j = i
        scale = shift = None
        do_quant = False
        for kind in ("mul", "add", "quantize"):
            nxt = self.ops[j + 1] if j + 1 < len(self.ops) else None
            if nxt is None or nxt.kind != kind or not self._same_stage(nxt.stage, self.ops[i].stage):
                continue
            ops.append(nxt)
            j += 1
            if kind == "mul":
                scale = ftz_array(nxt.arrays["constant"])
            elif kind == "add":
                shift = ftz_array(nxt.arrays["constant"])
            else:
                do_quant = True
        return ops, scale, shift, do_quant

    def _pool_output(self, last: int, h: int, w: int, c: int, scale, shift, do_quant: bool):
        """Return (tensor, ``Epilogue``) for a pooled h x w x c result whose fused tail ends at op ``last``."""
        if do_quant:
            out = self._bits_buffer(last, h, w, c)
            return out, epilogue(scale, shift, dst=out.array, dst_top=out.top, dst_left=out.left)
        out = self._float_buffer(h, w, c)
        return out, epilogue(scale, shift, out=out.array)

    def _bconv(self, i: int, cur: _Tensor):
        op = self.ops[i]
        p = op.params
        o, kh, kw, _ = op.arrays["filter_bits"].shape
        oh, ow, pt, _, pl, _ = pad_amounts(cur.h, cur.w, kh, kw, p["stride"], p["padding"])
        if not (cur.packed and cur.top == pt and cur.left == pl):  # pragma: no cover - plan invariant
            raise AssertionError("bconv input buffer is not padded for it")
        geom = BConvGeom(kh, kw, *p["stride"])
        x = cur.array  # packed tensors are always plan buffers, never the graph input
        pool = self._chain(i, ("max_pool2d",))
        if not pool:
            out = self._float_buffer(oh, ow, o)
            self._add([op], None, "bconv2d", self._bconv_job(op, x, geom, out=out.array))
            return i + 1, out
        pop = pool[0]
        pp = pool_params(oh, ow, pop.params["filter"], pop.params["stride"], pop.params["padding"])
        tail, scale, shift, do_quant = self._bn_tail(i + 1)
        out, ep = self._pool_output(i + 1 + len(tail), pp.oh, pp.ow, o, scale, shift, do_quant)
        self._add([op, pop, *tail], None, "bconv2d", self._bconv_job(op, x, geom, pp, ep))
        return i + 2 + len(tail), out

    def _pool(self, i: int, cur: _Tensor):
        k = self.kernels
        op = self.ops[i]
        pp = pool_params(cur.h, cur.w, op.params["filter"], op.params["stride"], op.params["padding"])
        tail, scale, shift, do_quant = self._bn_tail(i)
        src = self._source(cur)
        if cur.signs_inv is not None:  # pre-pool signs of the first stage (bn folded in: see _pools_to_bits)
            out = self._bits_buffer(i + len(tail), pp.oh, pp.ow, cur.c)
            self._add([op, *tail], _bind(k.pool_signs, cur.array, pp, cur.signs_inv, out.array, out.top, out.left),
                      "pool")
            return i + 1 + len(tail), out
        if do_quant:
            out, ep = self._pool_output(i + len(tail), pp.oh, pp.ow, cur.c, scale, shift, True)
            self._add([op, *tail], _bind_src(k.max_pool, src, pp, ep), "pool")
            return i + 1 + len(tail), out
        out, ep = self._pool_output(i, pp.oh, pp.ow, cur.c, None, None, False)
        self._add([op], _bind_src(k.max_pool, src, pp, ep), "pool")
        return i + 1, out

    # ---- execution --------------------------------------------------------------------------
    def run(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Run the plan on x float32 [batch, H, W, C]; return a fresh copy of the output (or fill ``out``)."""
        if x.shape != self._input[0].shape or x.dtype != np.float32 or not x.flags.c_contiguous:
            raise ValueError("plan input must be C-contiguous float32 of the planned shape")
        if out is None:
            out = np.empty(self.output.shape, np.float32)
        return self.run_unchecked(x, out)

    def run_unchecked(self, x: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``run`` into ``out`` for an x the caller has checked (C-contiguous float32 of the planned shape)."""
        self._input[0] = x
        clock = time.perf_counter
        times = self.times_ms
        k = 0
        t0 = clock()
        for run in self._runs:
            run()
            t1 = clock()
            times[k] = (t1 - t0) * 1e3
            t0 = t1
            k += 1
        out[...] = self.output
        return out
