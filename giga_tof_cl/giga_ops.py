"""Wrappers for the GIGA-ToF kernels at H/8 (`kernels/giga.cl`; MODEL.md §4.1-§4.3, §5).

h, w are the H/8 feature size. Tensors are float32 cl.Buffers in the engine layouts
(docs: PREAMBLE "Engine tensor layouts"): BLK = `[ceil(C/16)][h+2][w+2][16]` with a zero
border, PL = `[C][h][w]`. Each buffer wrapper enqueues one kernel on `rt.queue` and returns
its cl.Event (profiling is enabled on the runtime's queue); nothing waits.

    project(rt, e3_blk, weight, bias, out, h, w)
        e3_blk  BLK, 64 channels (e3 of frame t or t-1)
        weight  [64, 64] (W stored [out, in]), bias [64]
        out     PL [64][h][w]          y = W x + b per pixel (q = Lq e3(t), k = Lk e3(t-1))

    attention(rt, q, k, conf_weight, conf_bias, attn, conf, h, w, self_loop)
        q, k        PL [64][h][w]
        conf_weight [1, 49] (La), conf_bias [1] (ba)
        attn        PL [49][h][w]   a(m, j), + 1 at j = 24 when self_loop (release form)
        conf        PL [1][h][w]    sigmoid(La l(m, :) + ba)

    reference_graph_softmax(rt, r_blk, wc, h, w)
        r_blk   BLK, 18 channels (R = conv(lrelu(conv(e3(t-1)))))
        wc      PL [18][h][w]   W_c = softmax over taps of R[9c : 9c+9]

    mapped_graph(rt, attn, wc, mapped, h, w, form)
        attn    PL [49][h][w]: a' (with self-loop) for form 'giga-tof', a for 'giga-tof-paper'
        wc      PL [18][h][w] (reference_graph_softmax's output)
        mapped  PL [18][h][w]: mapped_c(m, d) at channel 9c + d
        form    'giga-tof' (P Q_c P^T) or 'giga-tof-paper' (A (W_c + I) A^T, eq. (5))

Each op also has a `<op>_launch(...)` form with the same arguments returning a
`giga_tof_cl.ops.Launch` (own kernel, arguments set once, (flops, bytes) for the profiler):
build once per size, `.enqueue(rt.queue)` every frame.

The `*_np` forms take and return planar numpy arrays ((C, h, w) float32), upload, run
and download: for tests and `giga-tof validate`, not for the frame loop.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from giga_tof_cl.errors import InputError

KERNEL_FILE = "giga.cl"
FEATURES = 64     # e3 channels, q/k channels
WINDOW = 49       # 7 x 7 attention window, j = 7(dy+3) + (dx+3)
TAPS = 9          # 3 x 3 graph stencil, d = 3(dy+1) + (dx+1)
GRAPH_CHANNELS = 2 * TAPS  # W_c and mapped_c for c = I, Q
FORMS = ("giga-tof", "giga-tof-paper")

# One work-item per H/8 pixel, x as dimension 0. 8 x 4 tiles 30x40 and 53x64 with
# little waste; global sizes are rounded up (kernels bounds-check).
LOCAL_SIZE = (8, 4)
FLOAT = 4


def _global_size(h: int, w: int) -> tuple[int, int]:
    return (-(-w // LOCAL_SIZE[0]) * LOCAL_SIZE[0], -(-h // LOCAL_SIZE[1]) * LOCAL_SIZE[1])


def blk_floats(channels: int, h: int, w: int) -> int:
    """Number of floats in a BLK tensor of `channels` channels at h x w."""
    return -(-channels // 16) * (h + 2) * (w + 2) * 16


def _check_size(h: int, w: int) -> None:
    if int(h) < 1 or int(w) < 1:
        raise InputError(f"GIGA feature size must be at least 1x1, got {h}x{w}")


def _check_buffer(buf, floats: int, name: str) -> None:
    if buf.size < floats * FLOAT:
        raise InputError(f"{name} buffer holds {buf.size} bytes, needs {floats * FLOAT}")


def _hw(h: int, w: int):
    return np.int32(h), np.int32(w)


# -- buffer forms (the engine's frame loop) ----------------------------------------------
# Each op is described once by a _Call (kernel, defines, arguments, work); `op(...)`
# enqueues it now on the shared kernel, `op_launch(...)` returns a giga_tof_cl.ops.Launch
# (a kernel of its own, arguments set once) for a network that enqueues every frame.

@dataclass
class _Call:
    name: str
    defines: dict
    args: tuple
    h: int
    w: int
    work: tuple  # (flops, bytes) for the profiler

    def enqueue(self, rt):
        k = rt.kernel(KERNEL_FILE, self.name, self.defines)
        return k(rt.queue, _global_size(self.h, self.w), LOCAL_SIZE, *self.args, work=self.work)

    def launch(self, rt):
        from giga_tof_cl.ops import Launch

        k = rt.new_kernel(KERNEL_FILE, self.name, self.defines)
        k.set_args(*self.args)
        return Launch(k, _global_size(self.h, self.w), LOCAL_SIZE, self.work)


def _project_call(e3_blk, weight, bias, out, h, w) -> _Call:
    _check_size(h, w)
    _check_buffer(e3_blk, blk_floats(FEATURES, h, w), "e3")
    _check_buffer(weight, FEATURES * FEATURES, "projection weight")
    _check_buffer(bias, FEATURES, "projection bias")
    _check_buffer(out, FEATURES * h * w, "projection output")
    return _Call("giga_project", {}, (e3_blk, weight, bias, out, *_hw(h, w)), h, w,
                 (2 * FEATURES * FEATURES * h * w, FLOAT * (2 * FEATURES * h * w + FEATURES**2)))


def _attention_call(q, k, conf_weight, conf_bias, attn, conf, h, w, self_loop) -> _Call:
    _check_size(h, w)
    for buf, name in ((q, "q"), (k, "k")):
        _check_buffer(buf, FEATURES * h * w, name)
    _check_buffer(conf_weight, WINDOW, "confidence weight")
    _check_buffer(conf_bias, 1, "confidence bias")
    _check_buffer(attn, WINDOW * h * w, "attention output")
    _check_buffer(conf, h * w, "confidence output")
    return _Call("giga_attention", {"SELF_LOOP": int(bool(self_loop))},
                 (q, k, conf_weight, conf_bias, attn, conf, *_hw(h, w)), h, w,
                 (2 * WINDOW * (FEATURES + 3) * h * w, FLOAT * (2 * FEATURES + WINDOW + 1) * h * w))


def _reference_graph_softmax_call(r_blk, wc, h, w) -> _Call:
    _check_size(h, w)
    _check_buffer(r_blk, blk_floats(GRAPH_CHANNELS, h, w), "R")
    _check_buffer(wc, GRAPH_CHANNELS * h * w, "reference graph output")
    return _Call("giga_reference_graph_softmax", {}, (r_blk, wc, *_hw(h, w)), h, w,
                 (4 * GRAPH_CHANNELS * h * w, FLOAT * 2 * GRAPH_CHANNELS * h * w))


def _mapped_graph_call(attn, wc, mapped, h, w, form) -> _Call:
    if form not in FORMS:
        raise InputError(f"mapped-graph form must be one of {', '.join(FORMS)}, got {form!r}")
    _check_size(h, w)
    _check_buffer(attn, WINDOW * h * w, "attention")
    _check_buffer(wc, GRAPH_CHANNELS * h * w, "reference graph")
    _check_buffer(mapped, GRAPH_CHANNELS * h * w, "mapped graph output")
    # per pixel and component: <= 49 x 9 products for (P Q_c)[m, .], 9 x 49 for M_c
    return _Call("giga_mapped_graph", {"W_PLUS_I": int(form == "giga-tof-paper")},
                 (attn, wc, mapped, *_hw(h, w)), h, w,
                 (2 * 2 * 2 * WINDOW * TAPS * h * w,
                  FLOAT * (WINDOW + 2 * GRAPH_CHANNELS) * h * w))


def project(rt, e3_blk, weight, bias, out, h: int, w: int):
    """y = W x + b per pixel, 64 -> 64. Geometry: global (w, h) rounded up to LOCAL_SIZE."""
    return _project_call(e3_blk, weight, bias, out, h, w).enqueue(rt)


def project_launch(rt, e3_blk, weight, bias, out, h: int, w: int):
    return _project_call(e3_blk, weight, bias, out, h, w).launch(rt)


def attention(rt, q, k, conf_weight, conf_bias, attn, conf, h: int, w: int, self_loop: bool):
    """7x7 windowed attention and its confidence. Geometry: global (w, h) rounded up."""
    return _attention_call(q, k, conf_weight, conf_bias, attn, conf, h, w, self_loop).enqueue(rt)


def attention_launch(rt, q, k, conf_weight, conf_bias, attn, conf, h: int, w: int,
                     self_loop: bool):
    return _attention_call(q, k, conf_weight, conf_bias, attn, conf, h, w, self_loop).launch(rt)


def reference_graph_softmax(rt, r_blk, wc, h: int, w: int):
    """W_c = softmax over taps of R[:, 9c:9c+9]. Geometry: global (w, h) rounded up."""
    return _reference_graph_softmax_call(r_blk, wc, h, w).enqueue(rt)


def reference_graph_softmax_launch(rt, r_blk, wc, h: int, w: int):
    return _reference_graph_softmax_call(r_blk, wc, h, w).launch(rt)


def mapped_graph(rt, attn, wc, mapped, h: int, w: int, form: str):
    """Sparse P Q_c P^T (MODEL.md §4.3 / §5). Geometry: global (w, h) rounded up."""
    return _mapped_graph_call(attn, wc, mapped, h, w, form).enqueue(rt)


def mapped_graph_launch(rt, attn, wc, mapped, h: int, w: int, form: str):
    return _mapped_graph_call(attn, wc, mapped, h, w, form).launch(rt)


# -- numpy forms (tests, validate) -------------------------------------------------------

def to_blk(x: np.ndarray) -> np.ndarray:
    """Planar (C, h, w) -> the BLK layout as a flat float32 array (zero border/padding)."""
    c, h, w = x.shape
    out = np.zeros((-(-c // 16) * 16, h + 2, w + 2), np.float32)
    out[:c, 1:-1, 1:-1] = x
    return np.ascontiguousarray(out.reshape(-1, 16, h + 2, w + 2).transpose(0, 2, 3, 1)).ravel()


def _planar(x, channels: int, name: str) -> np.ndarray:
    x = np.asarray(x)
    if x.ndim != 3 or x.shape[0] != channels or x.shape[1] < 1 or x.shape[2] < 1:
        raise InputError(f"{name} must have shape ({channels}, h, w), got {x.shape}")
    return np.ascontiguousarray(x, dtype=np.float32)


def _same_hw(a: np.ndarray, b: np.ndarray, names: str) -> None:
    if a.shape[1:] != b.shape[1:]:
        raise InputError(f"{names} differ in size: {a.shape[1:]} vs {b.shape[1:]}")


def _vector(x, shape, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    if x.size != int(np.prod(shape)):
        raise InputError(f"{name} must have shape {shape}, got {x.shape}")
    return np.ascontiguousarray(x.reshape(shape))


def _run_and_download(rt, inputs, outputs, launch):
    """Upload `inputs`, allocate `outputs` (shapes), call launch(*in, *out), download."""
    bufs = [rt.upload(x) for x in inputs]
    outs = [rt.alloc(int(np.prod(s)) * FLOAT) for s in outputs]
    try:
        launch(*bufs, *outs)
        return [rt.download(b, s) for b, s in zip(outs, outputs)]
    finally:
        for b in bufs + outs:
            rt.free(b)


def project_np(rt, e3, weight, bias) -> np.ndarray:
    """e3 (64, h, w), weight [64, 64] ([out, in]), bias [64] -> (64, h, w)."""
    e3 = _planar(e3, FEATURES, "e3")
    _, h, w = e3.shape
    (y,) = _run_and_download(
        rt, [to_blk(e3), _vector(weight, (FEATURES, FEATURES), "projection weight"),
             _vector(bias, (FEATURES,), "projection bias")],
        [(FEATURES, h, w)], lambda *b: project(rt, *b, h, w))
    return y


def attention_np(rt, q, k, conf_weight, conf_bias, self_loop: bool):
    """q, k (64, h, w), La [1, 49], ba [1] -> (attn (49, h, w), conf (1, h, w))."""
    q, k = _planar(q, FEATURES, "q"), _planar(k, FEATURES, "k")
    _same_hw(q, k, "q and k")
    _, h, w = q.shape
    attn, conf = _run_and_download(
        rt, [q, k, _vector(conf_weight, (1, WINDOW), "confidence weight"),
             _vector(conf_bias, (1,), "confidence bias")],
        [(WINDOW, h, w), (1, h, w)],
        lambda *b: attention(rt, *b, h, w, self_loop))
    return attn, conf


def reference_graph_softmax_np(rt, r) -> np.ndarray:
    """R (18, h, w) -> W (18, h, w), softmax over each component's 9 taps."""
    r = _planar(r, GRAPH_CHANNELS, "R")
    _, h, w = r.shape
    (wc,) = _run_and_download(rt, [to_blk(r)], [(GRAPH_CHANNELS, h, w)],
                              lambda *b: reference_graph_softmax(rt, *b, h, w))
    return wc


def mapped_graph_np(rt, attn, wc, form: str) -> np.ndarray:
    """attn (49, h, w) (a' or a per form), W (18, h, w) -> mapped (18, h, w)."""
    attn, wc = _planar(attn, WINDOW, "attention"), _planar(wc, GRAPH_CHANNELS, "W")
    _same_hw(attn, wc, "attention and W")
    _, h, w = attn.shape
    (mapped,) = _run_and_download(rt, [attn, wc], [(GRAPH_CHANNELS, h, w)],
                                  lambda *b: mapped_graph(rt, *b, h, w, form))
    return mapped
