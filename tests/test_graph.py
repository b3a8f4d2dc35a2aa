"""The sparse mapped graph equals the literal dense construction (docs/MODEL.md §4.3, §5 eq. (5))."""
import pytest
import torch
from giga_tof_train.graph import (
    FORMS,
    TAP_OFFSETS,
    dense_mapped_graph,
    sparse_mapped_graph,
    window_offsets,
)

# sizes of the H/8 grid: smaller than the 7x7 window, non-square, and one larger than it
SIZES = [(1, 1), (1, 4), (2, 2), (3, 2), (3, 3), (5, 4), (8, 9)]


def random_inputs(h, w, batch=2, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(batch, 49, h, w, generator=g, dtype=dtype).mul(2).softmax(dim=1)
    weights = torch.randn(batch, 2, 9, h, w, generator=g, dtype=dtype).mul(2).softmax(dim=2)
    return a, weights


def test_offsets_are_row_major():
    assert TAP_OFFSETS[0] == (-1, -1) and TAP_OFFSETS[4] == (0, 0) and TAP_OFFSETS[5] == (0, 1)
    offs = window_offsets(7)
    assert len(offs) == 49 and offs[24] == (0, 0) and offs[7 * 1 + 3] == (-2, 0)


@pytest.mark.parametrize("form", FORMS)
@pytest.mark.parametrize("h,w", SIZES)
def test_sparse_equals_dense_every_pixel(form, h, w):
    a, weights = random_inputs(h, w, seed=h * 10 + w)
    sparse = sparse_mapped_graph(a, weights, form)
    dense = dense_mapped_graph(a, weights, form)
    assert sparse.shape == (2, 2, 9, h, w)
    # every pixel, border ones included, in float64
    torch.testing.assert_close(sparse, dense, rtol=1e-12, atol=1e-14)
    assert dense.abs().min() > 0  # no accidental zeros: every entry is compared


@pytest.mark.parametrize("form", FORMS)
def test_sparse_equals_dense_float32(form):
    a, weights = random_inputs(6, 5, dtype=torch.float32, seed=3)
    torch.testing.assert_close(sparse_mapped_graph(a, weights, form),
                               dense_mapped_graph(a, weights, form), rtol=1e-5, atol=1e-7)


def test_underflowed_weight_zeroes_that_tap():
    a, weights = random_inputs(4, 4, seed=7)
    weights[0, 1, 2, 1, 1] = 0.0  # tap d=2 of node (1,1), component Q: Q[m, n] = 0
    sparse = sparse_mapped_graph(a, weights, "giga-tof")
    dense = dense_mapped_graph(a, weights, "giga-tof")
    torch.testing.assert_close(sparse, dense, rtol=1e-12, atol=1e-14)
    assert sparse[0, 1, 2, 1, 1] == 0 and sparse[0, 0, 2, 1, 1] != 0


def test_release_border_is_lopsided():
    """At the bottom-right corner later clamped positions overwrite the self-loop entry,
    so the corner value differs from what a symmetric (zero-outside) rule would give."""
    a, weights = random_inputs(3, 3, seed=1)
    mapped = sparse_mapped_graph(a, weights, "giga-tof")
    # taps that clamp onto the same node repeat the same M[m, n]
    corner = mapped[:, :, :, 2, 2]
    torch.testing.assert_close(corner[:, :, 4], corner[:, :, 5])   # (0,+1) clamps to (0,0)
    torch.testing.assert_close(corner[:, :, 4], corner[:, :, 8])   # (+1,+1) too


def test_tiny_grid_last_window_position_wins():
    """1x1 grid: every window position lands on the single node; the last (j=48) wins,
    so the release's self-loop (+1 at j=24) is overwritten and both forms give a48*W*a48,
    with the paper form's +1 on the centre tap also overwritten by tap 8."""
    a, weights = random_inputs(1, 1, seed=2)
    expected = a[:, 48, 0, 0, None] ** 2 * weights[:, :, 8, 0, 0]
    for form in FORMS:
        mapped = sparse_mapped_graph(a, weights, form)
        for d in range(9):
            torch.testing.assert_close(mapped[:, :, d, 0, 0], expected)


@pytest.mark.parametrize("form", FORMS)
def test_gradcheck_mapped_graph(form):
    a, weights = random_inputs(3, 4, batch=1, seed=5)
    a.requires_grad_(True)
    weights.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, w: sparse_mapped_graph(a, w, form),
                                    (a, weights), eps=1e-6, atol=1e-6)
