"""Wrappers for the GIGA-ToF kernels at H/8 (`kernels/giga.cl`; docs/MODEL.md §4.1-§4.3, §5).

The same convention as giga_tof_cl.ops: every wrapper takes device buffers and returns a
`Launch` (one kernel) or a list of them (an op of several kernels, in order), kernel
objects of their own with arguments set once. h, w are the H/8 feature size. Layouts:
BLK = `[ceil(C/16)][h+2][w+2][16]` with a zero border, PL = `[C][h][w]`
(kernels/common.h).

    project(rt, e3_blk, weight_t, bias, out, h, w, padded=False, second=None) -> Launch
        e3_blk    BLK, 64 channels (e3 of frame t)
        weight_t  [64 in][64 out] = project_weight(W) of W stored [out, in], bias [64]
        out       PL [64][h][w]         y = W x + b per pixel (q = Lq e3(t), k = Lk e3(t));
                  padded: attention's zero-bordered copy of k instead (k_padded below);
                  second = (weight_t, bias, out, padded): another one of e3, same launch

    attention(rt, q, k, k_padded, conf_weight, conf_bias, attn, conf, h, w, self_loop)
        q, k        PL [64][h][w]                                        -> [pad, attention]
        k_padded    scratch of attention_scratch_nbytes(h, w), zeroed at allocation; with
                    k None it already holds k (project padded=True)      -> [attention]
        conf_weight [1, 49] (La), conf_bias [1] (ba)
        attn        PL [49][h][w]   a(m, j), + 1 at j = 24 when self_loop (giga-tof)
        conf        PL [1][h][w]    sigmoid(La l(m, :) + ba)

    reference_graph_softmax(rt, r_blk, wc, h, w, qe_form=None)          -> Launch
        r_blk   BLK, 18 channels (R = conv(lrelu(conv(e3))))
        wc      PL [18][h][w]   W_c = softmax over taps of R[9c : 9c+9]; with qe_form
                mapped_graph's Qe table of W_c instead

    mapped_graph(rt, attn, wc, pe, qe, mapped, h, w, form)               -> [tables, sums]
        attn    PL [49][h][w]: a' (with self-loop) for 'giga-tof', a for 'giga-tof-paper'
        wc      PL [18][h][w] (reference_graph_softmax's output)
                (both None: pe and qe already hold the tables, written by attention
                pe_table=True and reference_graph_softmax qe_form=form   -> [sums])
        pe, qe  scratch of mapped_graph_scratch_nbytes(h, w), zeroed at allocation
        mapped  PL [18][h][w]: mapped_c(m, d) at channel 9c + d
        form    'giga-tof' (P Q_c P^T) or 'giga-tof-paper' (A (W_c + I) A^T, eq. (5))

Scratch buffers (the zero-bordered copies of k and the Pe / Qe tables) belong to the
caller (a Network allocates them once per size); only their interiors are rewritten, so
their borders stay the zeros written at allocation. Launches of one network share them:
its in-order queue runs one op at a time.

Every wrapper takes `vw` (None: giga_vector_width(w)) to force the vector width; the
scratch sizes depend on it, so pass the same to the *_scratch_nbytes helpers.
"""
from __future__ import annotations

import numpy as np

from giga_tof_cl.errors import InputError
from giga_tof_cl.modelfile import REGION_MOTION
from giga_tof_cl.ops import F32, Launch, _launch, blk_nbytes, size_free_grid

KERNEL_FILE = "giga.cl"
FEATURES = 64     # e3 channels, q/k channels
WINDOW = 49       # 7 x 7 attention window, j = 7(dy+3) + (dx+3)
STENCIL_TAPS = 9  # 3 x 3 graph stencil, d = 3(dy+1) + (dx+1)
GRAPH_CHANNELS = 2 * STENCIL_TAPS  # W_c and mapped_c for c = I, Q
FORMS = ("giga-tof", "giga-tof-paper")

# x as dimension 0 (kernels/common.h). The reference-graph softmax: one work-item per H/8
# pixel, the grid rounded up to SOFTMAX_GROUP. The others (exact grids, in work-groups of
# VECTOR_LOCAL, which divide every size): one work-item per giga_vector_width(w) consecutive
# pixels of a row (pad_x, attention, graph_tables, mapped_graph; project: for one of its 4
# blocks of 16 outputs).
VECTOR_LOCAL = (1, 1)   # measured: (1..4, 1..2) all within noise; 1 x 1 wastes nothing
SOFTMAX_GROUP = (8, 4)  # one local size at every size (ops.size_free_grid); pixels outside skipped
PE_BORDER, QE_BORDER, K_BORDER = 1, 3, 3   # zero borders of the scratch copies (giga.cl)


def giga_vector_width(w: int) -> int:
    """Pixels per vector (giga.cl VW) for rows of w pixels, the last vector of a row
    partly masked: 16 where that leaves no more lanes idle than 8 does (w = 64 at 424x512:
    16 measured ~25% faster), else 8 (w = 40 at 240x320: 16 would idle a sixth of the
    lanes, measured no faster)."""
    return 16 if (-w) % 16 == (-w) % 8 else 8


def _vw(w: int, vw: int | None) -> int:
    return giga_vector_width(w) if vw is None else vw


def _vector_geometry(h: int, w: int, width: int, depth: int | None = None):
    """(global, local) for the kernels with one work-item per `width` consecutive pixels
    of a row (the last one of a row partly masked inside the kernel)."""
    vectors = -(-w // width)
    if depth is None:
        return (vectors, h), VECTOR_LOCAL
    return (vectors, h, depth), (*VECTOR_LOCAL, 1)


def padded_width(w: int, border: int, vw: int | None = None) -> int:
    """Row length of a zero-bordered scratch copy (giga.cl PADDED_W)."""
    vw = _vw(w, vw)
    return -(-w // vw) * vw + 2 * border


def attention_scratch_nbytes(h: int, w: int, vw: int | None = None) -> int:
    """Bytes of the zero-bordered copy of k that attention reads."""
    return FEATURES * h * padded_width(w, K_BORDER, vw) * F32


def mapped_graph_scratch_nbytes(h: int, w: int, vw: int | None = None) -> tuple[int, int]:
    """Bytes of the (Pe, Qe) tables of mapped_graph."""
    return (WINDOW * (h + 2 * PE_BORDER) * padded_width(w, PE_BORDER, vw) * F32,
            GRAPH_CHANNELS * (h + 2 * QE_BORDER) * padded_width(w, QE_BORDER, vw) * F32)


def project_weight(weight: np.ndarray) -> np.ndarray:
    """W [out, in] -> the kernel's layout W^T [in][out] (done once, at upload: each input
    value, broadcast, multiplies float16 columns of 16 outputs)."""
    weight = np.asarray(weight, np.float32)
    if weight.shape != (FEATURES, FEATURES):
        raise InputError(f"projection weight must have shape ({FEATURES}, {FEATURES}), "
                         f"got {weight.shape}")
    return np.ascontiguousarray(weight.T)


def _check_size(h: int, w: int) -> None:
    if int(h) < 1 or int(w) < 1:
        raise InputError(f"GIGA feature size must be at least 1x1, got {h}x{w}")


def _check_buffer(buf, nbytes: int, name: str) -> None:
    if buf.size < nbytes:
        raise InputError(f"{name} buffer holds {buf.size} bytes, needs {nbytes}")


def _hw(h: int, w: int):
    return np.int32(h), np.int32(w)


def project(rt, e3_blk, weight_t, bias, out, h: int, w: int, vw: int | None = None,
            padded: bool = False, second: tuple | None = None) -> Launch:
    """y = W x + b per pixel, 64 -> 64, W given transposed (project_weight). padded: out is
    attention's zero-bordered copy of k (attention_scratch_nbytes, zeroed at allocation),
    written in place of PL, so attention needs no pad_x (attention with k None). second =
    (weight_t, bias, out, padded): a second projection of the same e3 in the same launch
    (q and k)."""
    _check_size(h, w)
    _check_buffer(e3_blk, blk_nbytes(FEATURES, h, w), "e3")
    outputs = []
    for wt, b, o, pad in [(weight_t, bias, out, padded)] + ([second] if second else []):
        _check_buffer(wt, FEATURES * FEATURES * F32, "projection weight")
        _check_buffer(b, FEATURES * F32, "projection bias")
        _check_buffer(o, attention_scratch_nbytes(h, w, vw) if pad else FEATURES * h * w * F32,
                      "projection output")
        out_w, border = (padded_width(w, K_BORDER, vw), K_BORDER) if pad else (w, 0)
        outputs.append((wt, b, o, np.int32(out_w), np.int32(border)))
    n = len(outputs)
    first = outputs[0]
    return _launch(rt, KERNEL_FILE, "project",
                   (e3_blk, *first[:3], *_hw(h, w), *first[3:], *outputs[-1]),
                   *_vector_geometry(h, w, _vw(w, vw), n * FEATURES // 16), {"VW": _vw(w, vw)},
                   (n * 2 * FEATURES * FEATURES * h * w,
                    F32 * ((1 + n) * FEATURES * h * w + n * FEATURES**2)))


def attention(rt, q, k, k_padded, conf_weight, conf_bias, attn, conf, h: int, w: int,
              self_loop: bool, vw: int | None = None, pe_table: bool = False) -> list[Launch]:
    """7x7 windowed attention and its confidence: a zero-bordered copy of k (pad_x), then
    the attention kernel; k None: k_padded already holds k so (project padded=True), and
    only the attention kernel runs. pe_table: attn is mapped_graph's Pe table (the first
    of mapped_graph_scratch_nbytes, zeroed at allocation), written as graph_tables writes
    it from a (mapped_graph with attn None then skips graph_tables)."""
    _check_size(h, w)
    for buf, name in ((q, "q"), (k, "k")):
        if buf is not None:
            _check_buffer(buf, FEATURES * h * w * F32, name)
    _check_buffer(k_padded, attention_scratch_nbytes(h, w, vw), "padded k")
    _check_buffer(conf_weight, WINDOW * F32, "confidence weight")
    _check_buffer(conf_bias, F32, "confidence bias")
    _check_buffer(attn, mapped_graph_scratch_nbytes(h, w, vw)[0] if pe_table
                  else WINDOW * h * w * F32, "attention output")
    _check_buffer(conf, h * w * F32, "confidence output")
    vw = _vw(w, vw)
    kw = padded_width(w, K_BORDER, vw)
    pad = [] if k is None else [
        _launch(rt, KERNEL_FILE, "pad_x",
                (k, k_padded, *_hw(h, w), np.int32(kw), np.int32(K_BORDER)),
                *_vector_geometry(h, w, vw, FEATURES), {"VW": vw},
                (0, F32 * 2 * FEATURES * h * w))]
    return [
        *pad,
        _launch(rt, KERNEL_FILE, "attention",
                (q, k_padded, conf_weight, conf_bias, attn, conf, *_hw(h, w)),
                *_vector_geometry(h, w, vw),
                {"VW": vw, "SELF_LOOP": int(bool(self_loop)), "PE_OUT": int(pe_table)},
                (2 * WINDOW * (FEATURES + 3) * h * w,
                 F32 * (2 * FEATURES + WINDOW + 1) * h * w)),
    ]


def reference_graph_softmax(rt, r_blk, wc, h: int, w: int, qe_form: str | None = None,
                            vw: int | None = None) -> Launch:
    """W_c = softmax over taps of R[:, 9c:9c+9]; one work-item per pixel. qe_form (a FORMS
    name): wc is mapped_graph's Qe table of that form instead (the second of
    mapped_graph_scratch_nbytes, zeroed at allocation), written as graph_tables writes it
    from W_c (mapped_graph with wc None then skips graph_tables)."""
    _check_size(h, w)
    if qe_form is not None and qe_form not in FORMS:
        raise InputError(f"mapped-graph form must be one of {', '.join(FORMS)}, got {qe_form!r}")
    _check_buffer(r_blk, blk_nbytes(GRAPH_CHANNELS, h, w), "R")
    _check_buffer(wc, mapped_graph_scratch_nbytes(h, w, vw)[1] if qe_form
                  else GRAPH_CHANNELS * h * w * F32, "reference graph output")
    defines = None if qe_form is None else {
        "VW": _vw(w, vw), "QE_OUT": 1, "W_PLUS_I": int(qe_form == "giga-tof-paper")}
    return _launch(rt, KERNEL_FILE, "reference_graph_softmax", (r_blk, wc, *_hw(h, w)),
                   *size_free_grid((w, h), SOFTMAX_GROUP), defines,
                   (4 * GRAPH_CHANNELS * h * w, F32 * 2 * GRAPH_CHANNELS * h * w))


def mapped_graph(rt, attn, wc, pe, qe, mapped, h: int, w: int, form: str,
                 vw: int | None = None) -> list[Launch]:
    """Sparse P Q_c P^T (docs/MODEL.md §4.3 / §5): the Pe / Qe tables, then the two sums.
    attn and wc None: pe and qe already hold the tables (attention pe_table=True,
    reference_graph_softmax qe_form=form), and only the sums run."""
    if form not in FORMS:
        raise InputError(f"mapped-graph form must be one of {', '.join(FORMS)}, got {form!r}")
    _check_size(h, w)
    if (attn is None) != (wc is None):
        raise InputError("mapped graph: give both attn and wc, or neither (tables made)")
    if attn is not None:
        _check_buffer(attn, WINDOW * h * w * F32, "attention")
        _check_buffer(wc, GRAPH_CHANNELS * h * w * F32, "reference graph")
    pe_bytes, qe_bytes = mapped_graph_scratch_nbytes(h, w, vw)
    _check_buffer(pe, pe_bytes, "Pe table")
    _check_buffer(qe, qe_bytes, "Qe table")
    _check_buffer(mapped, GRAPH_CHANNELS * h * w * F32, "mapped graph output")
    vw = _vw(w, vw)
    geometry = _vector_geometry(h, w, vw)
    tables = [] if attn is None else [
        _launch(rt, KERNEL_FILE, "graph_tables", (attn, wc, pe, qe, *_hw(h, w)),
                *geometry, {"VW": vw, "W_PLUS_I": int(form == "giga-tof-paper")},
                (0, F32 * 2 * (WINDOW + GRAPH_CHANNELS) * h * w))]
    return [
        *tables,
        # per pixel and component: 49 x 9 products for (P Q_c)[m, .], 9 x 49 for M_c
        _launch(rt, KERNEL_FILE, "mapped_graph", (pe, qe, mapped, *_hw(h, w)),
                *geometry, {"VW": vw},
                (2 * 2 * 2 * WINDOW * STENCIL_TAPS * h * w,
                 F32 * (WINDOW + 2 * GRAPH_CHANNELS) * h * w)),
    ]


# ------------------------------------------------------------------------------------------
# giga-tof-st's region motion (kernels/motion.cl; docs/MODEL.md §8 (2)), on the padded
# full-resolution frame (H, W multiples of 8), not at H/8:
#
#     motion_pool(rt, x, pooled, H, W)                                 -> Launch
#         x       PL [2][H][W], the padded network-space frame
#         pooled  [2][H/2 + 2R][W/2 + 2R] (motion_pooled_nbytes): its 2x2 mean, border
#                 replicated R = REGION_MOTION["radius"] pixels deep
#     region_motion(rt, cur, ref, costs, motion, H, W)                 -> [costs, softmax]
#         cur, ref  motion_pool of frames t and t-1
#         costs     scratch of region_costs_nbytes(H, W)
#         motion    [2][rh][rw] (region_grid): each region's displacement in pixels, x then y
#
# Geometry: motion_pool one work-item per POOL_XT pooled pixels in MOTION_GROUP;
# region_costs one per COST_CHUNK offsets dx (motion.cl CHUNK: the lanes of a vector) at
# COST_DYS offsets dy and a region, in groups of COST_GROUP; region_softmax one per region.
# All grids rounded up.
MOTION_FILE = "motion.cl"
OFFSET_SIDE = 2 * REGION_MOTION["radius"] + 1       # offsets dx (and dy) a region tries
REGION_CELL = REGION_MOTION["pool"] * REGION_MOTION["region"]   # region side, full-res px
MOTION_GROUP = (16, 4)
POOL_XT = 8          # pooled pixels a work-item of motion_pool (motion.cl POOL_XT)
COST_CHUNK = 8
COST_DYS = 3
COST_GROUP = (16, 1)
REGION_GROUP = (8,)


def _motion_defines() -> dict:
    return {"RADIUS": REGION_MOTION["radius"], "REGION": REGION_MOTION["region"],
            "POOL": REGION_MOTION["pool"]}


def _pooled_size(H: int, W: int) -> tuple[int, int]:
    pool, r = REGION_MOTION["pool"], REGION_MOTION["radius"]
    return H // pool + 2 * r, W // pool + 2 * r


def region_grid(H: int, W: int) -> tuple[int, int]:
    """(rh, rw): the regions of a padded H x W frame (edge regions hold what is left)."""
    pool, region = REGION_MOTION["pool"], REGION_MOTION["region"]
    return -(-(H // pool) // region), -(-(W // pool) // region)


def motion_pooled_nbytes(H: int, W: int) -> int:
    """Bytes of a pooled frame and the slack region_costs' last lanes read past its end."""
    ph, pw = _pooled_size(H, W)
    return (2 * ph * pw + -OFFSET_SIDE % COST_CHUNK) * F32


def region_costs_nbytes(H: int, W: int) -> int:
    rh, rw = region_grid(H, W)
    return rh * rw * OFFSET_SIDE ** 2 * F32


def motion_pool(rt, x, pooled, H: int, W: int) -> Launch:
    _check_buffer(x, 2 * H * W * F32, "frame")
    _check_buffer(pooled, motion_pooled_nbytes(H, W), "pooled frame")
    ph, pw = _pooled_size(H, W)
    return _launch(rt, MOTION_FILE, "motion_pool", (x, pooled, np.int32(H), np.int32(W)),
                   *size_free_grid((-(-pw // POOL_XT), ph), MOTION_GROUP), _motion_defines(),
                   (2 * 4 * ph * pw, F32 * 2 * (H * W + ph * pw)))


def region_motion(rt, cur, ref, costs, motion, H: int, W: int) -> list[Launch]:
    for buf, name in ((cur, "pooled frame"), (ref, "pooled previous frame")):
        _check_buffer(buf, motion_pooled_nbytes(H, W), name)
    _check_buffer(costs, region_costs_nbytes(H, W), "region costs")
    rh, rw = region_grid(H, W)
    regions = rh * rw
    _check_buffer(motion, 2 * regions * F32, "region motion")
    offsets = OFFSET_SIDE ** 2
    h2, w2 = H // REGION_MOTION["pool"], W // REGION_MOTION["pool"]
    defines = _motion_defines()
    return [
        _launch(rt, MOTION_FILE, "region_costs",
                (cur, ref, costs, np.int32(h2), np.int32(w2), np.int32(rw), np.int32(regions)),
                *size_free_grid((-(-OFFSET_SIDE // COST_CHUNK) * (OFFSET_SIDE // COST_DYS),
                                 regions), COST_GROUP), {**defines, "DYS": COST_DYS},
                (6 * offsets * h2 * w2, F32 * 4 * offsets * h2 * w2)),
        _launch(rt, MOTION_FILE, "region_softmax",
                (costs, motion, np.float32(REGION_MOTION["beta"]), np.int32(regions)),
                *size_free_grid((regions,), REGION_GROUP), defines,
                (12 * offsets * regions, F32 * offsets * regions)),
    ]
