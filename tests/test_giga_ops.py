"""GIGA-ToF kernels at H/8 (giga_tof_cl.giga_ops): every GIGA row of validate's kernel
table (giga_tof_train.validate: torch references) at small sizes, then the same engine
forms against numpy references written from docs/MODEL.md §4.1-§4.3 and §5 at more sizes.
The mapped-graph oracle is the dense N x N construction, deliberately naive (independent
of the kernel's sparse derivation). Compared by validate.compare: float32, 1e-5 of
max|ref|."""
import numpy as np
import pytest
from giga_tof_train import validate as validation

from giga_tof_cl import giga_ops, ops
from giga_tof_cl.errors import InputError


def assert_close(got, ref):
    row = validation.compare("giga op", np.shape(ref), got, ref)
    assert row.passed, row


@pytest.mark.parametrize("size", [validation.Size(1, 1), validation.Size(17, 30),
                                  validation.Size(240, 320)], ids=lambda s: f"{s.w}x{s.h}")
@pytest.mark.parametrize("check", validation.GIGA_CHECKS, ids=lambda c: c.name)
def test_kernel_matches_reference(rt, check, size):
    rows = check.at(rt, size)
    assert rows and all(r.passed for r in rows), rows


def stencil(radius):
    """Row-major offsets: index 7(dy+3)+(dx+3) for radius 3, 3(dy+1)+(dx+1) for radius 1."""
    return [(dy, dx) for dy in range(-radius, radius + 1) for dx in range(-radius, radius + 1)]


def softmax(x, axis=0):
    e = np.exp(x - x.max(axis=axis, keepdims=True))
    return e / e.sum(axis=axis, keepdims=True)


def sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


# -- numpy references ---------------------------------------------------------------------

def ref_attention(q, k, la_w, la_b, self_loop):
    q, k = q.astype(np.float64), k.astype(np.float64)
    c, h, w = q.shape
    kpad = np.zeros((c, h + 6, w + 6))  # k outside the image is the zero vector
    kpad[:, 3:-3, 3:-3] = k
    logits = np.stack([(q * kpad[:, 3 + dy:3 + dy + h, 3 + dx:3 + dx + w]).sum(0) / 8.0
                       for dy, dx in stencil(3)])
    conf = sigmoid(np.tensordot(la_w.reshape(49), logits, axes=1) + la_b[0])[None]
    a = softmax(logits)
    if self_loop:
        a[24] += 1.0
    return a, conf


def dense_mapped_graph(a, wc, form):
    """docs/MODEL.md §4.3 literally: `a` is the softmax (no self-loop); the release form adds
    it, the paper form puts +1 on W_c's centre tap instead."""
    _, h, w = a.shape
    n_nodes = h * w

    def node(y, x):
        return min(max(y, 0), h - 1) * w + min(max(x, 0), w - 1)

    a = a.astype(np.float64).copy()
    wc = wc.astype(np.float64).copy()
    if form == "giga-tof":
        a[24] += 1.0
    else:
        wc[4] += 1.0
        wc[13] += 1.0
    P = np.zeros((n_nodes, n_nodes))
    for y in range(h):
        for x in range(w):
            for j, (dy, dx) in enumerate(stencil(3)):
                P[y * w + x, node(y + dy, x + dx)] = a[j, y, x]
    mapped = np.zeros((18, h, w))
    for c in range(2):
        Q = np.zeros((n_nodes, n_nodes))
        for y in range(h):
            for x in range(w):
                for d, (dy, dx) in enumerate(stencil(1)):
                    Q[y * w + x, node(y + dy, x + dx)] = wc[9 * c + d, y, x]
        M = P @ Q @ P.T
        for y in range(h):
            for x in range(w):
                for d, (dy, dx) in enumerate(stencil(1)):
                    n = node(y + dy, x + dx)
                    if Q[y * w + x, n] != 0.0:
                        mapped[9 * c + d, y, x] = M[y * w + x, n]
    return mapped


def random_attention(rng, h, w, spread=2.0):
    return softmax(spread * rng.standard_normal((49, h, w))).astype(np.float32)


def random_graph(rng, h, w, spread=1.0):
    r = spread * rng.standard_normal((18, h, w))
    return np.concatenate([softmax(r[:9]), softmax(r[9:])]).astype(np.float32)


def with_self_loop(a, form):
    a = a.copy()
    if form == "giga-tof":
        a[24] += 1.0
    return a


SIZES = [(1, 1), (1, 2), (2, 1), (2, 2), (3, 3), (1, 5), (5, 1), (2, 5), (5, 3), (3, 2),
         (5, 5), (8, 11), (13, 9)]


# -- projection ---------------------------------------------------------------------------

@pytest.mark.parametrize("h, w", [(1, 1), (3, 5), (30, 40)])
def test_project_is_per_pixel_linear_map(rt, h, w):
    rng = np.random.default_rng(h * 100 + w)
    e3 = rng.standard_normal((64, h, w)).astype(np.float32)
    weight = rng.standard_normal((64, 64)).astype(np.float32) / 8
    bias = rng.standard_normal(64).astype(np.float32)
    ref = np.einsum("oi,ihw->ohw", weight.astype(np.float64), e3) + bias[:, None, None]
    assert_close(validation.project(rt, e3, weight, bias), ref)


def test_project_reads_only_the_blocked_interior(rt):
    h, w = 4, 6
    rng = np.random.default_rng(1)
    e3 = rng.standard_normal((64, h, w)).astype(np.float32)
    weight = rng.standard_normal((64, 64)).astype(np.float32)
    bias = np.zeros(64, np.float32)
    flat = ops.to_blk(e3)
    blk = flat[:4 * (h + 2) * (w + 2) * 16].reshape(4, h + 2, w + 2, 16)
    blk[:, 0], blk[:, -1], blk[:, :, 0], blk[:, :, -1] = np.nan, np.nan, np.nan, np.nan
    (got,) = ops.run_numpy(
        rt, lambda e, wt, b, out: giga_ops.project(rt, e, wt, b, out, h, w),
        [flat, giga_ops.project_weight(weight), bias], [(64, h, w)])
    assert_close(got, np.einsum("oi,ihw->ohw", weight.astype(np.float64), e3))


@pytest.mark.parametrize("h, w", [(1, 1), (3, 5), (30, 40), (4, 53)])
def test_project_into_the_padded_k_is_pad_x_of_its_plain_output(rt, h, w):
    """project(padded=True) writes what pad_x makes of its plain output, borders zero, and
    attention reads it as it reads pad_x's (the engine's k)."""
    rng = np.random.default_rng(h + w)
    e3 = ops.to_blk(rng.standard_normal((64, h, w)).astype(np.float32))
    weight = giga_ops.project_weight(rng.standard_normal((64, 64)).astype(np.float32) / 8)
    bias = rng.standard_normal(64).astype(np.float32)
    q = rng.standard_normal((64, h, w)).astype(np.float32)
    la_w, la_b = rng.standard_normal(49).astype(np.float32), np.array([0.3], np.float32)
    nbytes = giga_ops.attention_scratch_nbytes(h, w)
    bufs = [rt.upload(a) for a in (e3, weight, bias, q, la_w, la_b)]
    e3_b, w_b, b_b, q_b, lw_b, lb_b = bufs
    plain, padded, copied = rt.alloc(64 * h * w * 4), *(rt.alloc(nbytes, zero=True) for _ in "ab")
    attn, conf = [rt.alloc(49 * h * w * 4) for _ in "ab"], [rt.alloc(h * w * 4) for _ in "ab"]
    bufs += [plain, padded, copied, *attn, *conf]
    try:
        for launch in (giga_ops.project(rt, e3_b, w_b, b_b, plain, h, w),
                       giga_ops.project(rt, e3_b, w_b, b_b, padded, h, w, padded=True),
                       *giga_ops.attention(rt, q_b, plain, copied, lw_b, lb_b, attn[0], conf[0],
                                           h, w, self_loop=True),
                       *giga_ops.attention(rt, q_b, None, padded, lw_b, lb_b, attn[1], conf[1],
                                           h, w, self_loop=True)):
            launch.enqueue(rt.queue)
        n = nbytes // 4
        np.testing.assert_array_equal(rt.download(padded, (n,)), rt.download(copied, (n,)))
        np.testing.assert_array_equal(rt.download(attn[1], (49, h, w)),
                                      rt.download(attn[0], (49, h, w)))
        np.testing.assert_array_equal(rt.download(conf[1], (h, w)), rt.download(conf[0], (h, w)))
        assert len(giga_ops.attention(rt, q_b, None, padded, lw_b, lb_b, attn[1], conf[1], h, w,
                                      self_loop=True)) == 1        # no pad_x
        # a second projection in the same launch (the engine's q with k) writes the same
        plain2, padded2 = rt.alloc(64 * h * w * 4), rt.alloc(nbytes, zero=True)
        bufs += [plain2, padded2]
        giga_ops.project(rt, e3_b, w_b, b_b, padded2, h, w, padded=True,
                         second=(w_b, b_b, plain2, False)).enqueue(rt.queue)
        np.testing.assert_array_equal(rt.download(padded2, (n,)), rt.download(padded, (n,)))
        np.testing.assert_array_equal(rt.download(plain2, (64, h, w)),
                                      rt.download(plain, (64, h, w)))
    finally:
        for buf in bufs:
            rt.free(buf)


@pytest.mark.parametrize("form", giga_ops.FORMS)
@pytest.mark.parametrize("h, w", [(1, 1), (3, 5), (30, 40), (4, 53)])
def test_tables_written_by_attention_and_softmax_are_graph_tables(rt, form, h, w):
    """attention (pe_table) and reference_graph_softmax (qe_form) write the Pe and Qe tables
    graph_tables makes from their plain outputs, bitwise, and mapped_graph's sums on them
    are the same (the engine's path, without graph_tables)."""
    rng = np.random.default_rng(h * w)
    q, k = (rng.standard_normal((64, h, w)).astype(np.float32) for _ in "qk")
    r = ops.to_blk((3 * rng.standard_normal((18, h, w))).astype(np.float32))
    la_w, la_b = rng.standard_normal(49).astype(np.float32), np.array([0.1], np.float32)
    pe_bytes, qe_bytes = giga_ops.mapped_graph_scratch_nbytes(h, w)
    bufs = dict(zip(["q", "k", "r", "la_w", "la_b"], (rt.upload(a) for a in (q, k, r, la_w, la_b))))
    bufs.update(kpad=rt.alloc(giga_ops.attention_scratch_nbytes(h, w), zero=True),
                a=rt.alloc(49 * h * w * 4), wc=rt.alloc(18 * h * w * 4),
                conf=rt.alloc(h * w * 4), conf2=rt.alloc(h * w * 4),
                mapped=rt.alloc(18 * h * w * 4), mapped2=rt.alloc(18 * h * w * 4),
                **{f"{t}{i}": rt.alloc(n, zero=True) for t, n in (("pe", pe_bytes), ("qe", qe_bytes))
                   for i in (1, 2)})
    b = bufs
    loop = form == "giga-tof"
    try:
        for launch in (
                *giga_ops.attention(rt, b["q"], b["k"], b["kpad"], b["la_w"], b["la_b"], b["a"],
                                    b["conf"], h, w, self_loop=loop),
                giga_ops.reference_graph_softmax(rt, b["r"], b["wc"], h, w),
                *giga_ops.mapped_graph(rt, b["a"], b["wc"], b["pe1"], b["qe1"], b["mapped"], h, w,
                                       form),
                *giga_ops.attention(rt, b["q"], None, b["kpad"], b["la_w"], b["la_b"], b["pe2"],
                                    b["conf2"], h, w, self_loop=loop, pe_table=True),
                giga_ops.reference_graph_softmax(rt, b["r"], b["qe2"], h, w, qe_form=form),
                *giga_ops.mapped_graph(rt, None, None, b["pe2"], b["qe2"], b["mapped2"], h, w,
                                       form)):
            launch.enqueue(rt.queue)
        for one, two, n in (("pe1", "pe2", pe_bytes), ("qe1", "qe2", qe_bytes),
                            ("mapped", "mapped2", 18 * h * w * 4), ("conf", "conf2", h * w * 4)):
            np.testing.assert_array_equal(rt.download(b[two], (n // 4,)),
                                          rt.download(b[one], (n // 4,)), err_msg=one)
        assert len(giga_ops.mapped_graph(rt, None, None, b["pe2"], b["qe2"], b["mapped2"], h, w,
                                         form)) == 1        # no graph_tables
    finally:
        for buf in bufs.values():
            rt.free(buf)


def test_mapped_graph_takes_both_plain_inputs_or_neither(rt):
    pe, qe = (rt.alloc(n) for n in giga_ops.mapped_graph_scratch_nbytes(3, 3))
    a, out = rt.alloc(49 * 9 * 4), rt.alloc(18 * 9 * 4)
    try:
        with pytest.raises(InputError, match="both attn and wc, or neither"):
            giga_ops.mapped_graph(rt, a, None, pe, qe, out, 3, 3, "giga-tof")
    finally:
        for buf in (pe, qe, a, out):
            rt.free(buf)


# -- attention ----------------------------------------------------------------------------

@pytest.mark.parametrize("self_loop", [True, False])
@pytest.mark.parametrize("h, w", [(1, 1), (2, 3), (5, 5), (9, 7), (30, 40)])
def test_attention_matches_reference(rt, h, w, self_loop):
    rng = np.random.default_rng(h * 10 + w)
    q = (2 * rng.standard_normal((64, h, w))).astype(np.float32)
    k = (2 * rng.standard_normal((64, h, w))).astype(np.float32)
    la_w = rng.standard_normal((1, 49)).astype(np.float32) / 7
    la_b = rng.standard_normal(1).astype(np.float32)
    a, conf = validation.attention(rt, q, k, la_w, la_b, self_loop)
    ref_a, ref_conf = ref_attention(q, k, la_w, la_b, self_loop)
    assert_close(a, ref_a)
    assert_close(conf, ref_conf)
    # outside-image positions keep logit 0, so they carry weight (the release's rule)
    assert np.all(a[0, 0, 0] > 0)
    np.testing.assert_allclose(a.sum(0), 2.0 if self_loop else 1.0, rtol=1e-5)


def test_attention_confidence_sees_pre_softmax_logits(rt):
    # La picks one logit: conf = sigmoid(l(m, 24) + ba) with l(m, 24) = |q(m)|^2 / 8 for q = k
    h, w = 3, 4
    rng = np.random.default_rng(7)
    q = rng.standard_normal((64, h, w)).astype(np.float32) / 4
    la_w = np.zeros((1, 49), np.float32)
    la_w[0, 24] = 1.0
    _, conf = validation.attention(rt, q, q, la_w, [0.25], True)
    expected = sigmoid((q.astype(np.float64) ** 2).sum(0) / 8 + 0.25)
    assert_close(conf[0], expected)


# -- reference-graph softmax --------------------------------------------------------------

@pytest.mark.parametrize("h, w", [(1, 1), (3, 5), (30, 40)])
def test_reference_graph_softmax_per_component(rt, h, w):
    rng = np.random.default_rng(h + w)
    r = (3 * rng.standard_normal((18, h, w))).astype(np.float32)
    ref = np.concatenate([softmax(r[:9].astype(np.float64)), softmax(r[9:].astype(np.float64))])
    assert_close(validation.reference_graph_softmax(rt, r), ref)


@pytest.mark.opencl_portable
def test_reference_graph_softmax_underflows_to_exact_zero(rt):
    r = np.zeros((18, 2, 3), np.float32)
    r[0] = 200.0  # every other I tap underflows: exp(-200) = 0 in float32
    wc = validation.reference_graph_softmax(rt, r)
    assert np.all(wc[0] == 1.0) and np.all(wc[1:9] == 0.0)
    np.testing.assert_allclose(wc[9:], 1 / 9, rtol=1e-6)


# -- mapped graph -------------------------------------------------------------------------

@pytest.mark.parametrize("form", giga_ops.FORMS)
@pytest.mark.parametrize("h, w", SIZES)
def test_mapped_graph_matches_dense_construction(rt, h, w, form):
    rng = np.random.default_rng(1000 * h + w)
    a, wc = random_attention(rng, h, w), random_graph(rng, h, w)
    got = validation.mapped_graph(rt, with_self_loop(a, form), wc, form)
    assert_close(got, dense_mapped_graph(a, wc, form))


@pytest.mark.parametrize("form", giga_ops.FORMS)
def test_mapped_graph_matches_dense_at_engine_size(rt, form):
    h, w = 30, 40  # 240x320 input
    rng = np.random.default_rng(3040)
    a, wc = random_attention(rng, h, w, spread=4.0), random_graph(rng, h, w, spread=3.0)
    got = validation.mapped_graph(rt, with_self_loop(a, form), wc, form)
    assert_close(got, dense_mapped_graph(a, wc, form))


@pytest.mark.opencl_portable
@pytest.mark.parametrize("form", giga_ops.FORMS)
@pytest.mark.parametrize("h, w", [(1, 1), (2, 3), (5, 5), (7, 9)])
def test_mapped_graph_is_zero_where_graph_weight_underflowed(rt, h, w, form):
    rng = np.random.default_rng(77 + h * w)
    a, wc = random_attention(rng, h, w), random_graph(rng, h, w)
    wc[rng.random(wc.shape) < 0.3] = 0.0  # softmax weights that underflowed to exactly 0
    a[rng.random(a.shape) < 0.2] = 0.0
    got = validation.mapped_graph(rt, with_self_loop(a, form), wc, form)
    ref = dense_mapped_graph(a, wc, form)
    assert_close(got, ref)
    assert np.all(got[ref == 0.0] == 0.0)
    assert np.any(ref == 0.0)


def test_mapped_graph_forms_differ_in_the_interior(rt):
    # P Q P^T with a' = a + I vs A (W + I) A^T: different graphs away from the border
    rng = np.random.default_rng(5)
    a, wc = random_attention(rng, 9, 9), random_graph(rng, 9, 9)
    release = validation.mapped_graph(rt, with_self_loop(a, "giga-tof"), wc, "giga-tof")
    paper = validation.mapped_graph(rt, a, wc, "giga-tof-paper")
    assert np.abs(release[:, 4, 4] - paper[:, 4, 4]).max() > 1e-3


def test_kernels_chain_from_features_to_mapped_graph(rt):
    """attention -> mapped graph through device buffers, as the engine chains them:
    launches built once (arguments set once, scratch allocated once) and enqueued twice
    give the same values."""
    h, w = 6, 7
    rng = np.random.default_rng(11)
    q = rng.standard_normal((64, h, w)).astype(np.float32)
    k = rng.standard_normal((64, h, w)).astype(np.float32)
    la_w, la_b = np.zeros((1, 49), np.float32), np.zeros(1, np.float32)
    wc = random_graph(rng, h, w)
    bufs = {"q": rt.upload(q), "k": rt.upload(k), "la_w": rt.upload(la_w),
            "la_b": rt.upload(la_b), "wc": rt.upload(wc), "a": rt.alloc(49 * h * w * 4),
            "conf": rt.alloc(h * w * 4), "mapped": rt.alloc(18 * h * w * 4),
            "kpad": rt.alloc(giga_ops.attention_scratch_nbytes(h, w), zero=True)}
    bufs["pe"], bufs["qe"] = (rt.alloc(n, zero=True)
                              for n in giga_ops.mapped_graph_scratch_nbytes(h, w))
    b = bufs
    launches = [*giga_ops.attention(rt, b["q"], b["k"], b["kpad"], b["la_w"], b["la_b"], b["a"],
                                    b["conf"], h, w, self_loop=True),
                *giga_ops.mapped_graph(rt, b["a"], b["wc"], b["pe"], b["qe"], b["mapped"], h, w,
                                       "giga-tof")]
    results = []
    for _ in range(2):
        rt.cl.enqueue_fill_buffer(rt.queue, b["mapped"], np.float32(0), 0, 18 * h * w * 4)
        for launch in launches:
            launch.enqueue(rt.queue)
        results.append(rt.download(b["mapped"], (18, h, w)))
    for buf in bufs.values():
        rt.free(buf)
    np.testing.assert_array_equal(results[1], results[0])
    a, _ = ref_attention(q, k, la_w, la_b, self_loop=False)
    assert_close(results[0], dense_mapped_graph(a, wc, "giga-tof"))


# -- bad input ----------------------------------------------------------------------------

def test_bad_inputs_raise_input_error(rt):
    with pytest.raises(InputError, match="form"):
        validation.mapped_graph(rt, np.zeros((49, 3, 3), np.float32),
                                     np.zeros((18, 3, 3), np.float32), "dense")
    with pytest.raises(InputError, match="projection weight"):
        giga_ops.project_weight(np.zeros((64, 32)))
    bufs = [rt.upload(np.zeros((49, 3, 3), np.float32)),
            rt.upload(np.zeros((18, 3, 3), np.float32)), rt.alloc(16)]
    pe, qe = (rt.alloc(n, zero=True) for n in giga_ops.mapped_graph_scratch_nbytes(3, 3))
    try:
        with pytest.raises(InputError, match="mapped graph output buffer"):
            giga_ops.mapped_graph(rt, bufs[0], bufs[1], pe, qe, bufs[2], 3, 3, "giga-tof")
        with pytest.raises(InputError, match="Pe table buffer"):
            giga_ops.mapped_graph(rt, bufs[0], bufs[1], bufs[2], qe, bufs[1], 3, 3, "giga-tof")
        with pytest.raises(InputError, match="at least 1x1"):
            giga_ops.reference_graph_softmax(rt, bufs[1], bufs[1], 0, 3)
    finally:
        for buf in bufs + [pe, qe]:
            rt.free(buf)


# -- against the torch reference (giga_tof_train.graph) -----------------------------------

@pytest.mark.parametrize("form", giga_ops.FORMS)
@pytest.mark.parametrize("h, w", [(1, 1), (2, 5), (3, 3), (5, 2), (8, 11)])
def test_mapped_graph_matches_torch_reference(rt, h, w, form):
    torch = pytest.importorskip("torch")
    graph = pytest.importorskip("giga_tof_train.graph")
    rng = np.random.default_rng(500 + 10 * h + w)
    a, wc = random_attention(rng, h, w), random_graph(rng, h, w)
    wc[rng.random(wc.shape) < 0.1] = 0.0
    got = validation.mapped_graph(rt, with_self_loop(a, form), wc, form)
    ta = torch.from_numpy(a.astype(np.float64))[None]
    tw = torch.from_numpy(wc.astype(np.float64)).reshape(1, 2, 9, h, w)
    for oracle in (graph.dense_mapped_graph, graph.sparse_mapped_graph):
        ref = oracle(ta, tw, form).reshape(18, h, w).numpy()
        assert_close(got, ref)


# -- vector kernels: row tails, vector width, scratch ------------------------------------

@pytest.mark.opencl_portable
@pytest.mark.parametrize("h, w", [(4, 19), (3, 8), (2, 17)])
def test_vector_row_tails_match_references(rt, h, w):
    """Rows of whole vectors plus a tail (w = 19: 2 x 8 + 3), and exactly one vector."""
    rng = np.random.default_rng(h * 31 + w)
    q = rng.standard_normal((64, h, w)).astype(np.float32)
    k = rng.standard_normal((64, h, w)).astype(np.float32)
    la_w = rng.standard_normal((1, 49)).astype(np.float32) / 7
    a, conf = validation.attention(rt, q, k, la_w, [0.5], True)
    ref_a, ref_conf = ref_attention(q, k, la_w, np.array([0.5]), True)
    assert_close(a, ref_a)
    assert_close(conf, ref_conf)
    a, wc = random_attention(rng, h, w), random_graph(rng, h, w)
    for form in giga_ops.FORMS:
        got = validation.mapped_graph(rt, with_self_loop(a, form), wc, form)
        assert_close(got, dense_mapped_graph(a, wc, form))
    e3 = rng.standard_normal((64, h, w)).astype(np.float32)
    weight = rng.standard_normal((64, 64)).astype(np.float32) / 8
    bias = rng.standard_normal(64).astype(np.float32)
    assert_close(validation.project(rt, e3, weight, bias),
                 np.einsum("oi,ihw->ohw", weight.astype(np.float64), e3) + bias[:, None, None])


def test_vector_width_16_gives_the_same_results(rt):
    h, w = 5, 21
    rng = np.random.default_rng(16)
    q = rng.standard_normal((64, h, w)).astype(np.float32)
    k = rng.standard_normal((64, h, w)).astype(np.float32)
    la_w = rng.standard_normal((1, 49)).astype(np.float32) / 7
    a, wc = random_attention(rng, h, w), random_graph(rng, h, w)
    results = []
    for width in (8, 16):
        results.append((validation.attention(rt, q, k, la_w, [0.0], False, vw=width),
                        validation.mapped_graph(rt, a, wc, "giga-tof-paper", vw=width)))
    (a8, c8), m8 = results[0]
    (a16, c16), m16 = results[1]
    assert_close(a16, a8.astype(np.float64))
    assert_close(c16, c8.astype(np.float64))
    assert_close(m16, dense_mapped_graph(a, wc, "giga-tof-paper"))
    assert_close(m8, dense_mapped_graph(a, wc, "giga-tof-paper"))
