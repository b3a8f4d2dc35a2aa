"""`giga-tof validate`: every engine kernel against its torch (or numpy) counterpart on the
same seeded inputs, then every architecture end to end, as a table of rows.

Kernels run at the sizes the network runs them at, for each given input size (its padded
size and the three lower levels), so a list of sizes that holds a non-multiple of 8 and
the smallest legal input (1 x 1, padded to 8 x 8, H/8 = 1 x 1) covers both. End to end:
each architecture with random (seeded) weights, then each shipped or given model file;
the GIGA forms over a 3-frame stream (the engine's cached reference state against the
reference's recomputation).

Every kernel a frame launches (giga_tof_cl.network for the three architectures, the CPU and
GPU GLR paths of ops.glr_fused_pays, and Engine.denoise's ToF kernels) has a row whose check
names it — the engine's inputs as it gives them (guide and up8 inputs as x-resampled rows
read through y tables) and at full resolution; tests/test_validate.py compares the names
against Runtime.trace of real frames, so the list cannot drift from the engine.

Tolerances (float32): per kernel max|ours - ref| <= 1e-5 max|ref|; end to end <= 1e-4.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from giga_tof_train import graph
from giga_tof_train import models as ref

from giga_tof_cl import giga_ops, layers, ops, tof, tof_ops
from giga_tof_cl.modelfile import ARCHITECTURES, default_metadata, save_model, shipped_models
from giga_tof_cl.padding import padded_size

KERNEL_TOLERANCE = 1e-5
END_TO_END_TOLERANCE = 1e-4
DEFAULT_SIZES = ((1, 1), (17, 30), (24, 40), (240, 320))    # (H, W)
STREAM_FRAMES = 3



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


def compare(check: str, shape, ours, want, tolerance: float) -> Row:
    ours, want = np.asarray(ours, np.float64), np.asarray(want, np.float64)
    if ours.shape != want.shape:
        return Row(check, _shape(shape), float("inf"), float("inf"), tolerance, False)
    err = float(np.abs(ours - want).max()) if ours.size else 0.0
    scale = float(np.abs(want).max()) if want.size else 0.0
    rel = err / scale if scale > 0 else (0.0 if err == 0 else float("inf"))
    passed = bool(np.all(np.isfinite(ours)) and rel <= tolerance)
    return Row(check, _shape(shape), err, rel, tolerance, passed)


def _shape(shape) -> str:
    return "x".join(str(int(s)) for s in shape) if not isinstance(shape, str) else shape


def _t(a):
    return torch.from_numpy(np.ascontiguousarray(a, np.float32))[None]


def _interpolate(x, h, w):
    """Bilinear align_corners=True to (h, w) (an unchanged axis is the identity)."""
    return F.interpolate(x, size=(h, w), mode="bilinear", align_corners=True)


class Device:
    """Numpy in, numpy out around the op wrappers; frees its buffers after each check."""

    def __init__(self, rt):
        self.rt = rt
        self._bufs: list = []
        self._tables: list = []

    def upload(self, a):
        buf = self.rt.upload(np.ascontiguousarray(a, np.float32))
        self._bufs.append(buf)
        return buf

    def blk(self, a):
        return self.upload(ops.to_blk(np.ascontiguousarray(a, np.float32)))

    def alloc_blk(self, c, h, w):
        buf = ops.alloc_blk(self.rt, c, h, w)
        self._bufs.append(buf)
        return buf

    def alloc(self, *shape):
        buf = self.rt.alloc(int(np.prod(shape)) * 4)
        self._bufs.append(buf)
        return buf

    def table(self, matrix):
        """A resampling table kept across checks until `release_tables`."""
        table = ops.ResampleTable(self.rt, matrix)
        self._tables.append(table)
        return table

    def release_tables(self):
        self.rt.queue.finish()
        for table in self._tables:
            table.release(self.rt)
        self._tables.clear()

    def run(self, launches):
        for launch in (launches if isinstance(launches, list) else [launches]):
            launch.enqueue(self.rt.queue)

    def get(self, buf, *shape):
        return self.rt.download(buf, shape)

    def get_blk(self, buf, c, h, w):
        return ops.from_blk(self.rt.download(buf, (ops.blk_nbytes(c, h, w) // 4,)), c, h, w)

    def done(self):
        self.rt.queue.finish()
        for buf in self._bufs:
            self.rt.free(buf)
        self._bufs.clear()


# ----------------------------------------------------------------------------- kernels
def kernel_checks(rt, sizes=DEFAULT_SIZES, seed: int = 0):
    """Yield one Row per kernel and size."""
    dev = Device(rt)
    rng = np.random.default_rng(seed)

    def rand(*shape, scale=1.0):
        return (rng.standard_normal(shape) * scale).astype(np.float32)

    def row(check, shape, ours, want):
        dev.done()
        return compare(check, shape, ours, want, KERNEL_TOLERANCE)

    seen_levels = set()
    for h, w in sizes:
        H, W = padded_size(h), padded_size(w)
        levels = [(H >> s, W >> s) for s in range(4)]

        # padding rule and crop back (docs/MODEL.md §1)
        x = rand(2, h, w)
        want = ref.pad_input(_t(x))[0][0].numpy()
        out = dev.alloc_blk(2, H, W)
        dev.run(ops.pad_edge_pl_to_blk(rt, dev.upload(x), out, 2, h, w, H, W))
        yield row("pad_edge_pl_to_blk", (2, h, w), dev.get_blk(out, 2, H, W), want)
        out = dev.alloc(2, H, W)
        dev.run(ops.pad_edge_pl(rt, dev.upload(x), out, 2, h, w, H, W))
        yield row("pad_edge_pl", (2, h, w), dev.get(out, 2, H, W), want)
        out = dev.alloc(2, h, w)
        dev.run(ops.crop_pl(rt, dev.upload(want), out, 2, H, W, h, w))
        yield row("crop_pl", (2, H, W), dev.get(out, 2, h, w), x)

        names = [conv.name for conv in CONV_LAYERS]
        for conv in CONV_LAYERS:
            lh, lw = levels[conv.level]
            cin_a, cin_b, cout = conv.cin_a, conv.cin_b, conv.cout
            # a name the architectures run at two shapes (heads.*) says which
            label = f"conv3x3 {conv.name}" + (
                f" ({cout} channels)" if names.count(conv.name) > 1 else "")
            if (label, lh, lw) in seen_levels:
                continue
            seen_levels.add((label, lh, lw))
            a, b = rand(cin_a, lh, lw), (rand(cin_b, lh, lw) if cin_b else None)
            weight, bias = rand(cout, cin_a + cin_b, 3, 3, scale=0.2), rand(cout)
            xin = _t(a) if b is None else torch.cat([_t(a), _t(b)], dim=1)
            want = F.conv2d(xin, torch.from_numpy(weight), torch.from_numpy(bias), padding=1)
            want = (ref.lrelu(want) if conv.lrelu else want)[0].numpy()
            cw = ops.ConvWeights(rt, weight, bias, lw)
            dev._bufs += [cw.weight, cw.bias]
            out = dev.alloc_blk(cout, lh, lw)
            dev.run(ops.conv3x3(rt, dev.blk(a), None if b is None else dev.blk(b), cw, out,
                                cin_a, cin_b, lh, lw, conv.lrelu, label=f"conv3x3 {conv.name}"))
            yield row(label, (cin_a + cin_b, lh, lw), dev.get_blk(out, cout, lh, lw), want)

        # the encoder's 2x2 pool fused into e0.1 (pool only), e1.1, e2.1 (ops.conv3x3 pooled=)
        for conv in CONV_LAYERS:
            if not conv.pool:
                continue
            name, c, store_full = conv.name, conv.cout, conv.store_full
            lh, lw = levels[conv.level]
            a, weight, bias = rand(c, lh, lw), rand(c, c, 3, 3, scale=0.2), rand(c)
            full = ref.lrelu(F.conv2d(_t(a), torch.from_numpy(weight), torch.from_numpy(bias),
                                      padding=1))
            cw = ops.ConvWeights(rt, weight, bias, lw, even=True)
            dev._bufs += [cw.weight, cw.bias]
            out, pooled = dev.alloc_blk(c, lh, lw), dev.alloc_blk(c, lh // 2, lw // 2)
            dev.run(ops.conv3x3(rt, dev.blk(a), None, cw, out, c, 0, lh, lw, True,
                                pooled=pooled, store_full=store_full,
                                label=f"conv3x3 {name} + pool"))
            got_full = dev.get_blk(out, c, lh, lw)
            yield row(f"conv3x3 {name} + pool", (c, lh, lw),
                      dev.get_blk(pooled, c, lh // 2, lw // 2), F.avg_pool2d(full, 2)[0].numpy())
            if store_full:
                yield compare(f"conv3x3 {name} + pool (full)", (c, lh, lw), got_full,
                              full[0].numpy(), KERNEL_TOLERANCE)

        for level in (3, 2):                      # up2(e3), up2(d0)
            lh, lw = levels[level]
            a = rand(64, lh, lw)
            out = dev.alloc_blk(64, 2 * lh, 2 * lw)
            dev.run(ops.upsample_blk(rt, dev.blk(a), out, 64, lh, lw, 2 * lh, 2 * lw))
            yield row("upsample_blk x2", (64, lh, lw), dev.get_blk(out, 64, 2 * lh, 2 * lw),
                      ref.up2(_t(a))[0].numpy())

        # separable resampling by tables (ops.resample_x / resample_y), as the engine runs
        # it: up2 of the decoder heads (22 channels, BLK at H/2) and up8 of the H/8 conf and
        # mapped graph (PL), each against F.interpolate (up8: three times)
        h1, w1 = levels[1]
        h8, w8 = levels[3]
        up2_x, up2_y = dev.table(ops.up_matrix(w1, 2)), dev.table(ops.up_matrix(h1, 2))
        up8_x, up8_y = dev.table(ops.up_matrix(w8, 8)), dev.table(ops.up_matrix(h8, 8))
        heads = rand(22, h1, w1, scale=2.0)            # guide G (0..19) and mu logits (20, 21)
        heads_up = ref.up2(_t(heads))
        rows = dev.alloc(22, h1, W)
        dev.run(ops.resample_x(rt, dev.blk(heads), rows, up2_x, 22, h1, w1, src_blk=True))
        g_rows = dev.get(rows, 22, h1, W)
        got = {}
        for first, step in ((20, 1), (9, 10)):         # mu logits; the GLR bias (9, 19)
            out = dev.alloc(2, H, W)
            dev.run(ops.resample_y(rt, rows, out, up2_y, 2, h1, W, first=first, step=step))
            got[first, step] = dev.get(out, 2, H, W)
        yield row("resample_x_blk up2 (x step)", (22, h1, w1), g_rows,
                  _interpolate(_t(heads), h1, W)[0].numpy())
        for (first, step), out in got.items():
            channels = [first, first + step]
            yield compare(f"resample_y up2 (channels {channels[0]}, {channels[1]})",
                          (22, h1, w1), out, heads_up[0, channels].numpy(), KERNEL_TOLERANCE)

        conf = torch.sigmoid(_t(rand(1, h8, w8)))
        mapped = np.abs(rand(18, h8, w8, scale=0.5))
        rows_of = {}
        for name, a in (("conf", conf[0].numpy()), ("mapped", mapped)):
            c = a.shape[0]
            rows = dev.alloc(c, h8, W)
            dev.run(ops.resample_x(rt, dev.upload(a), rows, up8_x, c, h8, w8))
            rows_of[name] = dev.get(rows, c, h8, W)
        out = dev.alloc(18, H, W)
        dev.run(ops.resample_y(rt, dev.upload(rows_of["mapped"]), out, up8_y, 18, h8, W))
        mapped_up = ref.up8(_t(mapped))
        yield row("resample_y up8", (18, h8, w8), dev.get(out, 18, H, W), mapped_up[0].numpy())
        # the x step alone against up8 along x (torch: three x2 steps along x only)
        want = _interpolate(_interpolate(_interpolate(_t(mapped), h8, 2 * w8), h8, 4 * w8), h8, W)
        yield compare("resample_x_pl up8 (x step)", (18, h8, w8), rows_of["mapped"],
                      want[0].numpy(), KERNEL_TOLERANCE)
        conf_up = ref.up8(conf)
        mapped_up = mapped_up.reshape(1, 2, 9, H, W)

        # full-resolution graph and GLR kernels; the guide read as x-resampled rows through
        # the up2 y table (g_rows=), conf and mapped through the up8 y table (rows=)
        taps, bias = ref.split_guide(heads_up[:, :20])
        kernel = taps.softmax(dim=2)
        out = dev.alloc(2, 9, H, W)
        dev.run(ops.stencil_softmax(rt, dev.upload(g_rows), out, 10, H, W, g_rows=(up2_y, h1)))
        yield row("stencil_softmax (guide rows)", (20, H, W), dev.get(out, 2, 9, H, W),
                  kernel[0].numpy())
        G = heads_up[0, :20].numpy()
        out = dev.alloc(2, 9, H, W)
        dev.run(ops.stencil_softmax(rt, dev.upload(G), out, 10, H, W))
        yield row("stencil_softmax", (20, H, W), dev.get(out, 2, 9, H, W), kernel[0].numpy())

        m = heads_up[0, 20:].numpy()
        out = dev.alloc(2, H, W)
        dev.run(ops.sigmoid_pl(rt, dev.upload(m), out, m.size))
        mu = torch.sigmoid(heads_up[:, 20:])
        yield row("sigmoid_pl", (2, H, W), dev.get(out, 2, H, W), mu[0].numpy())

        # GLRUN / giga-tof GLR: 5 launches (GPU path) and glr_fused (CPU path), the bias
        # from 2 planes as the engine gives it (bias_group 1, offset 0)
        x0 = rand(2, H, W)
        want = ref.glr_release(_t(x0), kernel, mu, bias, 5, 0.1)[0].numpy()
        bufs = [dev.upload(a) for a in (x0, mu[0].numpy(), kernel[0].numpy(), bias[0].numpy())]
        ping, out = [dev.alloc(2, H, W), dev.alloc(2, H, W)], dev.alloc(2, H, W)
        seq, src = [], bufs[0]
        for i in range(5):
            dst = out if i == 4 else ping[i % 2]
            seq.append(ops.glr_iteration(rt, src, *bufs, dst, H, W, 0.1, i == 4,
                                         bias_group=1, bias_offset=0))
            src = dst
        dev.run(seq)
        yield row("glr_iteration x5 + bias", (2, H, W), dev.get(out, 2, H, W), want)
        bufs = [dev.upload(a) for a in (x0, mu[0].numpy(), kernel[0].numpy(), bias[0].numpy())]
        out, scratch = dev.alloc(2, H, W), dev.alloc(ops.glr_fused_scratch_nbytes(H, W, 5) // 4)
        dev.run(ops.glr_fused(rt, *bufs, out, scratch, H, W, 0.1, 5, bias_group=1,
                              bias_offset=0))
        yield row("glr_fused (5 iterations + bias)", (2, H, W), dev.get(out, 2, H, W), want)

        # giga-tof / giga-tof-paper fusion, inputs as the engine gives them (rows) and at
        # full resolution
        full_in = (G, conf_up[0].numpy(), mapped_up[0].reshape(18, H, W).numpy())
        rows_in = (g_rows, rows_of["conf"], rows_of["mapped"])
        want = ref.fuse_release(taps, conf_up, mapped_up)[0].numpy()
        for label, inputs, tables in (("fuse_release (rows)", rows_in, ((up8_y, h8), (up2_y, h1))),
                                      ("fuse_release", full_in, (None, None))):
            out = dev.alloc(2, 9, H, W)
            dev.run(ops.fuse_release(rt, *[dev.upload(a) for a in inputs], out, H, W,
                                     rows=tables[0], g_rows=tables[1]))
            yield row(label, (2, 9, H, W), dev.get(out, 2, 9, H, W), want)

        w_ref = ref.fuse_paper(taps, conf_up, mapped_up)
        l0_ref = 10.0 * torch.sigmoid(bias)
        for label, inputs, tables in (("fuse_paper (rows)", rows_in, ((up8_y, h8), (up2_y, h1))),
                                      ("fuse_paper", full_in, (None, None))):
            weights, degree, lambda0 = dev.alloc(2, 9, H, W), dev.alloc(2, H, W), dev.alloc(2, H, W)
            dev.run(ops.fuse_paper(rt, *[dev.upload(a) for a in inputs], weights, degree, lambda0,
                                   H, W, 10.0, rows=tables[0], g_rows=tables[1]))
            w_got, d_got, l0_got = (dev.get(weights, 2, 9, H, W), dev.get(degree, 2, H, W),
                                    dev.get(lambda0, 2, H, W))
            dev.done()
            yield compare(f"{label} weights", (2, 9, H, W), w_got, w_ref[0].numpy(),
                          KERNEL_TOLERANCE)
            yield compare(f"{label} degree", (2, H, W), d_got, w_ref.sum(dim=2)[0].numpy(),
                          KERNEL_TOLERANCE)
            yield compare(f"{label} lambda0", (2, H, W), l0_got, l0_ref[0].numpy(),
                          KERNEL_TOLERANCE)

        # the paper's GLR stages: per-iteration launches + paper_lambda (GPU path) and the
        # banded paper_glr_fused (CPU path)
        y = rand(2, H, W)
        wt = np.abs(rand(2, 9, H, W, scale=0.3))
        l0 = (10 * torch.sigmoid(_t(rand(2, H, W)))).numpy()[0]
        lam = np.array([[0.3, -0.7]], np.float32)
        want = ref.glr_paper(_t(y), _t(wt), _t(l0), torch.from_numpy(lam), 3, 10.0)[0].numpy()
        for label, banded in (("paper_glr_iteration + paper_lambda (3 + 3 iterations)", False),
                              ("paper_glr_fused + paper_lambda (3 + 3 iterations)", True)):
            band = (dev.alloc(ops.paper_glr_fused_scratch_nbytes(H, W, 3) // 4) if banded
                    else None)
            out = dev.alloc(2, H, W)
            dev.run(ops.paper_glr(rt, dev.upload(y), dev.upload(wt), dev.upload(wt.sum(axis=1)),
                                  dev.upload(l0), lam, out, H, W, 3, 10.0,
                                  [dev.alloc(2, H, W) for _ in range(3)], band))
            yield row(label, (2, H, W), dev.get(out, 2, H, W), want)
        dev.release_tables()

        # GIGA kernels at H/8 (kernels/giga.cl, wrappers giga_tof_cl.giga_ops)
        yield from giga_checks(rt, h8, w8, rand)

        # ToF kernels of Engine.denoise (kernels/tof.cl) against giga_tof_cl.tof (numpy)
        yield from tof_checks(rt, h, w, rand, rng)


def _circular(check, shape, ours, want, period) -> Row:
    """Values on a circle of `period` (phase, wrapped depth): 2 pi - tiny and tiny are
    neighbours. Error relative to the period."""
    d = np.abs(np.asarray(ours, np.float64) - np.asarray(want, np.float64)) % period
    err = float(np.minimum(d, period - d).max())
    rel = err / period
    return Row(check, _shape(shape), err, rel, KERNEL_TOLERANCE, rel <= KERNEL_TOLERANCE)


def tof_checks(rt, h, w, rand, rng):
    iq = (300 * rand(3, 2, h, w)).astype(np.float32)
    for companding in ("sqrt", "none"):
        net = tof_ops.to_network(rt, iq, 0.002, companding)
        yield compare(f"to_network ({companding})", iq.shape, net,
                      tof.to_network(iq, 0.002, companding), KERNEL_TOLERANCE)
        yield compare(f"from_network ({companding})", iq.shape,
                      tof_ops.from_network(rt, net, 0.002, companding),
                      tof.from_network(net, 0.002, companding), KERNEL_TOLERANCE)
    freqs = tof.PRESETS["dvtof"].frequencies_hz
    phase, depth, amplitude = tof_ops.iq_to_phase_depth_amplitude(rt, iq, freqs)
    want = [tof.iq_to_phase_depth_amplitude(iq[k, 0], iq[k, 1], f) for k, f in enumerate(freqs)]
    yield _circular("iq_to_phase_depth_amplitude phase", iq.shape, phase,
                    np.stack([p for p, _, _ in want]), 2 * np.pi)
    for k, f in enumerate(freqs):
        yield _circular(f"iq_to_phase_depth_amplitude depth f{k}", iq.shape[1:], depth[k],
                        want[k][1], tof.C_LIGHT / (2 * f))
    yield compare("iq_to_phase_depth_amplitude amplitude", iq.shape, amplitude,
                  np.stack([a for _, _, a in want]), KERNEL_TOLERANCE)

    # unwrapping: I/Q of depths across the whole range (well inside a candidate's basin,
    # so both sides pick the same wrap counts) and of random I/Q (confidence, validity)
    true_depth = rng.uniform(0.2, 9.8, (h, w))
    amp = rng.uniform(20, 500, (h, w))
    scene = np.stack([np.stack(tof.depth_amplitude_to_iq(true_depth, amp, f)) for f in freqs])
    for label, x in (("scene", scene.astype(np.float32)), ("random", iq)):
        d_got, c_got, v_got = tof_ops.unwrap_iq(rt, x, freqs)
        pa = [tof.iq_to_phase_depth_amplitude(x[k, 0], x[k, 1], f) for k, f in enumerate(freqs)]
        d_want, c_want, v_want = tof.unwrap(np.stack([p for p, _, _ in pa]),
                                            np.stack([a for _, _, a in pa]), freqs)
        if label == "scene":
            yield compare("phase_unwrap_iq depth (scene)", x.shape, d_got, d_want,
                          KERNEL_TOLERANCE)
        yield compare(f"phase_unwrap_iq confidence ({label})", x.shape, c_got, c_want,
                      KERNEL_TOLERANCE)
        yield compare(f"phase_unwrap_iq valid ({label})", x.shape, v_got, v_want,
                      KERNEL_TOLERANCE)


# Numpy forms of the GIGA ops through their engine launches (ops.run_numpy); the tests
# of giga_tof_cl.giga_ops call these too. vw forces giga.cl's vector width.
def giga_project(rt, e3, weight, bias, vw=None):
    """e3 (64, h, w), W [64, 64] ([out, in]), b [64] -> (64, h, w)."""
    _, h, w = e3.shape
    return ops.run_numpy(
        rt, lambda e, wt, b, out: giga_ops.project(rt, e, wt, b, out, h, w, vw),
        [ops.to_blk(e3), giga_ops.project_weight(weight), bias], [(64, h, w)])[0]


def giga_attention(rt, q, k, conf_weight, conf_bias, self_loop, vw=None):
    """q, k (64, h, w), La [1, 49], ba [1] -> (attn (49, h, w), conf (1, h, w))."""
    _, h, w = q.shape
    return tuple(ops.run_numpy(
        rt, lambda qb, kb, lw, lb, attn, conf, kpad: giga_ops.attention(
            rt, qb, kb, kpad, lw, lb, attn, conf, h, w, self_loop, vw),
        [q, k, conf_weight, conf_bias], [(49, h, w), (1, h, w)],
        [giga_ops.attention_scratch_nbytes(h, w, vw)]))


def giga_reference_graph_softmax(rt, r):
    """R (18, h, w) -> W (18, h, w), softmax over each component's 9 taps."""
    _, h, w = r.shape
    return ops.run_numpy(rt, lambda rb, wc: giga_ops.reference_graph_softmax(rt, rb, wc, h, w),
                         [ops.to_blk(r)], [(18, h, w)])[0]


def giga_mapped_graph(rt, attn, wc, form, vw=None):
    """attn (49, h, w) (a' for giga-tof, a for giga-tof-paper), W (18, h, w) -> mapped
    (18, h, w)."""
    _, h, w = attn.shape
    return ops.run_numpy(
        rt, lambda ab, wb, out, pe, qe: giga_ops.mapped_graph(rt, ab, wb, pe, qe, out, h, w,
                                                              form, vw),
        [attn, wc], [(18, h, w)], giga_ops.mapped_graph_scratch_nbytes(h, w, vw))[0]


def giga_checks(rt, h, w, rand):
    e3 = rand(64, h, w)
    lin = torch.nn.Linear(64, 64)
    with torch.no_grad():
        lin.weight.copy_(torch.from_numpy(rand(64, 64, scale=0.125)))
        lin.bias.copy_(torch.from_numpy(rand(64)))
    want = ref.linear_per_pixel(lin, _t(e3)).detach()[0].numpy()
    got = giga_project(rt, e3, lin.weight.detach().numpy(), lin.bias.detach().numpy())
    yield compare("project", (64, h, w), got, want, KERNEL_TOLERANCE)

    q, k = rand(64, h, w), rand(64, h, w)
    conf_w, conf_b = rand(1, 49, scale=0.2), rand(1)
    logits = ref.attention_logits(_t(q), _t(k), 7)
    a = logits.softmax(dim=1)
    conf = torch.sigmoid(torch.einsum("oj,bjhw->bohw", torch.from_numpy(conf_w), logits)
                         + torch.from_numpy(conf_b).view(1, 1, 1, 1))
    for self_loop in (True, False):
        a_want = a.clone()
        if self_loop:
            a_want[:, 24] += 1
        attn, c = giga_attention(rt, q, k, conf_w, conf_b, self_loop)
        name = "attention" + (" + self-loop" if self_loop else "")
        yield compare(f"{name} (after pad_x)", (64, h, w), attn, a_want[0].numpy(),
                      KERNEL_TOLERANCE)
        yield compare(f"{name} conf", (64, h, w), c, conf[0].numpy(), KERNEL_TOLERANCE)

    r = rand(18, h, w, scale=2.0)
    wc = ref.stack_components(_t(r)).softmax(dim=2)
    yield compare("reference_graph_softmax", (18, h, w),
                  giga_reference_graph_softmax(rt, r), wc[0].reshape(18, h, w).numpy(),
                  KERNEL_TOLERANCE)

    for form in giga_ops.FORMS:
        want = graph.sparse_mapped_graph(a, wc, form)[0].reshape(18, h, w).numpy()
        attn = a.clone()
        if form == "giga-tof":
            attn[:, 24] += 1
        got = giga_mapped_graph(rt, attn[0].numpy(), wc[0].reshape(18, h, w).numpy(), form)
        yield compare(f"mapped_graph {form} (after graph_tables)", (49, h, w), got,
                      want, KERNEL_TOLERANCE)


# ----------------------------------------------------------------------------- end to end
def random_model(architecture: str, seed: int = 0):
    torch.manual_seed(seed)
    model = ref.build_model(architecture).eval()
    if architecture == "giga-tof-paper":
        with torch.no_grad():
            model.glr.lam.copy_(torch.tensor([[0.4, -0.6]]))
    return model


def end_to_end(rt, model_path, label: str, sizes, seed: int = 0):
    """Engine vs TorchEngine on the same file over a stream (3 frames for GIGA forms)."""
    from giga_tof_train.torch_engine import TorchEngine

    from giga_tof_cl.engine import Engine

    rng = np.random.default_rng(seed)
    with Engine(model_path, device=rt) as engine, TorchEngine(model_path) as reference:
        frames = STREAM_FRAMES if engine.streaming else 1
        for h, w in sizes:
            engine.reset()
            reference.reset()
            for t in range(frames):
                x = (0.5 * rng.standard_normal((2, h, w))).astype(np.float32)
                yield compare(f"end to end {label}" + (f" frame {t}" if frames > 1 else ""),
                              (2, h, w), engine.denoise_iq(x), reference.denoise_iq(x),
                              END_TO_END_TOLERANCE)


def validate(rt, models=(), sizes=DEFAULT_SIZES, workdir=None, seed: int = 0, kernels=True):
    """All rows: kernels, each architecture with random weights, each shipped model and
    each model in `models`. `workdir` holds the random models' files (a temp dir if None)."""
    import tempfile
    from pathlib import Path

    from giga_tof_cl.modelfile import resolve_model

    if kernels:
        yield from kernel_checks(rt, sizes, seed)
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
