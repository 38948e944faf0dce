"""The ``Plan`` steps that start from a float tensor: the depthwise conv and its first-stage fusions, the float conv.

``FloatSteps`` is a part of ``runner.Plan`` (a mixin: it uses the plan's buffers, ``_chain``, ``_add``,
``_bconv_job`` and ``_bn_tail``); ``PlanTensor`` is the running tensor both build steps on. The fused
patterns are listed in ``runner.py``'s docstring.
"""

from __future__ import annotations

import numpy as np

from .kernels import variants
from .kernels.first_stage import sign_thresholds, tile_split
from .kernels.jit import bind as _bind
from .kernels.params import BConvGeom, Depthwise
from .ops import bconv_filter_t, bconv_output_transform, conv_weights_t, pad_amounts, plane_geometry, pool_params
from .packing import packed_words


class PlanTensor:
    """The running tensor: a float32 buffer or a bit-packed buffer with a zero border for padding."""

    def __init__(self, array, h, w, c, packed=False, top=0, left=0):
        self.array, self.h, self.w, self.c = array, h, w, c
        self.packed, self.top, self.left = packed, top, left
        self.signs_inv = None  # int32 [words] when array holds the first stage's pre-pool signs


class FloatSteps:
    """The depthwise and float conv steps of a ``runner.Plan`` (see the module docstring)."""

    def _depthwise(self, i: int, cur: PlanTensor):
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

    def _depthwise_bconv_ints(self, i: int, cur: PlanTensor, b, dw: Depthwise, pt: int, pl: int, oh: int, ow: int,
                              planes: np.ndarray):
        """Step for depthwise -> quantize -> 1x1 bconv storing its pre-pool signs (pooled by an OR next).

        The pool -> [mul] -> [add] -> quantize that follows (``_pools_to_bits``) is folded into per-channel
        popcount thresholds (``first_stage.sign_thresholds``); the pool step ORs the stored signs.
        """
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

        job = variants.FirstStageJob(src, pt, pl, dw, oh, filt2, thr, planes, signs)
        self._add([op, *self.ops[i + 1:i + 3]], None, "first_stage", job)
        out = PlanTensor(signs, oh, ow, filt.shape[1])
        out.signs_inv = inv  # pre-pool signs (see kernels/first_stage.py): the pool ORs and XORs inv
        return i + 3, out

    def _conv2d(self, i: int, cur: PlanTensor):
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

        job = variants.Conv2dJob(src, xpad, pt, pl, wts, wt, bias, (sh, sw), d)
        self._add([op], None, "conv2d", job)
        return i + 1, out
