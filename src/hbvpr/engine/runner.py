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
Everything else runs as single ops. Each step's kernel is the variant ``kernels/variants.py`` picks for
its op on this build (or the one forced by ``kernels=`` / ``HBVPR_KERNELS``); the binary convs are
built by their variant from a ``BConvJob``. The depthwise and float conv steps are in ``plan_steps.py``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from . import kernels as K
from ..ir.graph import EngineGraph
from .kernels import amx, variants
from .kernels.jit import bind as _bind, bind_src as _bind_src
from .kernels.params import BConvGeom, epilogue
from .kernels.variants import BConvJob
from .ops import bconv_filter_t, bconv_output_transform, ftz_array, pad_amounts, pool_params
from .packing import packed_words
from .plan_steps import FloatSteps, PlanTensor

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


class Plan(FloatSteps):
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
        cur = PlanTensor(None, h, w, c)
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
        return PlanTensor(buf, h, w, c, packed=True, top=pt, left=pl)

    def _source(self, cur: PlanTensor):
        """Return a zero-argument getter of the tensor's array (the graph input is bound at run time)."""
        if cur.array is None:
            holder = self._input
            return lambda: holder[0]
        arr = cur.array
        return lambda: arr

    def _float_buffer(self, h: int, w: int, c: int) -> PlanTensor:
        return PlanTensor(np.empty((self.batch, h, w, c), np.float32), h, w, c)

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
    def _compile(self, i: int, cur: PlanTensor):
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

    def _bconv(self, i: int, cur: PlanTensor):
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

    def _pool(self, i: int, cur: PlanTensor):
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
