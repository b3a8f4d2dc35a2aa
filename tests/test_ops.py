"""The kernels of conv.cl, resample.cl and glr.cl against their torch counterparts: every
row of validate's kernel table for them (giga_tof_train.validate: the same inputs, engine
forms, references and comparison) at small sizes, then the same engine forms and
references at shapes the table does not reach (odd widths, partial tiles, other bands and
vector widths). Tolerance: float32, 1e-5 of max|ref| per op."""
from unittest import mock

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from giga_tof_train import models as ref
from giga_tof_train import validate as validation
from giga_tof_train.validate import KernelCheck, normal

from giga_tof_cl import ops

# the smallest input (H/8 = 1 x 1) and one that is not a multiple of 8
SIZES = [validation.Size(1, 1), validation.Size(17, 30)]
CHECKS = [*validation.RESAMPLE_CHECKS, *validation.CONV_CHECKS, *validation.GLR_CHECKS]


def assert_passes(rows):
    failed = [r for r in rows if not r.passed]
    assert rows and not failed, failed


def t(a):
    return torch.from_numpy(np.ascontiguousarray(a))[None]


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s.w}x{s.h}")
@pytest.mark.parametrize("check", CHECKS, ids=lambda c: c.name)
def test_kernel_matches_reference(rt, check, size):
    assert_passes(check.at(rt, size))


# ----------------------------------------------------------------------------- conv
def conv_case(rt, cin_a, cin_b, cout, h, w, lrelu=True, seed=0, tile=None):
    rng = np.random.default_rng(seed)
    args = (normal(rng, cin_a, h, w), normal(rng, cin_b, h, w) if cin_b else None,
            normal(rng, cout, cin_a + cin_b, 3, 3, scale=0.2), normal(rng, cout), lrelu)
    conv = KernelCheck("conv3x3", None, lambda rt, *a: validation.conv3x3(rt, *a, tile=tile),
                       validation.torch_conv3x3)
    assert_passes(conv.run(rt, args))
    # the zero border, padding channels and slack must survive (the next layer reads them)
    (flat,) = validation.conv3x3_blk(rt, *args, tile=tile)
    assert np.array_equal(flat, ops.to_blk(ops.from_blk(flat, cout, h, w))), \
        "conv wrote outside the interior"


def test_conv_2_to_16(rt): conv_case(rt, 2, 0, 16, 24, 40)
def test_conv_16_to_32_odd_width(rt): conv_case(rt, 16, 0, 32, 12, 21)
def test_conv_cat_128_to_64(rt): conv_case(rt, 64, 64, 64, 6, 10)
def test_conv_cat_96_to_20_no_act(rt): conv_case(rt, 64, 32, 20, 12, 20, lrelu=False)
def test_conv_96_to_2(rt): conv_case(rt, 64, 32, 2, 5, 7, lrelu=False)
def test_conv_heads_22_to_22(rt): conv_case(rt, 22, 0, 22, 6, 10, lrelu=False)
def test_conv_64_to_18_tiny(rt): conv_case(rt, 64, 0, 18, 1, 1, lrelu=False)
@pytest.mark.opencl_portable
def test_conv_20_to_20_prime_width(rt): conv_case(rt, 20, 0, 20, 3, 53, lrelu=False)
@pytest.mark.opencl_portable
def test_conv_partial_tile(rt): conv_case(rt, 16, 0, 16, 4, 37)


@pytest.mark.parametrize("cin,cout,h,w,store_full", [(16, 16, 8, 32, False), (16, 32, 6, 20, True),
                                                   (32, 64, 4, 10, True), (2, 16, 2, 2, True)])
def test_conv_fused_pool(rt, cin, cout, h, w, store_full):
    """conv + LeakyReLU with the 2x2 average pool fused (the encoder's e0.1-e2.1): the
    pooled output, and the full one when stored, equal torch's."""
    rng = np.random.default_rng(50)
    args = (normal(rng, cin, h, w), None, normal(rng, cout, cin, 3, 3, scale=0.2),
            normal(rng, cout), True)
    flags = {"pool": True, "store_full": store_full}
    pooled = KernelCheck("conv3x3 + pool", None,
                         lambda rt, *a: validation.conv3x3(rt, *a, **flags),
                         lambda *a: validation.torch_conv3x3(*a, **flags),
                         parts=("", "(full)") if store_full else ("",))
    assert_passes(pooled.run(rt, args))
    full, pool = validation.conv3x3_blk(rt, *args, **flags)
    assert np.array_equal(pool, ops.to_blk(ops.from_blk(pool, cout, h // 2, w // 2))), \
        "pool wrote outside the interior"
    assert store_full or not full.any()


def test_conv_tile_divides_blocks():
    for cout in (2, 16, 18, 20, 32, 64):
        for width in (1, 5, 37, 40, 53, 320):
            for gpu in (False, True):
                nb, xt = ops.conv_tile(cout, width, gpu=gpu)
                assert ops.blocks(cout) % nb == 0 and 1 <= xt <= 20
                assert not gpu or nb * xt <= 2      # <= 32 accumulator registers
            assert ops.conv_tile(cout, width + width % 2, even=True, gpu=True)[1] % 2 == 0


@pytest.mark.opencl_portable
@pytest.mark.parametrize("cin_a,cin_b,cout,h,w", [(16, 0, 32, 12, 21), (64, 32, 22, 6, 10),
                                                  (2, 0, 16, 1, 1)])
def test_conv_gpu_tile(rt, cin_a, cin_b, cout, h, w):
    """The tile a GPU device gets (ops.conv_tile gpu=True), run here on the CPU device:
    the same kernel source, so the same results."""
    conv_case(rt, cin_a, cin_b, cout, h, w, tile=ops.conv_tile(cout, w, gpu=True))


# ----------------------------------------------------------------------------- resample
@pytest.mark.parametrize("h,w", [(3, 5), (1, 1), (12, 20)])
def test_up2_blk(rt, h, w):
    check = validation.named("upsample_blk x2")
    assert_passes(check.run(rt, (normal(np.random.default_rng(6), 64, h, w), 2 * h, 2 * w)))


@pytest.mark.opencl_portable
@pytest.mark.parametrize("c,h,w,factor,src_blk", [(22, 12, 20, 2, True), (2, 1, 1, 2, True),
                                                  (3, 5, 7, 4, False), (18, 3, 5, 8, False),
                                                  (1, 4, 40, 8, False)])
def test_table_upsampling(rt, c, h, w, factor, src_blk):
    """The engine's separable form: x step (from PL or BLK) then y step, by tables, equals
    torch's bilinear upsampling (up8: up2 three times)."""
    up = KernelCheck(
        f"resample_x + resample_y up{factor}", None,
        lambda rt, a: validation.resample_y(rt, validation.resample_x(rt, a, factor, src_blk),
                                            factor),
        lambda a: ref.up8(t(a))[0] if factor == 8 else F.interpolate(
            t(a), scale_factor=factor, mode="bilinear", align_corners=True)[0])
    assert_passes(up.run(rt, (normal(np.random.default_rng(30 + factor), c, h, w),)))


def test_up8_table_has_three_taps():
    for n in (1, 2, 3, 30, 53):
        m = ops.up_matrix(n, 8)
        assert m.shape == (8 * n, n) and max(np.count_nonzero(r) for r in m) <= 3
        np.testing.assert_allclose(m.sum(axis=1), 1.0, rtol=1e-6)


@pytest.mark.opencl_portable
@pytest.mark.parametrize("h,w", [(17, 30), (8, 8), (1, 1), (24, 40)])
def test_pad_edge_is_exact(rt, h, w):
    """The padding rule and the crop back move values: bitwise equal to the reference."""
    from giga_tof_cl.padding import padded_size
    a = normal(np.random.default_rng(10), 2, h, w)
    H, W = padded_size(h), padded_size(w)
    want = ref.pad_input(t(a))[0][0].numpy()
    assert np.array_equal(validation.pad_edge_pl_to_blk(rt, a, H, W), want)
    assert np.array_equal(validation.pad_edge_pl(rt, a, H, W), want)
    assert np.array_equal(validation.crop_pl(rt, want, h, w), a)


@pytest.mark.parametrize("h,w", [(3, 5), (30, 40)])
def test_resample_x_of_two_tensors_is_the_two_steps(rt, h, w):
    """up8's x step of conf and the mapped graph in one launch (resample_x then=...)
    equals the two launches bitwise."""
    rng = np.random.default_rng(16)
    conf, mapped = normal(rng, 1, h, w), normal(rng, 18, h, w)
    want = [validation.resample_x(rt, a, 8) for a in (conf, mapped)]
    table = ops.ResampleTable(rt, ops.up_matrix(w, 8))
    try:
        got = ops.run_numpy(
            rt, lambda c, m, cr, mr: ops.resample_x(rt, c, cr, table, 1, h, w, then=(m, mr, 18)),
            [conf, mapped], [(1, h, 8 * w), (18, h, 8 * w)])
    finally:
        rt.free(table.index)
        rt.free(table.weight)
    for g, ref_rows in zip(got, want):
        np.testing.assert_array_equal(g, ref_rows)


@pytest.mark.parametrize("h,w", [(3, 8), (12, 40)])
def test_resample_y_mu_then_bias_is_the_two_steps(rt, h, w):
    """mu (sigmoid of channels 20, 21) and the GLR's bias (channels 9, 19) in one launch
    (resample_y then=...) equal the two launches bitwise."""
    rows = normal(np.random.default_rng(15), 22, h, w, scale=3.0)
    mu = validation.resample_y(rt, rows, 2, channels=2, first=20, sigmoid=True)
    bias = validation.resample_y(rt, rows, 2, channels=2, first=9, step=10)
    table = ops.ResampleTable(rt, ops.up_matrix(h, 2))
    try:
        (both,) = ops.run_numpy(
            rt, lambda s, d: ops.resample_y(rt, s, d, table, 2, h, w, first=20, sigmoid=True,
                                            then=(2, 9, 10)),
            [rows], [(4, 2 * h, w)])
    finally:
        rt.free(table.index)
        rt.free(table.weight)
    np.testing.assert_array_equal(both[:2], mu)
    np.testing.assert_array_equal(both[2:], bias)


# ----------------------------------------------------------------------------- glr
def test_stencil_softmax_reference_graph(rt):
    """9 logits per component with no bias channel between them (group 9)."""
    R = normal(np.random.default_rng(12), 18, 3, 5, scale=3.0)
    softmax = KernelCheck("stencil_softmax group 9", None,
                          lambda rt, r: validation.stencil_softmax(rt, r, 9),
                          lambda r: ref.stack_components(t(r)).softmax(dim=2)[0])
    assert_passes(softmax.run(rt, (R,)))


@pytest.mark.opencl_portable
def test_resample_sigmoid_scalar_width(rt):
    """mu's y step with its logistic at a width of 7: not a multiple of 8, the scalar
    (VW = 1) form."""
    heads = normal(np.random.default_rng(13), 22, 3, 7, scale=4.0)
    assert_passes(validation.named("resample_y up2 + sigmoid (channels 20, 21)").run(
        rt, (heads, validation._up_along(heads, 2, "x"))))


def glr_inputs(h, w, seed):
    return validation.glr_release_inputs(np.random.default_rng(seed), h, w)


@pytest.mark.parametrize("h,w", [(8, 8), (24, 40), (3, 5)])
def test_glr_release_iterations(rt, h, w):
    assert_passes(validation.named("glr_iteration x5 + bias").run(rt, glr_inputs(h, w, 14)))


@pytest.mark.opencl_portable
@pytest.mark.parametrize("h,w,band,n", [(8, 8, 16, 5), (40, 24, 16, 5), (37, 16, 4, 5),
                                         (3, 5, 2, 1), (24, 40, 8, 3)])
def test_glr_fused(rt, h, w, band, n):
    """All iterations in one launch over row bands with halos (last band partial, band
    smaller than the halo, one iteration) equal torch's iterations."""
    glr = KernelCheck(
        "glr_fused", None,
        lambda rt, *a: validation.glr_release(rt, *a, fused=True, iterations=n, band=band),
        lambda *a: validation.torch_glr_release(*a, fused=True, iterations=n))
    assert_passes(glr.run(rt, glr_inputs(h, w, 44)))


@pytest.mark.parametrize("h,w", [(8, 32), (21, 48)])
def test_glr_kernels_16_pixels_a_vector_equal_8(rt, h, w):
    """VW 16 (ops.glr_vector_width, rows in multiples of 16 on CPU devices) gives the values
    of VW 8 bitwise: the GLR with and without the temporal term, fused and per iteration,
    the softmax, the fusion and the paper's GLR."""
    rng = np.random.default_rng(71)
    inputs = validation._temporal_glr_inputs_at(rng, validation.Size(h, w))
    paper = paper_inputs(h, w, 72)
    fusion = (normal(rng, 20, h, w, scale=2.0), np.abs(normal(rng, 1, h, w)),
              np.abs(normal(rng, 18, h, w, scale=0.5)))
    logits = normal(rng, 20, h, w, scale=2.0)

    def outputs():
        x0, mu, kernel, bias, r, tau, log_sigma = inputs
        return [validation.glr_release(rt, x0, mu, kernel, bias, fused, band=4,
                                       temporal=temporal)
                for fused in (True, False) for temporal in ((), (r, tau, log_sigma))] + [
            validation.paper_glr(rt, *paper, fused=True, band=4),
            validation.fuse_release(rt, *fusion), validation.stencil_softmax(rt, logits, 10)]

    wide = outputs()
    assert ops.glr_vector_width(rt, w) == (16 if rt.device.type & rt.cl.device_type.CPU else 8)
    with mock.patch.object(ops, "glr_vector_width", return_value=8):
        narrow = outputs()
    for a, b in zip(wide, narrow):
        for x, y in zip(a if isinstance(a, tuple) else (a,), b if isinstance(b, tuple) else (b,)):
            np.testing.assert_array_equal(x, y)


def paper_inputs(h, w, seed):
    return validation.paper_glr_inputs(np.random.default_rng(seed), h, w)


@pytest.mark.opencl_portable
@pytest.mark.parametrize("h,w,band", [(8, 8, 16), (37, 16, 4), (24, 40, 16)])
def test_glr_paper_fused(rt, h, w, band):
    """The paper's GLR with each component's inner iterations in one banded launch."""
    glr = KernelCheck("paper_glr_fused", None,
                      lambda rt, *a: validation.paper_glr(rt, *a, fused=True, band=band),
                      lambda *a: validation.torch_paper_glr(*a, fused=True))
    assert_passes(glr.run(rt, paper_inputs(h, w, 53)))


@pytest.mark.parametrize("h,w", [(8, 8), (5, 7)])
def test_glr_paper_two_stages(rt, h, w):
    assert_passes(validation.named("paper_glr_iteration + paper_lambda (3 + 3 iterations)")
                  .run(rt, paper_inputs(h, w, 23)))


@pytest.mark.opencl_portable
def test_fuse_release_kernel_sums_to_one(rt):
    rng = np.random.default_rng(26)
    G, conf = normal(rng, 20, 3, 5, scale=2.0), np.ones((1, 3, 5), np.float32)
    got = validation.fuse_release(rt, G, conf, np.abs(normal(rng, 18, 3, 5)))
    np.testing.assert_allclose(got.sum(axis=1), 1.0, rtol=1e-6)
