"""`giga-tof validate`: every engine kernel against its torch (or numpy) counterpart on the
same seeded inputs, then every architecture end to end, as a table of rows.

The kernel checks are one table, `KERNEL_CHECKS`: a `KernelCheck` per row, naming the
kernel(s) it launches, with its inputs (built for an input size: the network runs each
kernel at the padded size or one of the three lower levels), the engine's numpy form and
the reference's. `compare` is the one comparison (also what the tests assert with); the
tests of ops, giga_ops and tof_ops parametrize over this same table. A list of input sizes
that holds a non-multiple of 8 and the smallest legal input (1 x 1, padded to 8 x 8, H/8
= 1 x 1) covers both. End to end: each architecture with random (seeded) weights, then
each shipped or given model file; the GIGA forms over a 3-frame stream (the engine's
cached reference state against the reference's recomputation).

Every kernel a frame launches (giga_tof_cl.network for every architecture, the CPU and
GPU GLR paths of ops.glr_fused_pays, and Engine.denoise's ToF kernels) has a row whose check
names it, with the engine's inputs as it gives them (guide and up8 inputs as x-resampled
rows read through y tables) and at full resolution; tests/test_validate.py compares the
names against Runtime.trace of real frames, so the table cannot drift from the engine.

Adding a row: append a KernelCheck to the section's list, e.g.

    TOF_CHECKS.append(KernelCheck(
        "to_network (sqrt)",
        inputs=lambda rng, size: (300 * normal(rng, 3, 2, size.h, size.w),),
        engine=lambda rt, iq: tof_ops.to_network(rt, iq, 0.002, "sqrt"),
        reference=lambda iq: tof.to_network(iq, 0.002, "sqrt")))

Tolerances (float32): per kernel max|ours - ref| <= 1e-5 max|ref|; end to end <= 1e-4.
"""
from __future__ import annotations

import zlib
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from giga_tof_train import graph
from giga_tof_train import models as ref

from giga_tof_cl import depth as depth_stage
from giga_tof_cl import giga_ops, layers, ops, tof, tof_ops
from giga_tof_cl.modelfile import (
    ARCHITECTURES,
    REGION_MOTION,
    default_metadata,
    save_model,
    shipped_models,
)
from giga_tof_cl.network import conv_label
from giga_tof_cl.padding import padded_size

KERNEL_TOLERANCE = 1e-5
END_TO_END_TOLERANCE = 1e-4
DEFAULT_SIZES = ((1, 1), (17, 30), (24, 40), (240, 320))    # input (h, w)
STREAM_FRAMES = 3
GLR_ITERATIONS, MU_ANCHOR = 5, 0.1           # the release constants (modelfile defaults)
INNER_ITERATIONS, LAMBDA_MAX = 3, 10.0
PAPER_LAM = np.array([[0.3, -0.7]], np.float32)   # one later stage's learned lam (I, Q)
SCALE = 0.002                                # network-space scale of the ToF rows


# ----------------------------------------------------------------------------- rows
@dataclass
class Row:
    check: str
    shape: str
    max_abs_err: float
    rel_err: float
    tolerance: float
    passed: bool

    def as_dict(self):
        return asdict(self)


def compare(check: str, shape, ours, want, tolerance: float = KERNEL_TOLERANCE,
            period: float | None = None, scale: float | None = None) -> Row:
    """One row: max|ours - want| relative to max|want| (to the period for values on a
    circle, phase or wrapped depth: 2 pi - tiny and tiny are neighbours; to `scale` where
    given: a residual whose reference may be all but 0). Fails on a shape mismatch or a
    non-finite value."""
    ours, want = np.asarray(ours, np.float64), np.asarray(want, np.float64)
    if ours.shape != want.shape:
        return Row(check, _shape(shape), float("inf"), float("inf"), tolerance, False)
    diff = np.abs(ours - want)
    if period is not None:
        diff = np.minimum(diff % period, period - diff % period)
    err = float(diff.max()) if ours.size else 0.0
    if scale is None:
        scale = period if period is not None else (float(np.abs(want).max()) if want.size else 0.0)
    rel = err / scale if scale > 0 else (0.0 if err == 0 else float("inf"))
    passed = bool(np.all(np.isfinite(ours)) and rel <= tolerance)
    return Row(check, _shape(shape), err, rel, tolerance, passed)


def _shape(shape) -> str:
    return "x".join(str(int(s)) for s in shape) if not isinstance(shape, str) else shape


@dataclass(frozen=True)
class Size:
    """An input size h x w and the sizes the network runs its kernels at."""
    h: int
    w: int

    @property
    def H(self) -> int:                 # the padded size, as docs/MODEL.md writes it
        return padded_size(self.h)

    @property
    def W(self) -> int:
        return padded_size(self.w)

    def level(self, s: int) -> tuple[int, int]:
        """(H >> s, W >> s): full resolution, H/2, H/4, H/8 for s = 0..3."""
        return self.H >> s, self.W >> s


@dataclass(frozen=True)
class KernelCheck:
    """One row of the kernel table (several when `parts` names several outputs).

    inputs(rng, size) -> args; engine(rt, *args) and reference(*args) -> an array, or a
    tuple of arrays named by `parts` (row names "<name> <part>"). The row's shape is that
    of the first array among args. period: compare values on a circle of that period."""
    name: str
    inputs: Callable
    engine: Callable
    reference: Callable
    parts: tuple = ()
    tolerance: float = KERNEL_TOLERANCE
    period: float | None = None
    scale: float | None = None

    def run(self, rt, args) -> list[Row]:
        """Rows of this check on given inputs (the table's, or a test's own)."""
        ours, want = self.engine(rt, *args), self.reference(*args)
        names = [f"{self.name} {p}" if p else self.name for p in self.parts] or [self.name]
        if not self.parts:
            ours, want = (ours,), (want,)
        shape = next((np.shape(a) for a in args if isinstance(a, np.ndarray)), "")
        return [compare(n, shape, _numpy(o), _numpy(r), self.tolerance, self.period, self.scale)
                for n, o, r in zip(names, ours, want, strict=True)]

    def at(self, rt, size: Size, seed: int = 0) -> list[Row]:
        """Rows of this check at one input size, inputs seeded by (seed, name, size)."""
        return self.run(rt, self.inputs(check_rng(self, size, seed), size))


def check_rng(check: KernelCheck, size: Size, seed: int = 0) -> np.random.Generator:
    key = check.name + "".join(check.parts)
    return np.random.default_rng([seed, zlib.crc32(key.encode()), size.h, size.w])


def _numpy(a):
    return a.detach().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)


def normal(rng, *shape, scale=1.0) -> np.ndarray:
    return (rng.standard_normal(shape) * scale).astype(np.float32)


def _t(a):
    return torch.from_numpy(np.ascontiguousarray(a, np.float32))[None]


def _interpolate(x, h, w):
    """Bilinear align_corners=True to (h, w) (an unchanged axis is the identity)."""
    return F.interpolate(x, size=(h, w), mode="bilinear", align_corners=True)


def _up_along(a, factor: int, axis: str) -> np.ndarray:
    """The up`factor` of (C, h, w) along one axis ("x": the x-resampled rows the engine
    reads, "y": finishing such rows), as torch's up2 steps (up8 = up2 three times)."""
    x = _t(a)
    for _ in range({2: 1, 8: 3}[factor]):
        h, w = x.shape[2:]
        x = _interpolate(x, h, 2 * w) if axis == "x" else _interpolate(x, 2 * h, w)
    return x[0].numpy()


def _softmax(x, axis):
    e = np.exp(x - x.max(axis=axis, keepdims=True))
    return (e / e.sum(axis=axis, keepdims=True)).astype(np.float32)


@contextmanager
def _tables(rt, *specs):
    """ResampleTables of ops.up_matrix(n, factor) for each (n, factor) spec (None: no
    table), released afterwards."""
    tables = [None if spec is None else ops.ResampleTable(rt, ops.up_matrix(*spec))
              for spec in specs]
    try:
        yield tables
    finally:
        rt.queue.finish()
        for table in tables:
            if table is not None:
                table.release(rt)


def _rows(table, hr):
    """The rows= / g_rows= argument of the glr.cl wrappers for a table (or None)."""
    return None if table is None else (table, hr)


# ----------------------------------------------------------------------------- engine forms
# Numpy in, numpy out through the engine's launches (ops.run_numpy): what the table and
# the tests run. Sizes come from the arrays.
def pad_edge_pl_to_blk(rt, x, H, W, lanes=16):
    c, h, w = x.shape
    return ops.run_numpy(rt, lambda s, d: ops.pad_edge_pl_to_blk(rt, s, d, c, h, w, H, W, lanes),
                         [x], [ops.Blk(c, H, W, lanes)])[0]


def pad_edge_pl(rt, x, H, W):
    c, h, w = x.shape
    return ops.run_numpy(rt, lambda s, d: ops.pad_edge_pl(rt, s, d, c, h, w, H, W),
                         [x], [(c, H, W)])[0]


def crop_pl(rt, x, h, w):
    c, H, W = x.shape
    return ops.run_numpy(rt, lambda s, d: ops.crop_pl(rt, s, d, c, H, W, h, w),
                         [x], [(c, h, w)])[0]


def conv3x3_blk(rt, a, b, weight, bias, lrelu, pool=False, store_full=True, label=None,
                tile=None, input_lanes=False):
    """The conv's BLK outputs as flat arrays, border, padding channels and slack included:
    [out] or [out, its 2x2 average pool]. input_lanes: `a` in the lanes the engine gives the
    network input (ops.input_lanes)."""
    cin_a, h, w = a.shape
    cin_b = 0 if b is None else b.shape[0]
    cout = weight.shape[0]
    # the height too: the engine's choice of kernel (direct or Winograd) depends on the size
    cw = ops.ConvWeights(rt, weight, bias, w, tile=tile, even=pool, height=h)
    lanes = ops.input_lanes(cw) if input_lanes else 16
    outs = [(ops.blk_nbytes(cout, h, w) // ops.F32,)] + (
        [(ops.blk_nbytes(cout, h // 2, w // 2) // ops.F32,)] if pool else [])
    inputs = [ops.to_blk(a, lanes)] + ([] if b is None else [ops.to_blk(b)])
    try:
        return ops.run_numpy(
            rt, lambda *bufs: ops.conv3x3(
                rt, bufs[0], bufs[1] if b is not None else None, cw, bufs[len(inputs)],
                cin_a, cin_b, h, w, lrelu, label=label,
                pooled=bufs[len(inputs) + 1] if pool else None, store_full=store_full,
                a_lanes=lanes),
            inputs, outs, zero_outputs=True)
    finally:
        rt.free(cw.weight)
        rt.free(cw.bias)


def conv3x3(rt, a, b, weight, bias, lrelu, pool=False, store_full=True, label=None,
            tile=None, input_lanes=False):
    """out = [lrelu](conv3x3(cat(a, b)) + bias) (b may be None) as (C, h, w); with pool:
    (its 2x2 average pool, out), (pool,) without store_full."""
    flats = conv3x3_blk(rt, a, b, weight, bias, lrelu, pool, store_full, label, tile,
                        input_lanes)
    cout, (h, w) = weight.shape[0], a.shape[1:]
    out = ops.from_blk(flats[0], cout, h, w)
    if not pool:
        return out
    pooled = ops.from_blk(flats[1], cout, h // 2, w // 2)
    return (pooled, out) if store_full else (pooled,)


def upsample_blk(rt, a, oh, ow):
    c, h, w = a.shape
    return ops.run_numpy(rt, lambda s, d: ops.upsample_blk(rt, s, d, c, h, w, oh, ow),
                         [ops.to_blk(a)], [ops.Blk(c, oh, ow)])[0]


def resample_x(rt, a, factor, src_blk=False):
    """The x step of up`factor` of (C, h, w) (PL, or BLK with src_blk) -> (C, h, factor w)."""
    c, h, w = a.shape
    with _tables(rt, (w, factor)) as (table,):
        return ops.run_numpy(
            rt, lambda s, d: ops.resample_x(rt, s, d, table, c, h, w, src_blk=src_blk),
            [ops.to_blk(a) if src_blk else a], [(c, h, factor * w)])[0]


def resample_y(rt, rows, factor, channels=None, first=0, step=1, sigmoid=False):
    """The y step of up`factor` of rows (., h, W): output channel c from rows channel
    first + step c -> (channels, factor h, W); with sigmoid, its logistic."""
    _, h, w = rows.shape
    c = rows.shape[0] if channels is None else channels
    with _tables(rt, (h, factor)) as (table,):
        return ops.run_numpy(
            rt, lambda s, d: ops.resample_y(rt, s, d, table, c, h, w, first=first, step=step,
                                            sigmoid=sigmoid),
            [rows], [(c, factor * h, w)])[0]


def stencil_softmax(rt, logits, group, up=None):
    """(2, 9, H, W) softmax over the taps of logits (C, H, W); up: logits are x-resampled
    rows (C, H / up, W) finished inside the kernel (the guide, G_ROWS)."""
    _, hr, w = logits.shape
    h = hr * (up or 1)
    with _tables(rt, (hr, up) if up else None) as (table,):
        return ops.run_numpy(
            rt, lambda s, d: ops.stencil_softmax(rt, s, d, group, h, w, g_rows=_rows(table, hr)),
            [logits], [(2, 9, h, w)])[0]


def glr_release(rt, x0, mu, kernel, bias, fused, iterations=GLR_ITERATIONS, anchor=MU_ANCHOR,
                band=ops.GLR_BAND, temporal=()):
    """The glrun / giga-tof GLR (bias: 2 planes, as the engine gives it): one launch per
    iteration (GPU path) or glr_fused (CPU path); temporal = (r, tau, log_sigma): with
    giga-tof-st's temporal term (docs/MODEL.md §8)."""
    _, h, w = x0.shape

    def build(x0b, mub, kb, bb, *rest):
        term = None
        if temporal:
            term = ops.Temporal(*rest[:2], ops.Temporal.two_s2_of(temporal[2]))
            rest = rest[2:]
        out, *scratch = rest
        if fused:
            return ops.glr_fused(rt, x0b, mub, kb, bb, out, scratch[0], h, w, anchor,
                                 iterations, bias_group=1, bias_offset=0, band=band,
                                 temporal=term)
        seq, src = [], x0b
        for i in range(iterations):
            dst = out if i == iterations - 1 else scratch[i % 2]
            seq.append(ops.glr_iteration(rt, src, x0b, mub, kb, bb, dst, h, w, anchor,
                                         i == iterations - 1, bias_group=1, bias_offset=0,
                                         temporal=term))
            src = dst
        return seq
    scratch = ([ops.glr_fused_scratch_nbytes(h, w, iterations, band)] if fused
               else [x0.nbytes, x0.nbytes])
    return ops.run_numpy(rt, build, [x0, mu, kernel, bias, *temporal[:2]], [(2, h, w)],
                         scratch)[0]


def temporal_inputs(rt, v, conf, motion, G, bias, up=None, g_up=None, tg_first=22):
    """giga-tof-st's (target, tau) (2, H, W) each from the previous output v, conf (1, .,
    W), the region motion (2, rh, rw), the heads G (tg at channels tg_first, tg_first + 1)
    and the bias (2, H, W); up / g_up: conf and G are x-resampled rows finished inside the
    kernel (up8 / up2)."""
    _, h, w = v.shape
    with _tables(rt, (conf.shape[1], up) if up else None,
                 (G.shape[1], g_up) if g_up else None) as (table, g_table):
        return tuple(ops.run_numpy(
            rt, lambda vb, cb, mb, gb, bb, target, tau: ops.temporal_inputs(
                rt, vb, cb, mb, gb, bb, target, tau, h, w, tg_first, motion.shape[1:],
                giga_ops.REGION_CELL, rows=_rows(table, conf.shape[1]),
                g_rows=_rows(g_table, G.shape[1])),
            [v, conf, motion, G, bias], [(2, h, w), (2, h, w)]))


def region_motion(rt, cur, ref):
    """giga-tof-st's region motion (2, rh, rw) of two padded frames (2, H, W): motion_pool
    of each, then region_motion (kernels/motion.cl)."""
    _, H, W = cur.shape
    pooled = giga_ops.motion_pooled_nbytes(H, W)

    def build(c, r, motion, pc, pr, costs):
        return [giga_ops.motion_pool(rt, c, pc, H, W), giga_ops.motion_pool(rt, r, pr, H, W),
                *giga_ops.region_motion(rt, pc, pr, costs, motion, H, W)]
    return ops.run_numpy(rt, build, [cur, ref], [(2, *giga_ops.region_grid(H, W))],
                         scratch=(pooled, pooled, giga_ops.region_costs_nbytes(H, W)))[0]


def _fusion_tables(rt, G, conf, g_up, up):
    """The y tables of the fusion kernels' inputs: conf and mapped as x-resampled rows for
    up, G for g_up (None: at full resolution)."""
    return _tables(rt, (conf.shape[1], up) if up else None, (G.shape[1], g_up) if g_up else None)


def fuse_release(rt, G, conf, mapped, g_up=None, up=None):
    """giga-tof fused stencil (2, 9, H, W); g_up / up: G / conf and mapped are x-resampled
    rows finished inside the kernel."""
    h, w = G.shape[1] * (g_up or 1), G.shape[2]
    with _fusion_tables(rt, G, conf, g_up, up) as (table, g_table):
        return ops.run_numpy(
            rt, lambda g, c, m, out: ops.fuse_release(
                rt, g, c, m, out, h, w, rows=_rows(table, conf.shape[1]),
                g_rows=_rows(g_table, G.shape[1])),
            [G, conf, mapped], [(2, 9, h, w)])[0]


def fuse_paper(rt, G, conf, mapped, g_up=None, up=None, lambda_max=LAMBDA_MAX):
    """giga-tof-paper eq. (6): (weights (2, 9, H, W), degree (2, H, W), Lambda0 (2, H, W))."""
    h, w = G.shape[1] * (g_up or 1), G.shape[2]
    with _fusion_tables(rt, G, conf, g_up, up) as (table, g_table):
        return tuple(ops.run_numpy(
            rt, lambda g, c, m, wt, d, l0: ops.fuse_paper(
                rt, g, c, m, wt, d, l0, h, w, lambda_max, rows=_rows(table, conf.shape[1]),
                g_rows=_rows(g_table, G.shape[1])),
            [G, conf, mapped], [(2, 9, h, w), (2, h, w), (2, h, w)]))


def paper_glr(rt, y, weights, lambda0, lam, fused, inner=INNER_ITERATIONS,
              lambda_max=LAMBDA_MAX, band=ops.GLR_BAND):
    """The giga-tof-paper GLR stages: per-iteration launches + paper_lambda (GPU path) or
    the banded paper_glr_fused (CPU path)."""
    _, h, w = y.shape
    scratch = [y.nbytes] * 3 + ([ops.paper_glr_fused_scratch_nbytes(h, w, inner, band)]
                                if fused else [])
    return ops.run_numpy(
        rt, lambda yb, wb, db, lb, out, *s: ops.paper_glr(
            rt, yb, wb, db, lb, lam, out, h, w, inner, lambda_max, list(s[:3]),
            s[3] if fused else None, band),
        [y, weights, weights.sum(axis=1), lambda0], [(2, h, w)], scratch)[0]


def project(rt, e3, weight, bias, vw=None):
    """e3 (64, h, w), W [64, 64] ([out, in]), b [64] -> (64, h, w)."""
    _, h, w = e3.shape
    return ops.run_numpy(
        rt, lambda e, wt, b, out: giga_ops.project(rt, e, wt, b, out, h, w, vw),
        [ops.to_blk(e3), giga_ops.project_weight(weight), bias], [(64, h, w)])[0]


def attention(rt, q, k, conf_weight, conf_bias, self_loop, vw=None):
    """q, k (64, h, w), La [1, 49], ba [1] -> (attn (49, h, w), conf (1, h, w))."""
    _, h, w = q.shape
    attn, conf = ops.run_numpy(
        rt, lambda qb, kb, lw, lb, attn, conf, kpad: giga_ops.attention(
            rt, qb, kb, kpad, lw, lb, attn, conf, h, w, self_loop, vw),
        [q, k, conf_weight, conf_bias], [(49, h, w), (1, h, w)],
        [giga_ops.attention_scratch_nbytes(h, w, vw)])
    return attn, conf


def reference_graph_softmax(rt, r):
    """R (18, h, w) -> W (18, h, w), softmax over each component's 9 taps."""
    _, h, w = r.shape
    return ops.run_numpy(rt, lambda rb, wc: giga_ops.reference_graph_softmax(rt, rb, wc, h, w),
                         [ops.to_blk(r)], [(18, h, w)])[0]


def mapped_graph(rt, attn, wc, form, vw=None):
    """attn (49, h, w) (a' for giga-tof, a for giga-tof-paper), W (18, h, w) -> mapped
    (18, h, w)."""
    _, h, w = attn.shape
    return ops.run_numpy(
        rt, lambda ab, wb, out, pe, qe: giga_ops.mapped_graph(rt, ab, wb, pe, qe, out, h, w,
                                                              form, vw),
        [attn, wc], [(18, h, w)], giga_ops.mapped_graph_scratch_nbytes(h, w, vw))[0]


# ----------------------------------------------------------------------------- references
def torch_conv3x3(a, b, weight, bias, lrelu, pool=False, store_full=True, label=None,
                  tile=None):
    x = _t(a) if b is None else torch.cat([_t(a), _t(b)], dim=1)
    out = F.conv2d(x, torch.from_numpy(weight), torch.from_numpy(bias), padding=1)
    out = ref.lrelu(out) if lrelu else out
    if not pool:
        return out[0]
    pooled = F.avg_pool2d(out, 2)[0]
    return (pooled, out[0]) if store_full else (pooled,)


def torch_glr_release(x0, mu, kernel, bias, fused, iterations=GLR_ITERATIONS,
                      anchor=MU_ANCHOR, band=None, temporal=()):
    if temporal:
        r, tau, log_sigma = temporal
        return ref.glr_temporal(_t(x0), _t(kernel), _t(mu), _t(bias), _t(r), _t(tau),
                                torch.exp(torch.from_numpy(log_sigma)), iterations, anchor)[0]
    return ref.glr_release(_t(x0), _t(kernel), _t(mu), _t(bias), iterations, anchor)[0]


def torch_temporal_inputs(v, conf, motion, G, bias, up=None, g_up=None, tg_first=22):
    """From the tensors at the resolution the kernel reads (rows finished here along y)."""
    conf, G = _t(_full(conf, up)), _t(_full(G, g_up))
    tau = conf * torch.sigmoid(G[:, tg_first:tg_first + 2])
    flow = ref.upsample_regions(_t(motion), v.shape[1:])
    return (ref.warp_reference(_t(v), flow) - _t(bias))[0], tau[0]


def torch_region_motion(cur, ref_frame):
    return ref.region_motion(_t(cur), _t(ref_frame))[0]


def _taps(G):
    return ref.split_guide(_t(G[:20]))


def torch_fuse_release(G, conf, mapped, g_up=None, up=None):
    """From the tensors at the resolution the kernel reads (x-resampled rows: finished
    here by torch along y)."""
    G, conf, mapped = _full(G, g_up), _full(conf, up), _full(mapped, up)
    taps, _ = _taps(G)
    return ref.fuse_release(taps, _t(conf), _t(mapped).unflatten(1, (2, 9)))[0]


def torch_fuse_paper(G, conf, mapped, g_up=None, up=None, lambda_max=LAMBDA_MAX):
    G, conf, mapped = _full(G, g_up), _full(conf, up), _full(mapped, up)
    taps, bias = _taps(G)
    weights = ref.fuse_paper(taps, _t(conf), _t(mapped).unflatten(1, (2, 9)))
    return weights[0], weights.sum(dim=2)[0], (lambda_max * torch.sigmoid(bias))[0]


def _full(rows, factor):
    """x-resampled rows (C, h, W) -> (C, factor h, W) (None: already at full resolution)."""
    return rows if not factor else _up_along(rows, factor, "y")


def torch_paper_glr(y, weights, lambda0, lam, fused, inner=INNER_ITERATIONS,
                    lambda_max=LAMBDA_MAX, band=None):
    return ref.glr_paper(_t(y), _t(weights), _t(lambda0), torch.from_numpy(lam), inner,
                         lambda_max)[0]


def torch_project(e3, weight, bias, vw=None):
    lin = torch.nn.Linear(64, 64)
    with torch.no_grad():
        lin.weight.copy_(torch.from_numpy(weight))
        lin.bias.copy_(torch.from_numpy(bias))
        return ref.linear_per_pixel(lin, _t(e3))[0]


def torch_attention(q, k, conf_weight, conf_bias, self_loop, vw=None):
    logits = ref.attention_logits(_t(q), _t(k), 7)
    a = logits.softmax(dim=1)
    if self_loop:
        a[:, 24] += 1
    conf = torch.sigmoid(torch.einsum("oj,bjhw->bohw", torch.from_numpy(conf_weight), logits)
                         + torch.from_numpy(conf_bias).view(1, 1, 1, 1))
    return a[0], conf[0]


def torch_mapped_graph(attn, wc, form, vw=None):
    """From a' (giga-tof: the softmax + 1 at the centre) as the kernel takes it."""
    a = _t(attn).double()
    if form == "giga-tof":
        a[:, 24] -= 1
    h, w = attn.shape[1:]
    return graph.sparse_mapped_graph(a, _t(wc).double().reshape(1, 2, 9, h, w),
                                     form)[0].reshape(18, h, w)


# ----------------------------------------------------------------------------- the table
def _pad_inputs(rng, s):
    return normal(rng, 2, s.h, s.w), s.H, s.W


def _heads_and_rows(rng, s):
    """The decoder heads at H/2 and their x-resampled rows (the up2 x step)."""
    heads = normal(rng, 22, *s.level(1), scale=2.0)
    return heads, _up_along(heads, 2, "x")


def _mapped_and_rows(rng, s):
    """A mapped graph at H/8 and its x-resampled rows (the up8 x step)."""
    mapped = np.abs(normal(rng, 18, *s.level(3), scale=0.5))
    return mapped, _up_along(mapped, 8, "x")


RESAMPLE_CHECKS = [
    # padding rule and crop back (docs/MODEL.md §1)
    KernelCheck("pad_edge_pl_to_blk", _pad_inputs, pad_edge_pl_to_blk,
                lambda x, H, W: ref.pad_input(_t(x))[0][0]),
    KernelCheck("pad_edge_pl_to_blk (input lanes)", _pad_inputs,
                lambda rt, x, H, W: pad_edge_pl_to_blk(rt, x, H, W, ops.INPUT_LANES),
                lambda x, H, W: ref.pad_input(_t(x))[0][0]),
    KernelCheck("pad_edge_pl", _pad_inputs, pad_edge_pl,
                lambda x, H, W: ref.pad_input(_t(x))[0][0]),
    KernelCheck("crop_pl",
                lambda rng, s: (ref.pad_input(_t(normal(rng, 2, s.h, s.w)))[0][0].numpy(),
                                s.h, s.w),
                crop_pl, lambda x, h, w: x[:, :h, :w]),
    # up2(e3), up2(d0)
    *[KernelCheck("upsample_blk x2",
                  lambda rng, s, level=level: (normal(rng, 64, *s.level(level)),
                                               *s.level(level - 1)),
                  upsample_blk, lambda a, oh, ow: ref.up2(_t(a))[0])
      for level in (3, 2)],
    # separable resampling by tables, as the engine runs it: up2 of the decoder heads (22
    # channels: guide G 0..19, mu logits 20, 21; BLK at H/2) and up8 of the H/8 conf and
    # mapped graph (PL)
    KernelCheck("resample_x_blk up2 (x step)",
                lambda rng, s: (normal(rng, 22, *s.level(1), scale=2.0),),
                lambda rt, heads: resample_x(rt, heads, 2, src_blk=True),
                lambda heads: _up_along(heads, 2, "x")),
    KernelCheck("resample_y up2 (channels 9, 19)", _heads_and_rows,    # the GLR bias
                lambda rt, heads, rows: resample_y(rt, rows, 2, channels=2, first=9, step=10),
                lambda heads, rows: ref.up2(_t(heads))[0, [9, 19]]),
    KernelCheck("resample_y up2 + sigmoid (channels 20, 21)", _heads_and_rows,   # mu
                lambda rt, heads, rows: resample_y(rt, rows, 2, channels=2, first=20,
                                                   sigmoid=True),
                lambda heads, rows: torch.sigmoid(ref.up2(_t(heads))[0, [20, 21]])),
    KernelCheck("resample_y up8",
                _mapped_and_rows,
                lambda rt, mapped, rows: resample_y(rt, rows, 8),
                lambda mapped, rows: ref.up8(_t(mapped))[0]),
    KernelCheck("resample_x_pl up8 (x step)",
                lambda rng, s: (np.abs(normal(rng, 18, *s.level(3), scale=0.5)),),
                lambda rt, mapped: resample_x(rt, mapped, 8),
                lambda mapped: _up_along(mapped, 8, "x")),
]


def _conv_inputs(conv):
    def inputs(rng, s):
        h, w = s.level(conv.level)
        b = normal(rng, conv.cin_b, h, w) if conv.cin_b else None
        return (normal(rng, conv.cin_a, h, w), b, normal(rng, conv.cout, conv.cin, 3, 3,
                                                         scale=0.2),
                normal(rng, conv.cout), conv.lrelu)
    return inputs


def _engine_conv_layers() -> list:
    """Every conv the engine runs (giga_tof_cl.layers), once per distinct shape: glrun and
    giga-tof run the guide and mu heads as one 22-channel pair, giga-tof-paper the guide
    alone (20 channels)."""
    found = {}
    for arch in ARCHITECTURES:
        for conv in layers.engine_convs(arch):
            found.setdefault((conv.name, conv.cin_a, conv.cin_b, conv.cout), conv)
    return list(found.values())


CONV_LAYERS = _engine_conv_layers()
FIRST_CONV = "e0.0"     # reads the padded network input


def _conv_checks() -> list:
    """Each conv as the engine launches it: the pooled ones with the pool (and their full
    output when the engine stores it), every one also without."""
    names = [conv.name for conv in CONV_LAYERS]
    checks = []
    for conv in CONV_LAYERS:
        # a name the architectures run at two shapes (heads.*) says which
        label = f"conv3x3 {conv.name}" + (
            f" ({conv.cout} channels)" if names.count(conv.name) > 1 else "")
        checks.append(KernelCheck(
            label, _conv_inputs(conv),
            lambda rt, *a, name=f"conv3x3 {conv.name}": conv3x3(rt, *a, label=name),
            torch_conv3x3))
        if conv.name == FIRST_CONV:     # the network input's lanes (ops.input_lanes)
            checks.append(KernelCheck(
                f"{label} (input lanes)", _conv_inputs(conv),
                lambda rt, *a, name=f"conv3x3 {conv.name}": conv3x3(rt, *a, label=name,
                                                                    input_lanes=True),
                torch_conv3x3))
        if conv.pool:
            flags = {"pool": True, "store_full": conv.store_full, "label": conv_label(conv)}
            checks.append(KernelCheck(
                conv_label(conv), _conv_inputs(conv),
                lambda rt, *a, flags=flags: conv3x3(rt, *a, **flags),
                lambda *a, flags=flags: torch_conv3x3(*a, **flags),
                parts=("", "(full)") if conv.store_full else ("",)))
    return checks


CONV_CHECKS = _conv_checks()


def glr_release_inputs(rng, H, W):
    """x0, mu, the stencil (2, 9, H, W) and the bias (2 planes) of the glrun GLR."""
    x0, bias = normal(rng, 2, H, W), normal(rng, 2, H, W, scale=2.0)
    mu = torch.sigmoid(_t(normal(rng, 2, H, W, scale=2.0)))[0].numpy()
    return x0, mu, _softmax(normal(rng, 2, 9, H, W, scale=2.0), axis=1), bias


def _fusion_rows(rng, s):
    """Inputs as the engine gives them: the guide as x-resampled rows of the H/2 heads
    (y step: up2), conf and mapped as x-resampled rows at H/8 (y step: up8)."""
    heads = normal(rng, 22, *s.level(1), scale=2.0)
    conf = torch.sigmoid(_t(normal(rng, 1, *s.level(3))))[0].numpy()
    mapped = np.abs(normal(rng, 18, *s.level(3), scale=0.5))
    return _up_along(heads, 2, "x"), _up_along(conf, 8, "x"), _up_along(mapped, 8, "x"), 2, 8


def _fusion_full(rng, s):
    H, W = s.level(0)
    conf = torch.sigmoid(_t(normal(rng, 1, H, W)))[0].numpy()
    return (normal(rng, 20, H, W, scale=2.0), conf, np.abs(normal(rng, 18, H, W, scale=0.5)),
            None, None)


def paper_glr_inputs(rng, H, W):
    """y, the fused graph Wt (2, 9, H, W), Lambda0 and lam of the giga-tof-paper GLR."""
    lambda0 = (LAMBDA_MAX * torch.sigmoid(_t(normal(rng, 2, H, W))))[0].numpy()
    return (normal(rng, 2, H, W), np.abs(normal(rng, 2, 9, H, W, scale=0.3)), lambda0,
            PAPER_LAM)


def _glr_inputs_at(rng, s):
    return glr_release_inputs(rng, *s.level(0))


def _temporal_glr_inputs_at(rng, s):
    """glr_release_inputs and giga-tof-st's temporal term: r near x0 (so that its weight
    matters), tau in (0, 1), log_sigma."""
    x0, mu, kernel, bias = glr_release_inputs(rng, *s.level(0))
    r = x0 + normal(rng, *x0.shape, scale=0.3)
    tau = torch.sigmoid(_t(normal(rng, *x0.shape, scale=2.0)))[0].numpy()
    return x0, mu, kernel, bias, r, tau, np.array([-1.2, -0.7], np.float32)


def _region_motion_of(rng, s):
    """A region motion as region_motion gives it: up to 20 px (its reach) per region."""
    return np.clip(normal(rng, 2, *giga_ops.region_grid(*s.level(0)), scale=8.0), -20, 20)


def _smooth_output(rng, s):
    """A previous output v at full resolution, smooth as a denoised output is: the sample
    point p + F rounds differently where the engine and torch round F differently (an ulp
    of p, 3e-5 px at x = 320), which on per-pixel noise would be an error of that times its
    gradient."""
    h3, w3 = s.level(3)
    return ref.up8(_t(normal(rng, 2, h3, w3)))[0].numpy()


def _temporal_rows(rng, s):
    """temporal_inputs' inputs as the engine gives them: v at full resolution, conf as
    x-resampled rows at H/8, a region motion, the heads as x-resampled rows at H/2."""
    h3, w3 = s.level(3)
    conf = torch.sigmoid(_t(normal(rng, 1, h3, w3)))[0].numpy()
    heads = normal(rng, 24, *s.level(1), scale=2.0)
    bias = normal(rng, 2, *s.level(0), scale=0.1)
    return (_smooth_output(rng, s), _up_along(conf, 8, "x"), _region_motion_of(rng, s),
            _up_along(heads, 2, "x"), bias, 8, 2)


def _temporal_full(rng, s):
    H, W = s.level(0)
    conf = torch.sigmoid(_t(normal(rng, 1, H, W)))[0].numpy()
    return (_smooth_output(rng, s), conf, _region_motion_of(rng, s),
            normal(rng, 24, H, W, scale=2.0), normal(rng, 2, H, W, scale=0.1), None, None)


def _region_motion_inputs(rng, s):
    """Two padded frames, the second a smooth texture, the first it moved by (6, -4) px plus
    noise (a camera's motion), so that the soft-argmin has one clear minimum to find."""
    H, W = s.level(0)
    z = _t(normal(rng, 2, H + 24, W + 24))
    big = torch.nn.functional.avg_pool2d(z, 5, stride=1, padding=2)[0].numpy() * 0.3
    ref_frame = np.ascontiguousarray(big[:, 12:12 + H, 12:12 + W])
    cur = big[:, 8:8 + H, 18:18 + W] + normal(rng, 2, H, W, scale=0.02)
    return np.ascontiguousarray(cur, np.float32), ref_frame


def _paper_inputs_at(rng, s):
    return paper_glr_inputs(rng, *s.level(0))


GLR_CHECKS = [
    # full-resolution graph and GLR kernels (docs/MODEL.md §3-§5); the guide read as
    # x-resampled rows through the up2 y table, conf and mapped through the up8 y table
    KernelCheck("stencil_softmax (guide rows)",
                lambda rng, s: (_up_along(normal(rng, 22, *s.level(1), scale=2.0), 2, "x"),),
                lambda rt, g_rows: stencil_softmax(rt, g_rows, 10, up=2),
                lambda g_rows: _taps(_full(g_rows, 2))[0].softmax(dim=2)[0]),
    KernelCheck("stencil_softmax",
                lambda rng, s: (normal(rng, 20, *s.level(0), scale=2.0),),
                lambda rt, G: stencil_softmax(rt, G, 10),
                lambda G: _taps(G)[0].softmax(dim=2)[0]),
    # glrun / giga-tof GLR: 5 launches (GPU path) and glr_fused (CPU path)
    KernelCheck("glr_iteration x5 + bias", _glr_inputs_at,
                lambda rt, *a: glr_release(rt, *a, fused=False),
                lambda *a: torch_glr_release(*a, fused=False)),
    KernelCheck("glr_fused (5 iterations + bias)", _glr_inputs_at,
                lambda rt, *a: glr_release(rt, *a, fused=True),
                lambda *a: torch_glr_release(*a, fused=True)),
    # giga-tof-st: its temporal inputs (rows as the engine gives them, and at full
    # resolution) and the GLR with the temporal term, both paths (docs/MODEL.md §8)
    KernelCheck("temporal_inputs (rows)", _temporal_rows, temporal_inputs,
                torch_temporal_inputs, parts=("target", "tau")),
    KernelCheck("temporal_inputs", _temporal_full, temporal_inputs, torch_temporal_inputs,
                parts=("target", "tau")),
    *[KernelCheck(f"{name} (temporal)", _temporal_glr_inputs_at,
                  lambda rt, *a, fused=fused: glr_release(rt, *a[:4], fused=fused,
                                                          temporal=a[4:]),
                  lambda *a, fused=fused: torch_glr_release(*a[:4], fused=fused,
                                                            temporal=a[4:]))
      for name, fused in (("glr_iteration x5 + bias", False),
                          ("glr_fused (5 iterations + bias)", True))],
    # giga-tof / giga-tof-paper fusion, inputs as the engine gives them (rows) and at
    # full resolution
    KernelCheck("fuse_release (rows)", _fusion_rows, fuse_release, torch_fuse_release),
    KernelCheck("fuse_release", _fusion_full, fuse_release, torch_fuse_release),
    KernelCheck("fuse_paper (rows)", _fusion_rows, fuse_paper, torch_fuse_paper,
                parts=("weights", "degree", "lambda0")),
    KernelCheck("fuse_paper", _fusion_full, fuse_paper, torch_fuse_paper,
                parts=("weights", "degree", "lambda0")),
    # the paper's GLR stages: per-iteration launches + paper_lambda (GPU path) and the
    # banded paper_glr_fused (CPU path)
    KernelCheck("paper_glr_iteration + paper_lambda (3 + 3 iterations)", _paper_inputs_at,
                lambda rt, *a: paper_glr(rt, *a, fused=False),
                lambda *a: torch_paper_glr(*a, fused=False)),
    KernelCheck("paper_glr_fused + paper_lambda (3 + 3 iterations)", _paper_inputs_at,
                lambda rt, *a: paper_glr(rt, *a, fused=True),
                lambda *a: torch_paper_glr(*a, fused=True)),
]


def _attention_inputs(self_loop):
    def inputs(rng, s):
        h, w = s.level(3)
        return (normal(rng, 64, h, w), normal(rng, 64, h, w), normal(rng, 1, 49, scale=0.2),
                normal(rng, 1), self_loop)
    return inputs


def _mapped_graph_inputs(form):
    def inputs(rng, s):
        h, w = s.level(3)
        a = _softmax(normal(rng, 49, h, w, scale=2.0), axis=0)
        if form == "giga-tof":
            a[24] += 1
        wc = np.concatenate([_softmax(normal(rng, 9, h, w, scale=2.0), axis=0)
                             for _ in range(2)])
        return a, wc, form
    return inputs


# GIGA kernels at H/8 (kernels/giga.cl, wrappers giga_tof_cl.giga_ops)
GIGA_CHECKS = [
    KernelCheck("project",
                lambda rng, s: (normal(rng, 64, *s.level(3)), normal(rng, 64, 64, scale=0.125),
                                normal(rng, 64)),
                project, torch_project),
    *[KernelCheck("attention" + (" + self-loop" if self_loop else ""),
                  _attention_inputs(self_loop), attention, torch_attention,
                  parts=("(after pad_x)", "conf"))
      for self_loop in (True, False)],
    # giga-tof-st's region motion, relative to its reach (20 px)
    KernelCheck("region_costs + region_softmax (after motion_pool)", _region_motion_inputs,
                region_motion, torch_region_motion, scale=2.0 * REGION_MOTION["radius"]),
    KernelCheck("reference_graph_softmax",
                lambda rng, s: (normal(rng, 18, *s.level(3), scale=2.0),),
                reference_graph_softmax,
                lambda r: ref.stack_components(_t(r)).softmax(dim=2)[0].flatten(0, 1)),
    *[KernelCheck(f"mapped_graph {form} (after graph_tables)", _mapped_graph_inputs(form),
                  mapped_graph, torch_mapped_graph)
      for form in giga_ops.FORMS],
]


FREQUENCIES = tof.PRESETS["dvtof"].frequencies_hz


def _iq_inputs(rng, s):
    return (300 * normal(rng, len(FREQUENCIES), 2, s.h, s.w),)


def _scene_iq(rng, s):
    """I/Q of depths across the whole range (well inside a candidate's basin, so both sides
    pick the same wrap counts)."""
    depth = rng.uniform(0.2, 9.8, (s.h, s.w))
    amplitude = rng.uniform(20, 500, (s.h, s.w))
    return (tof.depth_amplitude_to_frame_iq(depth, amplitude, FREQUENCIES),)


def _numpy_phase_depth_amplitude(iq):
    return [tof.iq_to_phase_depth_amplitude(iq[k, 0], iq[k, 1], f)
            for k, f in enumerate(FREQUENCIES)]


def _numpy_unwrap(iq):
    pa = _numpy_phase_depth_amplitude(iq)
    return tof.unwrap(np.stack([p for p, _, _ in pa]), np.stack([a for _, _, a in pa]),
                      FREQUENCIES)


def _depth_scene(rng, s):
    """Noisy I/Q of a tilted plane with a 2 m step (a depth edge), amplitude 60-600."""
    y, x = np.mgrid[0:s.h, 0:s.w]
    depth = 1.0 + 6.0 * x / max(s.w, 1) + 0.01 * y + np.where(x >= s.w // 2, 2.0, 0.0)
    amplitude = rng.uniform(60, 600, (s.h, s.w))
    iq = tof.depth_amplitude_to_frame_iq(depth, amplitude, FREQUENCIES)
    return ((iq + normal(rng, *iq.shape, scale=15.0)).astype(np.float32),)


def _hypotheses_inputs(rng, s):
    return depth_stage.hypotheses(_depth_scene(rng, s)[0], FREQUENCIES)


def _vote_inputs(rng, s):
    hd, hr, a = _hypotheses_inputs(rng, s)
    return (*depth_stage.kde_vote(hd, hr, a), a)


def _apart(hd, hr):
    """Pixels whose two hypotheses do not nearly tie (elsewhere float32 may swap them)."""
    return (hr[1] - hr[0] > 1e-6 * hr[1])[None]


def _clear(d, margin):
    """Pixels whose vote is not a near tie."""
    return margin > 1e-4


def _numpy_hypotheses(iq):
    """depth where the two hypotheses are apart, amplitude."""
    hd, hr, a = depth_stage.hypotheses(iq, FREQUENCIES)
    return np.where(_apart(hd, hr), hd, 0.0), a


def _engine_hypotheses(rt, iq):
    hd, _, a = tof_ops.unwrap_hypotheses(rt, iq, FREQUENCIES)
    return np.where(_apart(*depth_stage.hypotheses(iq, FREQUENCIES)[:2]), hd, 0.0), a


def _kde_parts(d, margin, residual, keep):
    return np.where(keep, d, 0.0), margin, np.where(keep, residual, 0.0)


def _numpy_vote(hd, hr, a):
    """depth, margin, residual where the vote is clear."""
    d, margin, residual = depth_stage.kde_vote(hd, hr, a)
    return _kde_parts(d, margin, residual, _clear(d, margin))


def _engine_vote(rt, hd, hr, a):
    return _kde_parts(*tof_ops.unwrap_kde(rt, hd, hr, a),
                      _clear(*depth_stage.kde_vote(hd, hr, a)[:2]))


def _confidence_parts(kde_depth, margin, residual, amplitude, depth_out, conf, valid):
    """depth (the refined one where valid), confidence, valid away from the threshold."""
    cal = depth_stage.DEFAULT_CALIBRATION
    sure = np.abs(np.asarray(conf, np.float64) - cal.min_confidence) > 1e-5
    return np.where(sure & valid, depth_out, 0.0), conf, np.where(sure, valid, False)


def _numpy_confidence(kde_depth, margin, residual, amplitude):
    cal = depth_stage.DEFAULT_CALIBRATION
    conf = depth_stage.confidence(depth_stage.confidence_features(kde_depth, margin, residual,
                                                                  amplitude), cal)
    conf = np.where(amplitude > 0, conf, 0.0)
    valid = (amplitude > 0) & (conf >= cal.min_confidence)
    return np.where(valid, depth_stage.refine(kde_depth, amplitude), 0.0), conf, valid


TEMPORAL_CALIBRATION = depth_stage.Calibration(
    depth_stage.DEFAULT_CALIBRATION.weights, depth_stage.DEFAULT_CALIBRATION.bias,
    depth_stage.DEFAULT_CALIBRATION.min_confidence, (depth_stage.TEMPORAL_BETA, 0.95))


def _temporal_inputs(rng, s):
    """The vote's outputs, a previous state (logits) and a region motion of +-16 px."""
    d, m, r, a = _vote_inputs(rng, s)
    regions = (-(-s.h // giga_ops.REGION_CELL), -(-s.w // giga_ops.REGION_CELL))
    return (d, m, r, a, rng.uniform(-4.0, 16.0, (s.h, s.w)),
            rng.uniform(-16.0, 16.0, (2, *regions)))


def _temporal_parts(confidence, valid, state):
    """confidence, smoothed state, valid away from the threshold."""
    sure = np.abs(np.asarray(confidence, np.float64) - TEMPORAL_CALIBRATION.min_confidence) > 1e-5
    return confidence, state, np.where(sure, valid, False)


def _engine_temporal(rt, d, m, r, a, prev, motion):
    _, conf, valid, state = tof_ops.temporal_confidence(
        rt, d, m, r, a, TEMPORAL_CALIBRATION, TEMPORAL_CALIBRATION.min_confidence, prev, motion,
        giga_ops.REGION_CELL)
    return _temporal_parts(conf, valid, state)


def _numpy_temporal(d, m, r, a, prev, motion):
    z = depth_stage.confidence_logit(depth_stage.confidence_features(d, m, r, a),
                                     TEMPORAL_CALIBRATION)
    state = depth_stage.TemporalState(prev, depth_stage.region_flow(motion, *a.shape,
                                                                   giga_ops.REGION_CELL))
    conf = depth_stage.temporal_confidence(z, a > 0, state, TEMPORAL_CALIBRATION)
    valid = (a > 0) & (conf >= TEMPORAL_CALIBRATION.min_confidence)
    return _temporal_parts(conf, valid, state.previous)


# ToF kernels of Engine.denoise (kernels/tof.cl) against giga_tof_cl.tof and
# giga_tof_cl.depth (numpy), at the input size
TOF_CHECKS = [
    *[check for companding in ("sqrt", "none") for check in (
        KernelCheck(f"to_network ({companding})", _iq_inputs,
                    lambda rt, iq, c=companding: tof_ops.to_network(rt, iq, SCALE, c),
                    lambda iq, c=companding: tof.to_network(iq, SCALE, c)),
        KernelCheck(f"from_network ({companding})",
                    lambda rng, s, c=companding: (tof.to_network(_iq_inputs(rng, s)[0],
                                                                 SCALE, c),),
                    lambda rt, net, c=companding: tof_ops.from_network(rt, net, SCALE, c),
                    lambda net, c=companding: tof.from_network(net, SCALE, c)))],
    KernelCheck("phase_unwrap_iq", _scene_iq,
                lambda rt, iq: tof_ops.unwrap_iq(rt, iq, FREQUENCIES), _numpy_unwrap,
                parts=("depth (scene)", "confidence (scene)", "valid (scene)")),
    # random I/Q: its depths are ambiguous, confidence and validity are not
    KernelCheck("phase_unwrap_iq", _iq_inputs,
                lambda rt, iq: tof_ops.unwrap_iq(rt, iq, FREQUENCIES)[1:],
                lambda iq: _numpy_unwrap(iq)[1:],
                parts=("confidence (random)", "valid (random)")),
    KernelCheck("input_usable",
                lambda rng, s: (np.where(rng.random((1, 1, s.h, s.w)) < 0.2, 0.0,
                                         _iq_inputs(rng, s)[0]).astype(np.float32),),
                lambda rt, iq: tof_ops.input_usable(rt, iq, FREQUENCIES),
                lambda iq: np.any(iq != 0, axis=(0, 1))),
    # the depth stage (unwrap="kde") on a noisy scene with a depth edge
    KernelCheck("unwrap_hypotheses", _depth_scene, _engine_hypotheses, _numpy_hypotheses,
                parts=("depth", "amplitude")),
    KernelCheck("unwrap_hypotheses", _depth_scene,
                lambda rt, iq: (tof_ops.unwrap_hypotheses(rt, iq, FREQUENCIES)[1][0],),
                lambda iq: (depth_stage.hypotheses(iq, FREQUENCIES)[1][0],),
                parts=("residual (1 cycle^2)",), scale=1.0),
    KernelCheck("unwrap_kde", _hypotheses_inputs, _engine_vote, _numpy_vote,
                parts=("depth", "margin", "residual")),
    KernelCheck("depth_confidence", _vote_inputs,
                lambda rt, d, m, r, a: _confidence_parts(d, m, r, a, *tof_ops.depth_confidence(
                    rt, d, m, r, a, depth_stage.DEFAULT_CALIBRATION,
                    depth_stage.DEFAULT_CALIBRATION.min_confidence)),
                lambda d, m, r, a: _confidence_parts(d, m, r, a, *_numpy_confidence(d, m, r, a)),
                parts=("depth (refined)", "confidence", "valid")),
    KernelCheck("temporal_confidence", _temporal_inputs, _engine_temporal, _numpy_temporal,
                parts=("confidence", "state", "valid")),
]

KERNEL_CHECKS = [*RESAMPLE_CHECKS, *CONV_CHECKS, *GLR_CHECKS, *GIGA_CHECKS, *TOF_CHECKS]


def named(name: str) -> KernelCheck:
    """The (first) check of the table called `name`."""
    for check in KERNEL_CHECKS:
        if check.name == name:
            return check
    raise KeyError(name)


def kernel_rows(rt, sizes=DEFAULT_SIZES, seed: int = 0, checks=None):
    """Yield the rows of every check at every input size; a check whose inputs at a size
    have the shapes it already ran at (small sizes share levels) runs once."""
    seen = set()
    for h, w in sizes:
        size = Size(h, w)
        for index, check in enumerate(KERNEL_CHECKS if checks is None else checks):
            args = check.inputs(check_rng(check, size, seed), size)
            key = (index, tuple(np.shape(a) if isinstance(a, np.ndarray) else repr(a)
                                for a in args))
            if key in seen:
                continue
            seen.add(key)
            yield from check.run(rt, args)


# ----------------------------------------------------------------------------- end to end
def random_model(architecture: str, seed: int = 0):
    torch.manual_seed(seed)
    model = ref.build_model(architecture).eval()
    if architecture == "giga-tof-paper":
        with torch.no_grad():
            model.glr.lam.copy_(torch.tensor([[0.4, -0.6]]))
    if architecture == "giga-tof-st":
        # a gate that opens (sigmoid(tg) ~ 0.7, s = 0.37): the temporal term moves the output
        with torch.no_grad():
            model.temporal[1].bias.fill_(1.0)
            model.temporal.log_sigma.fill_(-1.0)
    return model


def moving_scene(rng, h: int, w: int, t: int) -> np.ndarray:
    """Frame t of a smooth I/Q scene moving 2 px a frame along x, with noise of 0.03 (about
    the sensor's in network space)."""
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w, 2)
    xx = xx + 2 * t / max(h, w, 2)
    scene = 0.4 * np.stack([np.cos(6 * xx + 3 * yy), np.sin(5 * yy - 2 * xx)])
    return (scene + 0.03 * rng.standard_normal((2, h, w))).astype(np.float32)


def end_to_end(rt, model_path, label: str, sizes, seed: int = 0):
    """Engine vs TorchEngine on the same file over a stream (3 frames for GIGA forms): white
    noise, except for giga-tof-st, which streams a moving scene. Its temporal gate
    exp(-(x - t)^2 / (2 s^2)) has the width of the denoised outputs' differences (s ~ 0.008
    in the trained model) and multiplies a change of the target t by up to ~1/s; on white
    noise the warped previous output t changes by its whole range from pixel to pixel, so
    the float32 rounding of the motion (1e-5 px: up8 and a sum of 49 terms) moves it by
    ~5e-5 and the output by ~2e-4 of its range (measured, engine against torch), which
    measures that conditioning rather than the engine. On this scene they agree to 5e-7-7e-7
    (1x1 to 320x240), on a training sequence to 2.5e-6."""
    from giga_tof_train.torch_engine import TorchEngine

    from giga_tof_cl.engine import Engine

    rng = np.random.default_rng(seed)
    with Engine(model_path, device=rt) as engine, TorchEngine(model_path) as reference:
        frames = STREAM_FRAMES if engine.streaming else 1
        scene = engine.architecture in layers.TEMPORAL_ARCHITECTURES
        for h, w in sizes:
            engine.reset()
            reference.reset()
            for t in range(frames):
                x = (moving_scene(rng, h, w, t) if scene
                     else (0.5 * rng.standard_normal((2, h, w))).astype(np.float32))
                yield compare(f"end to end {label}" + (f" frame {t}" if frames > 1 else ""),
                              (2, h, w), engine.denoise_iq(x), reference.denoise_iq(x),
                              END_TO_END_TOLERANCE)
        if scene and engine.calibration.temporal is not None:
            yield from _temporal_confidence_rows(engine, reference, rng, label, sizes, frames)


def _temporal_confidence_rows(engine, reference, rng, label: str, sizes, frames: int):
    """The temporal confidence (docs/DEPTH.md §4) of Engine.denoise against the torch
    backend's over a stream of the moving scene at every dvtof frequency."""
    from giga_tof_cl.io import Frame

    freqs = tof.PRESETS["dvtof"].frequencies_hz
    space = engine.input_space
    for h, w in sizes:
        engine.reset()
        reference.reset()
        for t in range(frames):
            x = np.stack([moving_scene(rng, h, w, t) for _ in freqs])
            frame = Frame(tof.from_network(x, space["scale"], space["companding"]), freqs)
            yield compare(f"end to end {label} confidence frame {t}", (h, w),
                          engine.denoise(frame)["confidence"],
                          reference.denoise(frame)["confidence"], END_TO_END_TOLERANCE)


def validate(rt, models=(), sizes=DEFAULT_SIZES, workdir=None, seed: int = 0, kernels=True):
    """All rows: kernels, each architecture with random weights, each shipped model and
    each model in `models`. `workdir` holds the random models' files (a temp dir if None)."""
    import tempfile
    from pathlib import Path

    from giga_tof_cl.modelfile import resolve_model

    if kernels:
        yield from kernel_rows(rt, sizes, seed)
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        for arch in ARCHITECTURES:
            model = random_model(arch, seed)
            path = save_model(Path(tmp) / f"{arch}.safetensors", ref.to_tensors(model),
                              default_metadata(arch))
            yield from end_to_end(rt, path, f"{arch} (random weights)", sizes, seed)
    shipped = [resolve_model(n).resolve() for n in shipped_models()]
    given = [p for p in dict.fromkeys(resolve_model(m).resolve() for m in models)
             if p not in shipped]
    for path in shipped + given:            # each model file once
        yield from end_to_end(rt, path, path.stem, sizes, seed)
