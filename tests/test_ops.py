"""Each kernel of conv.cl, resample.cl and glr.cl against its torch counterpart on seeded
inputs: one helper, one line per case (tinygrad's test_ops pattern). Tolerance: float32,
1e-5 of max|ref| per op."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from giga_tof_train import models as ref

from giga_tof_cl import ops

RTOL = 1e-5


def check(ours, theirs, rtol=RTOL):
    theirs = np.asarray(theirs)
    assert ours.shape == theirs.shape
    scale = max(float(np.abs(theirs).max()), 1e-30)
    err = float(np.abs(ours - theirs).max())
    assert err <= rtol * scale, f"max abs err {err:.3g} > {rtol:g} * max|ref| {scale:.3g}"


def rand(shape, seed, scale=1.0):
    return (np.random.default_rng(seed).standard_normal(shape) * scale).astype(np.float32)


def t(a):
    return torch.from_numpy(np.ascontiguousarray(a))[None]


# ----------------------------------------------------------------------------- runners
def run_conv(rt, a, b, weight, bias, lrelu, tile=None):
    cin_a, h, w = a.shape
    cin_b = 0 if b is None else b.shape[0]
    cout = weight.shape[0]
    cw = ops.ConvWeights(rt, weight, bias, w, tile=tile)
    out = ops.alloc_blk(rt, cout, h, w)
    ops.conv3x3(rt, rt.upload(ops.to_blk(a)), None if b is None else rt.upload(ops.to_blk(b)),
                cw, out, cin_a, cin_b, h, w, lrelu).enqueue(rt.queue)
    flat = rt.download(out, (ops.blk_nbytes(cout, h, w) // 4,))
    # the zero border, padding channels and slack must survive (the next layer reads them)
    interior = ops.from_blk(flat, cout, h, w)
    assert np.array_equal(flat, ops.to_blk(interior)), "conv wrote outside the interior"
    return interior


def conv_case(rt, cin_a, cin_b, cout, h, w, lrelu=True, seed=0, tile=None):
    a = rand((cin_a, h, w), seed)
    b = rand((cin_b, h, w), seed + 1) if cin_b else None
    weight = rand((cout, cin_a + cin_b, 3, 3), seed + 2, 0.2)
    bias = rand((cout,), seed + 3)
    x = t(a) if b is None else torch.cat([t(a), t(b)], dim=1)
    want = F.conv2d(x, torch.from_numpy(weight), torch.from_numpy(bias), padding=1)
    if lrelu:
        want = ref.lrelu(want)
    check(run_conv(rt, a, b, weight, bias, lrelu, tile), want[0].numpy())


def run_blk(rt, launch_fn, a, out_c, oh, ow):
    out = ops.alloc_blk(rt, out_c, oh, ow)
    launch_fn(rt.upload(ops.to_blk(a)), out).enqueue(rt.queue)
    return ops.from_blk(rt.download(out, (ops.blk_nbytes(out_c, oh, ow) // 4,)), out_c, oh, ow)


def run_pl(rt, launches_fn, inputs, out_shape):
    bufs = [rt.upload(np.ascontiguousarray(a, np.float32)) for a in inputs]
    out = rt.alloc(int(np.prod(out_shape)) * 4)
    launches = launches_fn(*bufs, out)
    for launch in (launches if isinstance(launches, list) else [launches]):
        launch.enqueue(rt.queue)
    return rt.download(out, out_shape)


# ----------------------------------------------------------------------------- conv
def test_conv_2_to_16(rt): conv_case(rt, 2, 0, 16, 24, 40)
def test_conv_16_to_32_odd_width(rt): conv_case(rt, 16, 0, 32, 12, 21)
def test_conv_cat_128_to_64(rt): conv_case(rt, 64, 64, 64, 6, 10)
def test_conv_cat_96_to_20_no_act(rt): conv_case(rt, 64, 32, 20, 12, 20, lrelu=False)
def test_conv_96_to_2(rt): conv_case(rt, 64, 32, 2, 5, 7, lrelu=False)
def test_conv_heads_22_to_22(rt): conv_case(rt, 22, 0, 22, 6, 10, lrelu=False)
def test_conv_64_to_18_tiny(rt): conv_case(rt, 64, 0, 18, 1, 1, lrelu=False)
def test_conv_20_to_20_prime_width(rt): conv_case(rt, 20, 0, 20, 3, 53, lrelu=False)
def test_conv_partial_tile(rt): conv_case(rt, 16, 0, 16, 4, 37)


@pytest.mark.parametrize("cin,cout,h,w,store_full", [(16, 16, 8, 32, False), (16, 32, 6, 20, True),
                                                   (32, 64, 4, 10, True), (2, 16, 2, 2, True)])
def test_conv_fused_pool(rt, cin, cout, h, w, store_full):
    """conv + LeakyReLU with the 2x2 average pool fused (the encoder's e0.1-e2.1): the
    pooled output, and the full one when stored, equal torch's."""
    a = rand((cin, h, w), 50)
    weight, bias = rand((cout, cin, 3, 3), 51, 0.2), rand((cout,), 52)
    full = ref.lrelu(F.conv2d(t(a), torch.from_numpy(weight), torch.from_numpy(bias), padding=1))
    cw = ops.ConvWeights(rt, weight, bias, w, even=True)
    out, pooled = ops.alloc_blk(rt, cout, h, w), ops.alloc_blk(rt, cout, h // 2, w // 2)
    ops.conv3x3(rt, rt.upload(ops.to_blk(a)), None, cw, out, cin, 0, h, w, True,
                pooled=pooled, store_full=store_full).enqueue(rt.queue)
    flat = rt.download(pooled, (ops.blk_nbytes(cout, h // 2, w // 2) // 4,))
    got = ops.from_blk(flat, cout, h // 2, w // 2)
    assert np.array_equal(flat, ops.to_blk(got)), "pool wrote outside the interior"
    check(got, F.avg_pool2d(full, 2)[0].numpy())
    got_full = ops.from_blk(rt.download(out, (ops.blk_nbytes(cout, h, w) // 4,)), cout, h, w)
    if store_full:
        check(got_full, full[0].numpy())
    else:
        assert not got_full.any()


def test_conv_tile_divides_blocks():
    for cout in (2, 16, 18, 20, 32, 64):
        for width in (1, 5, 37, 40, 53, 320):
            for gpu in (False, True):
                nb, xt = ops.conv_tile(cout, width, gpu=gpu)
                assert ops.blocks(cout) % nb == 0 and 1 <= xt <= 20
                assert not gpu or nb * xt <= 2      # <= 32 accumulator registers
            assert ops.conv_tile(cout, width + width % 2, even=True, gpu=True)[1] % 2 == 0


@pytest.mark.parametrize("cin_a,cin_b,cout,h,w", [(16, 0, 32, 12, 21), (64, 32, 22, 6, 10),
                                                  (2, 0, 16, 1, 1)])
def test_conv_gpu_tile(rt, cin_a, cin_b, cout, h, w):
    """The tile a GPU device gets (ops.conv_tile gpu=True), run here on the CPU device:
    the same kernel source, so the same results."""
    conv_case(rt, cin_a, cin_b, cout, h, w, tile=ops.conv_tile(cout, w, gpu=True))


# ----------------------------------------------------------------------------- resample
def up_blk_case(rt, c, h, w):
    a = rand((c, h, w), 6)
    got = run_blk(rt, lambda s, d: ops.upsample_blk(rt, s, d, c, h, w, 2 * h, 2 * w),
                  a, c, 2 * h, 2 * w)
    check(got, ref.up2(t(a))[0].numpy())


def test_up2_blk_64(rt): up_blk_case(rt, 64, 3, 5)
def test_up2_blk_from_1x1(rt): up_blk_case(rt, 64, 1, 1)
def test_up2_blk_wide(rt): up_blk_case(rt, 64, 12, 20)


def table_up_case(rt, c, h, w, factor, src_blk):
    """The engine's separable form: x step (from PL or BLK) then y step, by tables."""
    a = rand((c, h, w), 30 + factor)
    tx = ops.ResampleTable(rt, ops.up_matrix(w, factor))
    ty = ops.ResampleTable(rt, ops.up_matrix(h, factor))
    rows = rt.alloc(c * h * factor * w * 4)
    out = rt.alloc(c * factor * h * factor * w * 4)
    src = rt.upload(ops.to_blk(a) if src_blk else a)
    for launch in (ops.resample_x(rt, src, rows, tx, c, h, w, src_blk=src_blk),
                   ops.resample_y(rt, rows, out, ty, c, h, factor * w)):
        launch.enqueue(rt.queue)
    got = rt.download(out, (c, factor * h, factor * w))
    want = ref.up8(t(a)) if factor == 8 else F.interpolate(
        t(a), scale_factor=factor, mode="bilinear", align_corners=True)
    check(got, want[0].numpy())


def test_table_up2_from_blk(rt): table_up_case(rt, 22, 12, 20, 2, True)
def test_table_up2_from_blk_1x1(rt): table_up_case(rt, 2, 1, 1, 2, True)
def test_table_up4_pl(rt): table_up_case(rt, 3, 5, 7, 4, False)
def test_table_up8_is_up2_three_times(rt): table_up_case(rt, 18, 3, 5, 8, False)
def test_table_up8_wide(rt): table_up_case(rt, 1, 4, 40, 8, False)


def test_up8_table_has_three_taps():
    for n in (1, 2, 3, 30, 53):
        m = ops.up_matrix(n, 8)
        assert m.shape == (8 * n, n) and max(np.count_nonzero(r) for r in m) <= 3
        np.testing.assert_allclose(m.sum(axis=1), 1.0, rtol=1e-6)


@pytest.mark.parametrize("paper", [False, True])
def test_fuse_up8_rows(rt, paper):
    """Fusion reading up8(conf), up8(mapped) as x-resampled rows + the y table (the
    engine's path) equals fusing torch's up8 of them."""
    h8, w8 = 2, 3
    h, w = 8 * h8, 8 * w8
    G = rand((20, h, w), 40, 2.0)
    conf = torch.sigmoid(t(rand((1, h8, w8), 41))).numpy()[0]
    mapped = np.abs(rand((18, h8, w8), 42))
    taps, _ = ref.split_guide(t(G))
    conf_up, mapped_up = ref.up8(t(conf)), ref.up8(t(mapped)).reshape(1, 2, 9, h, w)
    fuse = ref.fuse_paper if paper else ref.fuse_release
    want = fuse(taps, conf_up, mapped_up)[0].numpy()
    tx = ops.ResampleTable(rt, ops.up_matrix(w8, 8))
    rows = (ops.ResampleTable(rt, ops.up_matrix(h8, 8)), h8)
    c_rows, m_rows = rt.alloc(h8 * w * 4), rt.alloc(18 * h8 * w * 4)

    def launches(g, c, m, out):
        seq = [ops.resample_x(rt, c, c_rows, tx, 1, h8, w8),
               ops.resample_x(rt, m, m_rows, tx, 18, h8, w8)]
        if paper:
            return seq + [ops.fuse_paper(rt, g, c_rows, m_rows, out, rt.alloc(2 * h * w * 4),
                                         rt.alloc(2 * h * w * 4), h, w, 10.0, rows=rows)]
        return seq + [ops.fuse_release(rt, g, c_rows, m_rows, out, h, w, rows=rows)]
    check(run_pl(rt, launches, [G, conf, mapped], (2, 9, h, w)), want)


@pytest.mark.parametrize("h,w", [(17, 30), (8, 8), (1, 1), (24, 40)])
def test_pad_edge_matches_reference(rt, h, w):
    from giga_tof_cl.padding import padded_size
    a = rand((2, h, w), 10)
    H, W = padded_size(h), padded_size(w)
    want = ref.pad_input(t(a))[0][0].numpy()
    got_blk = run_blk(rt, lambda s, d: ops.pad_edge_pl_to_blk(rt, rt.upload(a), d, 2, h, w, H, W),
                      a, 2, H, W)
    assert np.array_equal(got_blk, want)
    got_pl = run_pl(rt, lambda s, d: ops.pad_edge_pl(rt, s, d, 2, h, w, H, W), [a], (2, H, W))
    assert np.array_equal(got_pl, want)
    back = run_pl(rt, lambda s, d: ops.crop_pl(rt, s, d, 2, H, W, h, w), [want], (2, h, w))
    assert np.array_equal(back, a)


# ----------------------------------------------------------------------------- glr
def test_stencil_softmax_guide(rt):
    G = rand((20, 6, 10), 11, 3.0)
    got = run_pl(rt, lambda s, d: ops.stencil_softmax(rt, s, d, 10, 6, 10), [G], (2, 9, 6, 10))
    check(got, ref.split_guide(t(G))[0].softmax(dim=2)[0].numpy())


def test_stencil_softmax_reference_graph(rt):
    R = rand((18, 3, 5), 12, 3.0)
    got = run_pl(rt, lambda s, d: ops.stencil_softmax(rt, s, d, 9, 3, 5), [R], (2, 9, 3, 5))
    check(got, ref.stack_components(t(R)).softmax(dim=2)[0].numpy())


def test_sigmoid(rt):
    a = rand((2, 5, 7), 13, 4.0)
    check(run_pl(rt, lambda s, d: ops.sigmoid_pl(rt, s, d, a.size), [a], a.shape),
          torch.sigmoid(t(a))[0].numpy())


@pytest.mark.parametrize("h,w", [(8, 8), (24, 40), (3, 5)])
def test_glr_release_iterations(rt, h, w):
    x0 = rand((2, h, w), 14)
    mu = torch.sigmoid(t(rand((2, h, w), 15))).numpy()[0]
    G = rand((20, h, w), 16, 2.0)
    kernel = ref.split_guide(t(G))[0].softmax(dim=2)[0].numpy()
    want = ref.glr_release(t(x0), t(kernel), t(mu), ref.split_guide(t(G))[1], 5, 0.1)[0].numpy()

    def launches(x0b, mub, kb, gb, out):
        a, b = rt.alloc(x0.nbytes), rt.alloc(x0.nbytes)
        seq, src = [], x0b
        for i in range(5):
            dst = out if i == 4 else (a if i % 2 == 0 else b)
            seq.append(ops.glr_iteration(rt, src, x0b, mub, kb, gb, dst, h, w, 0.1, i == 4))
            src = dst
        return seq
    check(run_pl(rt, launches, [x0, mu, kernel, G], (2, h, w)), want, 1e-5)


@pytest.mark.parametrize("h,w,band,n", [(8, 8, 16, 5), (40, 24, 16, 5), (37, 16, 4, 5),
                                         (3, 5, 2, 1), (24, 40, 8, 3)])
def test_glr_fused(rt, h, w, band, n):
    """All iterations in one launch over row bands with halos (last band partial, band
    smaller than the halo, one iteration) equal torch's iterations."""
    x0 = rand((2, h, w), 44)
    mu = torch.sigmoid(t(rand((2, h, w), 45))).numpy()[0]
    G = rand((20, h, w), 46, 2.0)
    kernel = ref.split_guide(t(G))[0].softmax(dim=2)[0].numpy()
    want = ref.glr_release(t(x0), t(kernel), t(mu), ref.split_guide(t(G))[1], n, 0.1)[0].numpy()

    def launches(x0b, mub, kb, gb, out):
        scratch = rt.alloc(ops.glr_fused_scratch_nbytes(h, w, n, band))
        return ops.glr_fused(rt, x0b, mub, kb, gb, out, scratch, h, w, 0.1, n, band=band)
    check(run_pl(rt, launches, [x0, mu, kernel, G], (2, h, w)), want, 1e-5)


@pytest.mark.parametrize("h,w,band", [(8, 8, 16), (37, 16, 4), (24, 40, 16)])
def test_glr_paper_fused(rt, h, w, band):
    """The paper's GLR with each component's inner iterations in one banded launch."""
    y = rand((2, h, w), 53)
    weights = np.abs(rand((2, 9, h, w), 54, 0.3))
    lambda0 = 10 * torch.sigmoid(t(rand((2, h, w), 55))).numpy()[0]
    lam = np.array([[0.3, -0.7]], np.float32)
    want = ref.glr_paper(t(y), t(weights), t(lambda0), torch.from_numpy(lam), 3, 10.0)[0].numpy()

    def launches(yb, wb, db, l0b, out):
        band_scratch = rt.alloc(ops.paper_glr_fused_scratch_nbytes(h, w, 3, band))
        return ops.paper_glr(rt, yb, wb, db, l0b, lam, out, h, w, 3, 10.0,
                             [rt.alloc(y.nbytes) for _ in range(3)], band_scratch, band)
    check(run_pl(rt, launches, [y, weights, weights.sum(axis=1), lambda0], (2, h, w)), want, 1e-5)


def test_fuse_release(rt):
    h, w = 8, 16
    G, conf = rand((20, h, w), 17, 2.0), torch.sigmoid(t(rand((1, h, w), 18))).numpy()[0]
    mapped = np.abs(rand((2, 9, h, w), 19))
    want = ref.fuse_release(ref.split_guide(t(G))[0], t(conf), t(mapped))[0].numpy()
    got = run_pl(rt, lambda g, c, m, d: ops.fuse_release(rt, g, c, m, d, h, w),
                 [G, conf, mapped], (2, 9, h, w))
    check(got, want)


def test_fuse_release_kernel_sums_to_one(rt):
    h, w = 3, 5
    G, conf = rand((20, h, w), 26, 2.0), np.ones((1, h, w), np.float32)
    mapped = np.abs(rand((2, 9, h, w), 27))
    got = run_pl(rt, lambda g, c, m, d: ops.fuse_release(rt, g, c, m, d, h, w),
                 [G, conf, mapped], (2, 9, h, w))
    np.testing.assert_allclose(got.sum(axis=1), 1.0, rtol=1e-6)


def test_fuse_paper(rt):
    h, w = 8, 16
    G, conf = rand((20, h, w), 20, 2.0), torch.sigmoid(t(rand((1, h, w), 21))).numpy()[0]
    mapped = np.abs(rand((2, 9, h, w), 22))
    taps, _bias = ref.split_guide(t(G))
    weights = ref.fuse_paper(taps, t(conf), t(mapped))

    def launches(g, c, m, out):
        return ops.fuse_paper(rt, g, c, m, out, rt.alloc(2 * h * w * 4), rt.alloc(2 * h * w * 4),
                              h, w, 10.0)
    check(run_pl(rt, launches, [G, conf, mapped], (2, 9, h, w)), weights[0].numpy())


@pytest.mark.parametrize("h,w", [(8, 8), (5, 7)])
def test_glr_paper_two_stages(rt, h, w):
    y = rand((2, h, w), 23)
    weights = np.abs(rand((2, 9, h, w), 24, 0.3))
    lambda0 = 10 * torch.sigmoid(t(rand((2, h, w), 25))).numpy()[0]
    lam = np.array([[0.3, -0.7]], np.float32)
    want = ref.glr_paper(t(y), t(weights), t(lambda0), torch.from_numpy(lam), 3, 10.0)[0].numpy()
    degree = weights.sum(axis=1)

    def launches(yb, wb, db, l0b, out):
        return ops.paper_glr(rt, yb, wb, db, l0b, lam, out, h, w, 3, 10.0, [rt.alloc(y.nbytes) for _ in range(3)])
    check(run_pl(rt, launches, [y, weights, degree, lambda0], (2, h, w)), want, 1e-5)
