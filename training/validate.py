"""`giga-tof validate`: every engine kernel against its torch (or numpy) counterpart on the
same seeded inputs, then every architecture end to end, as a table of rows.

Kernels run at the sizes the network runs them at, for each given input size (its padded
size and the three lower levels), so a list of sizes that holds a non-multiple of 8 and
the smallest legal input (1 x 1, padded to 8 x 8, H/8 = 1 x 1) covers both. End to end:
each architecture with random (seeded) weights, then each shipped or given model file;
the GIGA forms over a 3-frame stream (the engine's cached reference state against the
reference's recomputation).

Tolerances (float32): per kernel max|ours - ref| <= 1e-5 max|ref|; end to end <= 1e-4.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F

from giga_tof_cl import giga_ops, ops, tof, tof_ops
from giga_tof_cl.modelfile import ARCHITECTURES, default_metadata, save_model, shipped_models
from giga_tof_cl.padding import padded_size
from giga_tof_train import graph
from giga_tof_train import models as ref

KERNEL_TOLERANCE = 1e-5
END_TO_END_TOLERANCE = 1e-4
DEFAULT_SIZES = ((1, 1), (17, 30), (24, 40), (240, 320))    # (H, W)
STREAM_FRAMES = 3

# (name, cin_a, cin_b, cout, level, lrelu): every conv the engine runs (MODEL.md §2, §4.1)
CONV_LAYERS = [
    ("e0.0", 2, 0, 16, 0, True), ("e0.1", 16, 0, 16, 0, True),
    ("e1.0", 16, 0, 32, 1, True), ("e1.1", 32, 0, 32, 1, True),
    ("e2.0", 32, 0, 64, 2, True), ("e2.1", 64, 0, 64, 2, True),
    ("e3.0", 64, 0, 64, 3, True), ("e3.1", 64, 0, 64, 3, True),
    ("d0.0", 64, 64, 64, 2, True), ("d0.1", 64, 0, 64, 2, True),
    ("guide.0", 64, 32, 20, 1, True), ("guide.1", 20, 0, 20, 1, False),
    # glrun / giga-tof run guide and mu heads as one pair (giga_tof_cl.network.decoder_heads)
    ("heads.0", 64, 32, 22, 1, True), ("heads.1", 22, 0, 22, 1, False),
    ("ref_graph.0", 64, 0, 18, 3, True), ("ref_graph.1", 18, 0, 18, 3, False),
]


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


class Device:
    """Numpy in, numpy out around the op wrappers; frees its buffers after each check."""

    def __init__(self, rt):
        self.rt = rt
        self._bufs: list = []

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

        # padding rule and crop back (MODEL.md §1)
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

        for name, cin_a, cin_b, cout, level, lrelu in CONV_LAYERS:
            lh, lw = levels[level]
            if (name, lh, lw) in seen_levels:
                continue
            seen_levels.add((name, lh, lw))
            a, b = rand(cin_a, lh, lw), (rand(cin_b, lh, lw) if cin_b else None)
            weight, bias = rand(cout, cin_a + cin_b, 3, 3, scale=0.2), rand(cout)
            xin = _t(a) if b is None else torch.cat([_t(a), _t(b)], dim=1)
            want = F.conv2d(xin, torch.from_numpy(weight), torch.from_numpy(bias), padding=1)
            want = (ref.lrelu(want) if lrelu else want)[0].numpy()
            cw = ops.ConvWeights(rt, weight, bias, lw)
            dev._bufs += [cw.weight, cw.bias]
            out = dev.alloc_blk(cout, lh, lw)
            dev.run(ops.conv3x3(rt, dev.blk(a), None if b is None else dev.blk(b), cw, out,
                                cin_a, cin_b, lh, lw, lrelu))
            yield row(f"conv3x3 {name}", (cin_a + cin_b, lh, lw), dev.get_blk(out, cout, lh, lw),
                      want)

        for level, c in ((0, 16), (1, 32), (2, 64)):
            lh, lw = levels[level]
            a = rand(c, lh, lw)
            out = dev.alloc_blk(c, lh // 2, lw // 2)
            dev.run(ops.avgpool2_blk(rt, dev.blk(a), out, c, lh, lw))
            yield row("avgpool2_blk", (c, lh, lw), dev.get_blk(out, c, lh // 2, lw // 2),
                      F.avg_pool2d(_t(a), 2)[0].numpy())

        for level in (3, 2):                      # up2(e3), up2(d0)
            lh, lw = levels[level]
            a = rand(64, lh, lw)
            out = dev.alloc_blk(64, 2 * lh, 2 * lw)
            dev.run(ops.upsample_blk(rt, dev.blk(a), out, 64, lh, lw, 2 * lh, 2 * lw))
            yield row("upsample_blk x2", (64, lh, lw), dev.get_blk(out, 64, 2 * lh, 2 * lw),
                      ref.up2(_t(a))[0].numpy())

        lh, lw = levels[1]
        for c, factor in ((20, 2), (2, 4)):
            a = rand(c, lh, lw)
            out = dev.alloc(c, factor * lh, factor * lw)
            dev.run(ops.upsample_pl(rt, dev.upload(a), out, c, lh, lw, factor * lh, factor * lw))
            want = F.interpolate(_t(a), scale_factor=factor, mode="bilinear", align_corners=True)
            yield row(f"upsample_pl x{factor}", (c, lh, lw),
                      dev.get(out, c, factor * lh, factor * lw), want[0].numpy())

        h8, w8 = levels[3]
        a = rand(18, h8, w8)
        out = dev.alloc(18, H, W)
        dev.run(ops.up8_pl(rt, dev.upload(a), dev.alloc(18, 2 * h8, 2 * w8),
                           dev.alloc(18, 4 * h8, 4 * w8), out, 18, h8, w8))
        yield row("up8 (upsample_pl x2 three times)", (18, h8, w8), dev.get(out, 18, H, W),
                  ref.up8(_t(a))[0].numpy())

        a = rand(20, lh, lw)
        blk, back = dev.alloc_blk(20, lh, lw), dev.alloc(20, lh, lw)
        dev.run([ops.pl_to_blk(rt, dev.upload(a), blk, 20, lh, lw),
                 ops.blk_to_pl(rt, blk, back, 20, lh, lw)])
        yield row("pl_to_blk + blk_to_pl", (20, lh, lw), dev.get(back, 20, lh, lw), a)

        # full-resolution graph and GLR kernels
        G = rand(20, H, W, scale=2.0)
        taps, bias = ref.split_guide(_t(G))
        kernel = taps.softmax(dim=2)
        out = dev.alloc(2, 9, H, W)
        dev.run(ops.stencil_softmax(rt, dev.upload(G), out, 10, H, W))
        yield row("stencil_softmax", (20, H, W), dev.get(out, 2, 9, H, W), kernel[0].numpy())

        m = rand(2, H, W, scale=3.0)
        out = dev.alloc(2, H, W)
        dev.run(ops.sigmoid_pl(rt, dev.upload(m), out, m.size))
        mu = torch.sigmoid(_t(m))
        yield row("sigmoid_pl", (2, H, W), dev.get(out, 2, H, W), mu[0].numpy())

        x0 = rand(2, H, W)
        bufs = [dev.upload(a) for a in (x0, mu[0].numpy(), kernel[0].numpy(), G)]
        ping, out = [dev.alloc(2, H, W), dev.alloc(2, H, W)], dev.alloc(2, H, W)
        seq, src = [], bufs[0]
        for i in range(5):
            dst = out if i == 4 else ping[i % 2]
            seq.append(ops.glr_iteration(rt, src, bufs[0], bufs[1], bufs[2], bufs[3], dst, H, W,
                                         0.1, i == 4))
            src = dst
        dev.run(seq)
        want = ref.glr_release(_t(x0), kernel, mu, bias, 5, 0.1)
        yield row("glr_iteration x5 + bias", (2, H, W), dev.get(out, 2, H, W), want[0].numpy())

        conf = torch.sigmoid(_t(rand(1, H, W)))
        mapped = np.abs(rand(2, 9, H, W, scale=0.5))
        out = dev.alloc(2, 9, H, W)
        dev.run(ops.fuse_release(rt, dev.upload(G), dev.upload(conf[0].numpy()),
                                 dev.upload(mapped), out, H, W))
        yield row("fuse_release", (2, 9, H, W), dev.get(out, 2, 9, H, W),
                  ref.fuse_release(taps, conf, _t(mapped))[0].numpy())

        weights, degree, lambda0 = dev.alloc(2, 9, H, W), dev.alloc(2, H, W), dev.alloc(2, H, W)
        dev.run(ops.fuse_paper(rt, dev.upload(G), dev.upload(conf[0].numpy()), dev.upload(mapped),
                               weights, degree, lambda0, H, W, 10.0))
        w_ref = ref.fuse_paper(taps, conf, _t(mapped))
        l0_ref = 10.0 * torch.sigmoid(bias)
        w_got, d_got, l0_got = (dev.get(weights, 2, 9, H, W), dev.get(degree, 2, H, W),
                                dev.get(lambda0, 2, H, W))
        dev.done()
        yield compare("fuse_paper weights", (2, 9, H, W), w_got, w_ref[0].numpy(), KERNEL_TOLERANCE)
        yield compare("fuse_paper degree", (2, H, W), d_got, w_ref.sum(dim=2)[0].numpy(),
                      KERNEL_TOLERANCE)
        yield compare("fuse_paper lambda0", (2, H, W), l0_got, l0_ref[0].numpy(), KERNEL_TOLERANCE)

        y = rand(2, H, W)
        wt = np.abs(rand(2, 9, H, W, scale=0.3))
        l0 = (10 * torch.sigmoid(_t(rand(2, H, W)))).numpy()[0]
        lam = np.array([[0.3, -0.7]], np.float32)
        out = dev.alloc(2, H, W)
        dev.run(ops.paper_glr(rt, dev.upload(y), dev.upload(wt), dev.upload(wt.sum(axis=1)),
                              dev.upload(l0), lam, out, H, W, 3, 10.0,
                              [dev.alloc(2, H, W) for _ in range(3)]))
        want = ref.glr_paper(_t(y), _t(wt), _t(l0), torch.from_numpy(lam), 3, 10.0)
        yield row("paper_glr (lambda + iterations)", (2, H, W), dev.get(out, 2, H, W),
                  want[0].numpy())

        # GIGA kernels at H/8 (kernels/giga.cl, wrappers giga_tof_cl.giga_ops)
        yield from giga_checks(rt, h8, w8, rand)

        # ToF network-space conversion and phase (kernels/tof.cl) against numpy
        iq = (300 * rand(3, 2, h, w)).astype(np.float32)
        net = tof_ops.to_network(rt, iq, 0.002, "sqrt")
        yield compare("tof to_network", iq.shape, net, tof.to_network(iq, 0.002, "sqrt"),
                      KERNEL_TOLERANCE)
        yield compare("tof from_network", iq.shape, tof_ops.from_network(rt, net, 0.002, "sqrt"),
                      tof.from_network(net, 0.002, "sqrt"), KERNEL_TOLERANCE)
        freqs = tof.PRESETS["dvtof"].frequencies_hz
        phase, depth, amplitude = tof_ops.iq_to_phase_depth_amplitude(rt, iq, freqs)
        want = [tof.iq_to_phase_depth_amplitude(iq[k, 0], iq[k, 1], f) for k, f in enumerate(freqs)]
        # phases compare on the circle: 2 pi - tiny and tiny are neighbours
        d = np.abs(phase.astype(np.float64) - np.stack([p for p, _, _ in want]))
        err = float(np.minimum(d, 2 * np.pi - d).max())
        rel = err / (2 * np.pi)
        yield Row("tof phase (circular)", _shape(iq.shape), err, rel, KERNEL_TOLERANCE,
                  rel <= KERNEL_TOLERANCE)
        yield compare("tof amplitude", iq.shape, amplitude, np.stack([a for _, _, a in want]),
                      KERNEL_TOLERANCE)


def giga_checks(rt, h, w, rand):
    e3 = rand(64, h, w)
    lin = torch.nn.Linear(64, 64)
    with torch.no_grad():
        lin.weight.copy_(torch.from_numpy(rand(64, 64, scale=0.125)))
        lin.bias.copy_(torch.from_numpy(rand(64)))
    want = ref.linear_per_pixel(lin, _t(e3)).detach()[0].numpy()
    got = giga_ops.project_np(rt, e3, lin.weight.detach().numpy(), lin.bias.detach().numpy())
    yield compare("giga project", (64, h, w), got, want, KERNEL_TOLERANCE)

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
        attn, c = giga_ops.attention_np(rt, q, k, conf_w, conf_b, self_loop)
        name = "giga attention" + (" + self-loop" if self_loop else "")
        yield compare(name, (64, h, w), attn, a_want[0].numpy(), KERNEL_TOLERANCE)
        yield compare(name + " conf", (64, h, w), c, conf[0].numpy(), KERNEL_TOLERANCE)

    r = rand(18, h, w, scale=2.0)
    wc = ref.stack_components(_t(r)).softmax(dim=2)
    yield compare("giga reference_graph_softmax", (18, h, w),
                  giga_ops.reference_graph_softmax_np(rt, r), wc[0].reshape(18, h, w).numpy(),
                  KERNEL_TOLERANCE)

    for form, arch in (("release", "giga-tof"), ("paper", "giga-tof-paper")):
        want = graph.sparse_mapped_graph(a, wc, form)[0].reshape(18, h, w).numpy()
        attn = a.clone()
        if form == "release":
            attn[:, 24] += 1
        got = giga_ops.mapped_graph_np(rt, attn[0].numpy(), wc[0].reshape(18, h, w).numpy(), arch)
        yield compare(f"giga mapped_graph ({form})", (49, h, w), got, want, KERNEL_TOLERANCE)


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
    from giga_tof_cl.engine import Engine
    from giga_tof_train.torch_engine import TorchEngine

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
    given = [resolve_model(m) for m in models]
    for path in [resolve_model(n) for n in shipped_models()] + given:
        yield from end_to_end(rt, path, path.stem, sizes, seed)
