"""kernels/winograd.cl (Winograd F(2x2, 3x3) and F(4x4, 3x3)) against torch conv2d (+ LeakyReLU,
+ the fused 2x2 average pool), at the shapes the engine runs them and at the edges of their
tiling: partial input and output blocks, a cat of two inputs, a last work-item whose tiles
run past the row, tile shapes `giga-tof tune` times; then the choice between them and the
direct kernel."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from giga_tof_cl import ops

TOL = 1e-5      # of max|ref|, validate's per-kernel tolerance


def _case(rt, cin_a, cin_b, cout, h, w, lrelu=True, pool=False, store_full=True, tile=None,
          variant=ops.WINOGRAD, seed=0):
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((cin_a, h, w)).astype(np.float32)
    b = rng.standard_normal((cin_b, h, w)).astype(np.float32) if cin_b else None
    weight = (rng.standard_normal((cout, cin_a + cin_b, 3, 3)) / np.sqrt(9 * (cin_a + cin_b))
              ).astype(np.float32)
    bias = rng.standard_normal(cout).astype(np.float32)
    cw = ops.ConvWeights(rt, weight, bias, w, tile=tile, even=pool, height=h, variant=variant)
    assert cw.variant == variant
    inputs = [ops.to_blk(a)] + ([] if b is None else [ops.to_blk(b)])
    n = len(inputs)
    outs = [(ops.blk_nbytes(cout, h, w) // ops.F32,)] + (
        [(ops.blk_nbytes(cout, h // 2, w // 2) // ops.F32,)] if pool else [])
    try:
        flats = ops.run_numpy(
            rt, lambda *bufs: ops.conv3x3(rt, bufs[0], bufs[1] if b is not None else None, cw,
                                          bufs[n], cin_a, cin_b, h, w, lrelu,
                                          pooled=bufs[n + 1] if pool else None,
                                          store_full=store_full),
            inputs, outs, zero_outputs=True)
    finally:
        rt.free(cw.weight)
        rt.free(cw.bias)
    x = torch.from_numpy(a if b is None else np.concatenate([a, b]))[None]
    ref = F.conv2d(x, torch.from_numpy(weight), torch.from_numpy(bias), padding=1)
    ref = F.leaky_relu(ref, 0.01) if lrelu else ref
    full = ops.from_blk(flats[0], cout, h, w)
    if store_full or not pool:
        want = ref[0].numpy()
        assert np.abs(full - want).max() <= TOL * np.abs(want).max()
        # border, padding channels and slack stay zero
        inside = ops.to_blk(full)
        np.testing.assert_array_equal(flats[0][inside == 0], 0)
    else:
        assert not flats[0].any()
    if pool:
        want = F.avg_pool2d(ref, 2)[0].numpy()
        got = ops.from_blk(flats[1], cout, h // 2, w // 2)
        assert np.abs(got - want).max() <= TOL * np.abs(want).max()
        np.testing.assert_array_equal(flats[1][ops.to_blk(got) == 0], 0)
    return cw


F2, F4 = ops.WINOGRAD, ops.WINOGRAD4


@pytest.mark.parametrize("variant,cin_a,cin_b,cout,h,w,lrelu", [
    (F2, 64, 64, 64, 6, 10, True),       # d0.0: a cat of two inputs
    (F2, 64, 32, 22, 12, 20, True),      # heads.0: 22 channels in two blocks
    (F2, 22, 0, 22, 6, 14, False),       # heads.1: a partial input block
    (F2, 64, 0, 18, 4, 6, False),        # ref_graph.0, 18 channels
    (F2, 2, 0, 16, 8, 8, True),          # 2 input channels
    (F2, 40, 8, 32, 2, 2, True),         # one tile; partial blocks in a and b
    (F2, 32, 0, 32, 8, 26, True),        # 13 tiles a row: the last work-item runs past it
    (F4, 32, 32, 64, 8, 12, True),       # a cat of two inputs
    (F4, 22, 0, 22, 12, 20, False),      # heads.1: partial blocks
    (F4, 16, 0, 16, 4, 4, True),         # one tile
    (F4, 64, 0, 18, 8, 44, False),       # 11 tiles a row: the last work-item runs past it
    (F4, 2, 0, 16, 8, 8, True),          # 2 input channels
    (F4, 64, 64, 64, 8, 12, True),       # d0.0: 128 input channels, 8 blocks
    (F4, 64, 32, 22, 12, 20, True),      # heads.0
    # partial tiles: sizes that are not multiples of the tile (the zero border is read)
    (F4, 64, 0, 64, 30, 40, True),       # e3.0's 30 rows
    (F4, 18, 0, 18, 7, 9, False),
    (F4, 16, 16, 32, 1, 1, True),
    (F4, 64, 64, 64, 3, 5, True),
    (F2, 22, 0, 22, 13, 21, False),
    # the packed last block (ops.winograd_pack): 2, 4 and 8 input channels a vector
    (F4, 64, 32, 24, 8, 12, True),       # giga-tof-st's heads.0: 16 + 8
    (F4, 64, 32, 20, 8, 12, True),       # the paper form's heads.0: 16 + 4
    (F4, 20, 0, 20, 8, 12, False),       # its heads.1: a partial input block of 4
    (F4, 40, 8, 22, 8, 12, True),        # a partial block in a (8 of 16), then b
    (F4, 13, 0, 3, 8, 12, True),         # one block of 3 channels (4 lanes), odd inputs
    (F4, 16, 0, 2, 4, 8, False),         # one block of 2 channels
    (F2, 22, 0, 22, 6, 10, True),
])
def test_winograd_matches_torch(rt, variant, cin_a, cin_b, cout, h, w, lrelu):
    _case(rt, cin_a, cin_b, cout, h, w, lrelu, variant=variant)


@pytest.mark.parametrize("store_full", [True, False])
@pytest.mark.parametrize("variant,cin,cout,h,w", [
    (F2, 32, 32, 8, 26), (F2, 64, 64, 6, 10), (F2, 16, 16, 4, 4),
    (F4, 32, 32, 8, 28), (F4, 16, 16, 4, 4), (F4, 64, 64, 12, 8), (F4, 16, 16, 10, 14),
    (F4, 32, 32, 6, 10)])
def test_winograd_fused_pool(rt, variant, cin, cout, h, w, store_full):
    _case(rt, cin, 0, cout, h, w, pool=True, store_full=store_full, variant=variant)


@pytest.mark.parametrize("variant,tile", [(F2, (1, 3)), (F2, (1, 8)), (F2, (2, 2)),
                                          (F2, (2, 7)), (F2, (4, 4)), (F4, (1, 3)),
                                          (F4, (2, 4)), (F4, (4, 2))])
def test_winograd_tiles(rt, variant, tile):
    """Every tile shape gives the same operation (64 output channels: 4 blocks)."""
    _case(rt, 48, 16, 64, 8, 28, tile=tile, variant=variant)


def test_every_variant_writes_only_the_interior(rt):
    """The direct and the Winograd kernels: the same values (to rounding), nothing written
    to the border, the padding channels or the slack."""
    for variant in (ops.DIRECT, F2, F4):
        _case(rt, 32, 0, 20, 12, 16, variant=variant, seed=4)


@pytest.mark.parametrize("variant", [F2, F4])
def test_winograd_needs_the_height(rt, variant):
    weight = np.zeros((16, 32, 3, 3), np.float32)
    with pytest.raises(ValueError, match="needs the layer's height"):
        ops.ConvWeights(rt, weight, np.zeros(16, np.float32), 10, variant=variant)


# B^T and A^T of F(2x2, 3x3) and F(4x4, 3x3) (winograd.cl)
TRANSFORMS = {
    2: (np.array([[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]]),
        np.array([[1, 1, 1, 0], [0, 1, -1, -1]])),
    4: (np.array([[4, 0, -5, 0, 1, 0], [0, -4, -4, 1, 1, 0], [0, 4, -4, -1, 1, 0],
                  [0, -2, -1, 2, 1, 0], [0, 2, -1, -2, 1, 0], [0, 4, 0, -5, 0, 1]]),
        np.array([[1, 1, 1, 1, 1, 0], [0, 1, -1, 2, -2, 0], [0, 1, 1, 4, 4, 0],
                  [0, 1, -1, 8, -8, 1]])),
}


def test_winograd_pack():
    """The last block is packed where it holds at most 8 used channels and the layer is
    one group of blocks; other layers run unpacked."""
    assert [ops.winograd_pack(c, 2) for c in (17, 18, 19, 20, 21, 22, 24, 25, 32)] == \
        [8, 8, 4, 4, 2, 2, 2, 1, 1]
    assert [ops.winograd_pack(c, 1) for c in (1, 2, 3, 8, 9, 16)] == [8, 8, 4, 2, 1, 1]
    assert ops.winograd_pack(22, 1) == 1        # two groups of one block
    assert ops.winograd_pack(64, 2) == 1


def test_packed_block_needs_aligned_inputs(rt):
    """A packed row may not span the two inputs of a cat."""
    cw = ops.ConvWeights(rt, np.zeros((22, 24, 3, 3), np.float32), np.zeros(22, np.float32),
                         8, height=8, variant=F4)
    try:
        with pytest.raises(ValueError, match="packed last block"):
            ops.conv3x3(rt, None, None, cw, None, 13, 11, 8, 8, True)
    finally:
        rt.free(cw.weight)
        rt.free(cw.bias)


@pytest.mark.parametrize("side", [2, 4])
def test_winograd_weights_are_the_filter_transform(side):
    """U = G g G^T: the transform of a filter applied to a transformed input window and
    transformed back (A^T (U . V) A) is the 3x3 correlation of the window."""
    rng = np.random.default_rng(1)
    g = rng.standard_normal((16, 1, 3, 3)).astype(np.float32)
    n = side + 2
    u, _ = ops.winograd_weights(g, np.zeros(16, np.float32), 1, side)
    u = u.reshape(n * n, 16)[:, 0].reshape(n, n)                 # output channel 0
    d = rng.standard_normal((n, n))
    bt, at = TRANSFORMS[side]
    y = at @ (u * (bt @ d @ bt.T)) @ at.T
    want = [[(d[i:i + 3, j:j + 3] * g[0, 0]).sum() for j in range(side)] for i in range(side)]
    np.testing.assert_allclose(y, want, rtol=1e-5, atol=1e-5)


def test_default_variant():
    """Where it measured fastest (CPU devices): F(4x4) for >= 16 input channels at any
    size, the direct kernel below."""
    for h, w in ((60, 80), (240, 320), (30, 40), (31, 41), (1, 1)):
        assert ops.default_variant(64, 64, h, w) == F4
        assert ops.default_variant(16, 16, h, w) == F4
    assert ops.default_variant(2, 16, 240, 320) == ops.DIRECT
    assert ops.default_variant(64, 64, None, 40) == ops.DIRECT
    assert ops.default_variant(64, 64, 60, 80, gpu=True) == ops.DIRECT


def test_conv_weights_take_the_default_variant(rt, tmp_path, monkeypatch):
    monkeypatch.setenv("GIGA_TOF_CACHE_DIR", str(tmp_path))     # no tuned entries
    weight = np.zeros((64, 64, 3, 3), np.float32)
    bias = np.zeros(64, np.float32)
    for h, variant in ((32, F4), (31, F4), (None, ops.DIRECT)):
        cw = ops.ConvWeights(rt, weight, bias, 40, height=h)
        rt.free(cw.weight)
        rt.free(cw.bias)
        assert cw.variant == variant
