"""Wrappers for the GIGA-ToF kernels at H/8 (`kernels/giga.cl`; MODEL.md §4.1-§4.3, §5).

h, w are the H/8 feature size. Tensors are float32 cl.Buffers in the engine layouts
(docs: PREAMBLE "Engine tensor layouts"): BLK = `[ceil(C/16)][h+2][w+2][16]` with a zero
border, PL = `[C][h][w]`. Each buffer wrapper enqueues its kernels on `rt.queue` (project:
W^T then the projection; attention: a zero-bordered copy of k, then the attention;
mapped graph: the Pe / Qe tables, then the two sums; softmax: one kernel) and returns the
last one's cl.Event (profiling is enabled on the runtime's queue); nothing waits. The
intermediate copies are scratch buffers of giga_ops, allocated once per runtime and size.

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
`giga_tof_cl.ops.Launch` (one kernel) or a `Launches` (several, in order) — own kernels,
arguments set once, (flops, bytes) for the profiler: build once per size,
`.enqueue(rt.queue)` every frame (returns the last event).

The `*_np` forms take and return planar numpy arrays ((C, h, w) float32), upload, run
and download: for tests and `giga-tof validate`, not for the frame loop.
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from giga_tof_cl.errors import InputError

KERNEL_FILE = "giga.cl"
FEATURES = 64     # e3 channels, q/k channels
WINDOW = 49       # 7 x 7 attention window, j = 7(dy+3) + (dx+3)
TAPS = 9          # 3 x 3 graph stencil, d = 3(dy+1) + (dx+1)
GRAPH_CHANNELS = 2 * TAPS  # W_c and mapped_c for c = I, Q
FORMS = ("giga-tof", "giga-tof-paper")

# Launch geometry, x as dimension 0, global sizes rounded up to the local size (kernels
# bounds-check). The reference-graph softmax: one work-item per H/8 pixel, LOCAL_SIZE.
# The others: one work-item per vector_width(w) consecutive pixels of a row (pad,
# attention, graph tables, mapped graph) or PROJECT_XT (project), VECTOR_LOCAL.
LOCAL_SIZE = (8, 4)
# -D VW. None: per size (vector_width); 8 or 16 forces one (tests compare them).
VECTOR_WIDTH: int | None = None
PROJECT_XT = 2     # pixels per work-item of giga_project (giga.cl PROJECT_XT); 4 spills
VECTOR_LOCAL = (1, 1)   # measured: (1..4, 1..2) all within noise; 1 x 1 wastes nothing
FLOAT = 4
PE_BORDER, QE_BORDER, K_BORDER = 1, 3, 3   # zero borders of the scratch copies (giga.cl)


def _global_size(h: int, w: int) -> tuple[int, int]:
    return (-(-w // LOCAL_SIZE[0]) * LOCAL_SIZE[0], -(-h // LOCAL_SIZE[1]) * LOCAL_SIZE[1])


def vector_width(w: int) -> int:
    """Pixels per vector for rows of w pixels: 16 where that leaves no more lanes idle
    than 8 does (w = 64 at 424x512: 16 measured ~25% faster), else 8 (w = 40 at 240x320:
    16 would idle a sixth of the lanes, measured no faster)."""
    if VECTOR_WIDTH is not None:
        return VECTOR_WIDTH
    return 16 if (-w) % 16 == (-w) % 8 else 8


def _vector_geometry(h: int, w: int, width: int, depth: int | None = None):
    """(global, local) for the kernels with one work-item per `width` consecutive pixels
    of a row."""
    vectors = -(-w // width)
    lx, ly = VECTOR_LOCAL
    gx, gy = -(-vectors // lx) * lx, -(-h // ly) * ly
    if depth is None:
        return (gx, gy), (lx, ly)
    return (gx, gy, depth), (lx, ly, 1)


def padded_width(w: int, border: int) -> int:
    """Row length of a zero-bordered scratch copy (giga.cl PADDED_W)."""
    vw = vector_width(w)
    return -(-w // vw) * vw + 2 * border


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


# -- scratch buffers -----------------------------------------------------------------------
# The zero-bordered copies (k for the attention, the Pe / Qe tables of the mapped graph) are
# private to one op call: allocated once per runtime and size, their borders zeroed once,
# only their interiors rewritten by each call. Calls on one runtime share its in-order
# queue, so sharing the scratch between calls (and networks) of one size is safe.
_SCRATCH: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _scratch(rt, name: str, floats: int, h: int, w: int):
    bufs = _SCRATCH.setdefault(rt, {})
    key = (name, h, w, vector_width(w))
    buf = bufs.get(key)
    # Runtime.release() frees every buffer it allocated, ours included: reallocate then.
    if not rt.owns(buf):
        buf = bufs[key] = rt.alloc(floats * FLOAT, zero=True)
    return buf


# -- buffer forms (the engine's frame loop) ----------------------------------------------
# Each op is a short list of kernel _Steps (the work of the op as a whole is on its last,
# main kernel). `op(...)` enqueues them now on the shared kernels and returns the last
# event; `op_launch(...)` returns a Launch (one kernel) or a Launches (several) whose
# kernels are its own with arguments set once, for a network that enqueues every frame.

@dataclass
class _Step:
    name: str
    defines: dict
    args: tuple
    global_size: tuple
    local_size: tuple
    work: tuple | None = None  # (flops, bytes) for the profiler


@dataclass
class Launches:
    """Several Launches enqueued in order as one op; `.enqueue` returns the last event."""
    parts: list

    def enqueue(self, queue, wait_for=None):
        event = None
        for i, part in enumerate(self.parts):
            event = part.enqueue(queue, wait_for=wait_for if i == 0 else None)
        return event


@dataclass
class _Call:
    steps: list

    def enqueue_all(self, rt) -> list:
        """Enqueue every step now; returns their events (the bench times the span)."""
        return [rt.kernel(KERNEL_FILE, s.name, s.defines)(
                    rt.queue, s.global_size, s.local_size, *s.args, work=s.work)
                for s in self.steps]

    def enqueue(self, rt):
        return self.enqueue_all(rt)[-1]

    def launch(self, rt):
        from giga_tof_cl.ops import Launch

        parts = []
        for s in self.steps:
            k = rt.new_kernel(KERNEL_FILE, s.name, s.defines)
            k.set_args(*s.args)
            parts.append(Launch(k, s.global_size, s.local_size, s.work))
        return parts[0] if len(parts) == 1 else Launches(parts)


def _defines(w: int, **extra) -> dict:
    return {"VW": vector_width(w), **extra}


def _project_call(rt, e3_blk, weight, bias, out, h, w) -> _Call:
    _check_size(h, w)
    _check_buffer(e3_blk, blk_floats(FEATURES, h, w), "e3")
    _check_buffer(weight, FEATURES * FEATURES, "projection weight")
    _check_buffer(bias, FEATURES, "projection bias")
    _check_buffer(out, FEATURES * h * w, "projection output")
    weight_t = _scratch(rt, "W^T", FEATURES * FEATURES, 0, 0)
    return _Call([
        _Step("giga_transpose_weight", _defines(w), (weight, weight_t), (FEATURES, FEATURES),
              (FEATURES, 1), (0, FLOAT * 2 * FEATURES**2)),
        _Step("giga_project", _defines(w), (e3_blk, weight_t, bias, out, *_hw(h, w)),
              *_vector_geometry(h, w, PROJECT_XT),
              (2 * FEATURES * FEATURES * h * w, FLOAT * (2 * FEATURES * h * w + FEATURES**2))),
    ])


def _attention_call(rt, q, k, conf_weight, conf_bias, attn, conf, h, w, self_loop) -> _Call:
    _check_size(h, w)
    for buf, name in ((q, "q"), (k, "k")):
        _check_buffer(buf, FEATURES * h * w, name)
    _check_buffer(conf_weight, WINDOW, "confidence weight")
    _check_buffer(conf_bias, 1, "confidence bias")
    _check_buffer(attn, WINDOW * h * w, "attention output")
    _check_buffer(conf, h * w, "confidence output")
    kw = padded_width(w, K_BORDER)
    kpad = _scratch(rt, "k", FEATURES * h * kw, h, w)
    pad_global, pad_local = _vector_geometry(h, w, vector_width(w), FEATURES)
    attn_global, attn_local = _vector_geometry(h, w, vector_width(w))
    return _Call([
        _Step("giga_pad_x", _defines(w), (k, kpad, *_hw(h, w), np.int32(kw), np.int32(K_BORDER)),
              pad_global, pad_local, (0, FLOAT * 2 * FEATURES * h * w)),
        _Step("giga_attention", _defines(w, SELF_LOOP=int(bool(self_loop))),
              (q, kpad, conf_weight, conf_bias, attn, conf, *_hw(h, w)), attn_global, attn_local,
              (2 * WINDOW * (FEATURES + 3) * h * w, FLOAT * (2 * FEATURES + WINDOW + 1) * h * w)),
    ])


def _reference_graph_softmax_call(r_blk, wc, h, w) -> _Call:
    _check_size(h, w)
    _check_buffer(r_blk, blk_floats(GRAPH_CHANNELS, h, w), "R")
    _check_buffer(wc, GRAPH_CHANNELS * h * w, "reference graph output")
    return _Call([_Step("giga_reference_graph_softmax", _defines(w), (r_blk, wc, *_hw(h, w)),
                        _global_size(h, w), LOCAL_SIZE,
                        (4 * GRAPH_CHANNELS * h * w, FLOAT * 2 * GRAPH_CHANNELS * h * w))])


def _mapped_graph_call(rt, attn, wc, mapped, h, w, form) -> _Call:
    if form not in FORMS:
        raise InputError(f"mapped-graph form must be one of {', '.join(FORMS)}, got {form!r}")
    _check_size(h, w)
    _check_buffer(attn, WINDOW * h * w, "attention")
    _check_buffer(wc, GRAPH_CHANNELS * h * w, "reference graph")
    _check_buffer(mapped, GRAPH_CHANNELS * h * w, "mapped graph output")
    pe = _scratch(rt, "Pe", WINDOW * (h + 2 * PE_BORDER) * padded_width(w, PE_BORDER), h, w)
    qe = _scratch(rt, "Qe", GRAPH_CHANNELS * (h + 2 * QE_BORDER) * padded_width(w, QE_BORDER),
                  h, w)
    vec_global, vec_local = _vector_geometry(h, w, vector_width(w))
    return _Call([
        _Step("giga_graph_tables", _defines(w, W_PLUS_I=int(form == "giga-tof-paper")),
              (attn, wc, pe, qe, *_hw(h, w)), vec_global, vec_local,
              (0, FLOAT * 2 * (WINDOW + GRAPH_CHANNELS) * h * w)),
        # per pixel and component: 49 x 9 products for (P Q_c)[m, .], 9 x 49 for M_c
        _Step("giga_mapped_graph", _defines(w), (pe, qe, mapped, *_hw(h, w)),
              vec_global, vec_local,
              (2 * 2 * 2 * WINDOW * TAPS * h * w,
               FLOAT * (WINDOW + 2 * GRAPH_CHANNELS) * h * w)),
    ])


def project(rt, e3_blk, weight, bias, out, h: int, w: int):
    """y = W x + b per pixel, 64 -> 64."""
    return _project_call(rt, e3_blk, weight, bias, out, h, w).enqueue(rt)


def project_launch(rt, e3_blk, weight, bias, out, h: int, w: int):
    return _project_call(rt, e3_blk, weight, bias, out, h, w).launch(rt)


def attention(rt, q, k, conf_weight, conf_bias, attn, conf, h: int, w: int, self_loop: bool):
    """7x7 windowed attention and its confidence (a zero-bordered copy of k, then the
    attention kernel)."""
    return _attention_call(rt, q, k, conf_weight, conf_bias, attn, conf, h, w,
                           self_loop).enqueue(rt)


def attention_launch(rt, q, k, conf_weight, conf_bias, attn, conf, h: int, w: int,
                     self_loop: bool):
    return _attention_call(rt, q, k, conf_weight, conf_bias, attn, conf, h, w,
                           self_loop).launch(rt)


def reference_graph_softmax(rt, r_blk, wc, h: int, w: int):
    """W_c = softmax over taps of R[:, 9c:9c+9]."""
    return _reference_graph_softmax_call(r_blk, wc, h, w).enqueue(rt)


def reference_graph_softmax_launch(rt, r_blk, wc, h: int, w: int):
    return _reference_graph_softmax_call(r_blk, wc, h, w).launch(rt)


def mapped_graph(rt, attn, wc, mapped, h: int, w: int, form: str):
    """Sparse P Q_c P^T (MODEL.md §4.3 / §5): the Pe / Qe tables, then the two sums."""
    return _mapped_graph_call(rt, attn, wc, mapped, h, w, form).enqueue(rt)


def mapped_graph_launch(rt, attn, wc, mapped, h: int, w: int, form: str):
    return _mapped_graph_call(rt, attn, wc, mapped, h, w, form).launch(rt)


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
