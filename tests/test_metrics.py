"""Metrics equal hand-computed values (DATA.md definitions), masks and clamped warping included."""
import itertools
import math

import numpy as np
import pytest
from giga_tof_train import metrics


def test_frame_metrics_hand_computed_with_clamping_and_mask():
    pred = np.array([[1.0, 2.5, 1.0], [12.0, -1.0, 10.0]])
    gt = np.array([[1.1, 2.0, 0.005], [3.0, 2.0, 4.0]])
    # kept: (1.0 vs 1.1) and (2.5 vs 2.0); gt 0.005 is masked; 12 and 10 (>= 10 m) and -1
    # become 0 and drop out
    m = metrics.frame_metrics(pred, gt)
    assert m["MAE"] == pytest.approx((0.1 + 0.5) / 2)
    assert m["RMSE"] == pytest.approx(math.sqrt((0.01 + 0.25) / 2))
    assert m["AbsRel"] == pytest.approx((0.1 / 1.1 + 0.5 / 2.0) / 2)
    assert m["delta1"] == pytest.approx(0.5)  # 2.5 / 2 = 1.25 is not < 1.25


def test_frame_metrics_of_empty_mask_are_nan_and_skipped_in_the_average():
    empty = metrics.frame_metrics(np.zeros((2, 2)), np.ones((2, 2)))
    assert all(math.isnan(v) for v in empty.values())
    full = metrics.frame_metrics(np.full((2, 2), 1.5), np.ones((2, 2)))
    avg = metrics.average([{**empty, "TEPE": math.nan}, {**full, "TEPE": 0.2}])
    assert avg["MAE"] == pytest.approx(0.5) and avg["TEPE"] == pytest.approx(0.2)


def test_bilinear_warp_interpolates_and_clamps_at_the_border():
    img = np.array([[0.0, 1.0, 2.0], [10.0, 11.0, 12.0]])
    flow = np.zeros((2, 2, 3))
    flow[0] = [[0.5, 5.0, -0.5], [0.25, 0.0, 0.0]]
    flow[1] = [[0.0, 0.0, 0.0], [0.0, -3.0, 0.5]]
    w = metrics.warp_bilinear(img, flow)
    expected = np.array([
        [0.5, 2.0, 2.0 * 0.5 + 1.0 * 0.5],  # x = 0.5; x = 6 -> column 2; x = 1.5
        [10.25, 1.0, 12.0],  # x = 0.25; y = -2 -> row 0; y = 1.5 -> both indices clamp to row 1
    ])
    np.testing.assert_allclose(w, expected)
    # (u + flow) = -0.5 at the left border: floor -1 clamps to 0, the weights still apply
    np.testing.assert_allclose(metrics.warp_bilinear(img, np.stack([np.full((2, 3), -0.5), np.zeros((2, 3))]))[:, 0],
                               [0.0, 10.0])


def test_tepe_hand_computed_with_shift_flow_and_mask():
    gt_prev = np.array([[1.0, 2.0, 3.0]])
    gt = np.array([[1.1, 2.1, 0.0005]])  # last pixel masked (gt <= 0.001)
    pred_prev = np.array([[1.0, 2.5, 3.0]])
    pred = np.array([[1.2, 2.0, 3.0]])
    flow = np.stack([np.ones((1, 3)), np.zeros((1, 3))])  # sample x + 1 (clamped at the end)
    # pixel 0: W(gt_prev) = 2.0, W(pred_prev) = 2.5 -> |(2.0 - 1.1) - (2.5 - 1.2)| = 0.4
    # pixel 1: W(gt_prev) = 3.0, W(pred_prev) = 3.0 -> |(3.0 - 2.1) - (3.0 - 2.0)| = 0.1
    assert metrics.tepe(pred_prev, pred, gt_prev, gt, flow) == pytest.approx(0.25)
    occluded = np.array([[True, False, False]])
    assert metrics.tepe(pred_prev, pred, gt_prev, gt, flow, occluded) == pytest.approx(0.1)
    # a prediction >= 10 m counts as no prediction: pred_t masks the pixel out
    pred_far = np.array([[1.2, 11.0, 3.0]])
    assert metrics.tepe(pred_prev, pred_far, gt_prev, gt, flow) == pytest.approx(0.4)



def test_flow_pool_splits_the_scored_pixels_into_thirds_by_motion():
    """Three equal groups of pixels moving 0.5, 2 and 8 px with temporal errors 0.01, 0.02
    and 0.04 (the previous prediction exact, so the error is |pred_t - gt_t|), shuffled."""
    rng = np.random.default_rng(0)
    order = rng.permutation(30)
    speed = np.repeat([0.5, 2.0, 8.0], 10)[order].reshape(5, 6)
    error = np.repeat([0.01, 0.02, 0.04], 10)[order].reshape(5, 6)
    gt = np.full((5, 6), 2.0)
    flow = np.stack([speed * 0.6, speed * 0.8])           # |flow| = speed
    pool = metrics.FlowPool()
    pool.add(gt, gt + error, gt, gt, flow)
    out = pool.result()
    assert out["TEPE"] == pytest.approx([0.01, 0.02, 0.04])
    assert 0.5 <= out["flow_px"][0] < 0.51 and 2.0 <= out["flow_px"][1] < 2.01
    # the shares are of the scored pixels: a method keeping none of the fast third has no
    # value there, and the shares stay the same
    pred = np.where(speed == 8.0, 0.0, gt + error)
    pool = metrics.FlowPool()
    pool.add(gt, pred, gt, gt, flow)
    assert pool.result()["TEPE"][:2] == pytest.approx([0.01, 0.02])
    assert pool.result()["TEPE"][2] is None


def test_flow_pool_shares_a_bin_the_boundary_cuts():
    """All pixels at one |flow|: each third takes a third of every pixel, so each has the
    overall mean; no scored pixel, no result."""
    gt = np.full((2, 3), 2.0)
    err = np.array([[0.0, 0.1, 0.2], [0.3, 0.4, 0.5]])
    flow = np.stack([np.ones((2, 3)), np.zeros((2, 3))])
    pool = metrics.FlowPool()
    pool.add(gt, gt + err, gt, gt, flow)
    assert pool.result()["TEPE"] == pytest.approx([0.25] * 3)
    assert metrics.FlowPool().result() is None

def test_sequence_metrics_average_frames_and_skip_tepe_of_the_first():
    gts = [np.full((2, 2), 2.0), np.full((2, 2), 2.0)]
    preds = [np.full((2, 2), 2.2), np.full((2, 2), 1.9)]
    flows = [np.zeros((2, 2, 2))] * 2
    rows = metrics.sequence_frame_metrics(preds, gts, flows)
    assert math.isnan(rows[0]["TEPE"]) and rows[1]["TEPE"] == pytest.approx(0.3)
    m = metrics.sequence_metrics(preds, gts, flows)
    assert m["MAE"] == pytest.approx(0.15) and m["TEPE"] == pytest.approx(0.3)
    assert m["delta1"] == 1.0


# ---------------------------------------------------------------- equal coverage

def test_coverage_and_outliers_exact_on_a_constructed_frame():
    gt = np.array([[1.0, 2.0, 3.0, 4.0, 0.005],
                   [2.0, 2.0, 2.0, 12.0, 5.0]])          # 0.005 and 12 m are not gt-valid
    depth = np.array([[1.5, 2.3, 3.0, 4.1, 9.0],
                      [2.0, 7.0, 2.0, 3.0, 5.2]])
    valid = np.array([[True, True, True, True, True],
                      [True, False, True, True, True]])   # (1, 1) dropped: its 5 m error hides
    m = metrics.coverage_metrics(depth, valid, gt)
    # 8 gt-valid pixels, 7 of them marked valid; errors 0.5, 0.3, 0, 0.1, 0, 0, 0.2
    assert m["coverage"] == pytest.approx(7 / 8)
    assert m["outliers"] == pytest.approx(1 / 8)          # only 0.5 m is > 0.3 m
    assert m["MAE_valid"] == pytest.approx(1.1 / 7)
    assert m["RMSE_valid"] == pytest.approx(math.sqrt((0.25 + 0.09 + 0.01 + 0.04) / 7))
    assert m["MAE_at_95"] is None                         # keeps 87.5 % < 95 %


def test_mae_at_95_ranks_by_confidence_and_splits_the_boundary_pixel():
    gt = np.full(10, 2.0)
    errors = np.arange(10) / 100.0                       # 0.00 ... 0.09
    depth = gt + errors
    confidence = 1.0 - np.arange(10) / 10.0             # the worst pixel is the least trusted
    m = metrics.coverage_metrics(depth, np.ones(10, bool), gt, confidence)
    # 95 % of 10 pixels = 9.5: the nine most trusted pixels and half of the tenth
    assert m["MAE_at_95"] == pytest.approx((errors[:9].sum() + 0.5 * errors[9]) / 9.5)
    curve = dict(zip(m["sparsification"]["coverage"], m["sparsification"]["MAE"]))
    assert curve[1.0] == pytest.approx(errors.mean())
    assert curve[0.8] == pytest.approx(errors[:8].mean())
    assert m["sparsification"]["coverage"][0] == 1.0 and m["sparsification"]["coverage"][-1] == 0.8
    assert len(m["sparsification"]["coverage"]) == 21
    values = m["sparsification"]["MAE"]
    assert all(a >= b for a, b in itertools.pairwise(values))   # a useful confidence: falls


def test_a_method_without_confidence_ranks_its_kept_pixels_as_ties():
    gt = np.full(20, 3.0)
    errors = np.linspace(0.0, 0.19, 20)
    m = metrics.coverage_metrics(gt + errors, np.ones(20, bool), gt)
    # all 20 tied: any 19 of them are expected to average the mean error
    assert m["MAE_at_95"] == pytest.approx(errors.mean())
    assert m["MAE_at_95"] == pytest.approx(m["MAE_valid"])
    assert all(v == pytest.approx(errors.mean()) for v in m["sparsification"]["MAE"])


def test_dropping_pixels_cannot_win_mae_at_95():
    """A method that drops its worst pixels wins the release MAE (which ignores them) but has
    no MAE_at_95 below 95 % coverage, and at 95 % coverage exactly it equals a method that
    keeps every pixel and ranks the same ones last."""
    gt = np.full(20, 2.0)
    errors = np.r_[np.full(18, 0.01), 0.5, 0.8]
    depth = gt + errors
    keep_all = np.ones(20, bool)
    drop_two = np.r_[np.ones(18, bool), False, False]
    drop_one = np.r_[np.ones(19, bool), False]
    release = {name: metrics.frame_metrics(metrics.delivered_depth(depth, v), gt)["MAE"]
               for name, v in (("all", keep_all), ("drop_two", drop_two))}
    assert release["drop_two"] < release["all"]          # the release metric is gamed ...
    assert metrics.coverage_metrics(depth, drop_two, gt)["MAE_at_95"] is None   # ... this is not
    confident = metrics.coverage_metrics(depth, keep_all, gt, np.r_[np.ones(19), 0.0])
    dropping = metrics.coverage_metrics(depth, drop_one, gt)
    assert dropping["coverage"] == pytest.approx(0.95)
    assert dropping["MAE_at_95"] == pytest.approx(confident["MAE_at_95"])
    assert dropping["MAE_at_95"] == pytest.approx((18 * 0.01 + 0.5) / 19)
    # ranked by its mask alone, keeping everything costs it the two outliers' share
    untrusted = metrics.coverage_metrics(depth, keep_all, gt)
    assert untrusted["MAE_at_95"] == pytest.approx(errors.mean())
    assert untrusted["MAE_at_95"] > confident["MAE_at_95"]


def test_coverage_metrics_pool_pixels_over_frames():
    """Pixels of all frames are pooled (one ranking over the set), not averaged per frame."""
    gt_a, gt_b = np.full((2, 5), 2.0), np.full((6, 5), 4.0)
    depth_a, depth_b = gt_a + 0.1, gt_b + 0.02
    valid_a, valid_b = np.ones((2, 5), bool), np.ones((6, 5), bool)
    valid_a[0, 0] = False
    pool = metrics.CoveragePool()
    pool.add(depth_a, valid_a, gt_a)
    pool.add(depth_b, valid_b, gt_b)
    m = pool.result()
    assert m["coverage"] == pytest.approx(39 / 40)         # not (0.9 + 1.0) / 2
    assert m["MAE_valid"] == pytest.approx((9 * 0.1 + 30 * 0.02) / 39)
    stacked = metrics.coverage_metrics(np.concatenate([depth_a, depth_b]),
                                       np.concatenate([valid_a, valid_b]),
                                       np.concatenate([gt_a, gt_b]))
    for k in metrics.COVERAGE_METRICS:
        assert stacked[k] == pytest.approx(m[k], rel=1e-12)


def test_coverage_metrics_of_nothing_to_score_are_none_and_shapes_are_checked():
    m = metrics.coverage_metrics(np.ones((2, 2)), np.ones((2, 2), bool), np.zeros((2, 2)))
    assert all(m[k] is None for k in metrics.COVERAGE_METRICS)
    assert all(v is None for v in m["sparsification"]["MAE"])
    with pytest.raises(ValueError, match="shape"):
        metrics.coverage_metrics(np.ones((2, 2)), np.ones((2, 3), bool), np.ones((2, 2)))
    # a pixel marked valid with a non-finite depth is not covered
    m = metrics.coverage_metrics(np.array([np.nan, 2.0]), np.ones(2, bool), np.full(2, 2.0))
    assert m["coverage"] == 0.5 and m["MAE_valid"] == 0.0


def test_tepe_valid_leaves_out_pixels_next_to_an_invalid_one_in_the_previous_frame():
    """An invalid (0) pixel at t-1 costs TEPE at every pixel whose warp reads it; TEPE_valid
    scores only the depths delivered in both frames."""
    gt = np.full((6, 6), 2.0)
    pred_prev = gt.copy()
    pred_prev[2, 2] = 0.0                          # invalid at t-1
    flow = np.full((2, 6, 6), 0.5)                 # half a pixel: the warp mixes 4 pixels
    row = metrics.frame_row(gt, gt, pred_prev, gt, flow)
    assert row["TEPE"] > 0
    assert row["TEPE_valid"] == 0.0


def _stream(rng, frames=3, h=10, w=10):
    """(gt, flow) of a static scene: flow 0, gt in (1, 3) m, one frame after another."""
    gt = rng.uniform(1, 3, (h, w))
    return [(gt, np.zeros((2, h, w))) for _ in range(frames)]


def test_tepe_at_coverage_drops_the_least_confident_pixels_up_to_the_share():
    """100 gt-valid pixels a frame; the 3 least confident flicker by 1 m: at 97 % they
    are dropped (TEPE 0), at 96 % one more goes too (still 0), at 98 % one stays; plain
    TEPE pays for all three."""
    rng = np.random.default_rng(0)
    pool = metrics.TepeCoveragePool()
    confidence = np.linspace(0.5, 0.99, 100).reshape(10, 10)
    flicker = np.argsort(confidence, axis=None)[:3]
    plain, previous = [], None
    for t, (gt, flow) in enumerate(_stream(rng)):
        depth = gt.copy()
        depth.flat[flicker] += t % 2                # 1 m up, down, up
        pool.add(depth, np.ones_like(gt, bool), gt, confidence, flow if t else None)
        if previous is not None:
            plain.append(metrics.tepe(previous, depth, gt, gt, flow))
        previous = depth
    assert np.mean(plain) == pytest.approx(0.03)
    assert pool.result() == {"TEPE_at_97": 0.0, "TEPE_at_96": 0.0}
    assert pool.tepe_at(0.98) == pytest.approx(1 / 98)     # one flickering pixel kept


def test_tepe_at_coverage_is_none_below_the_coverage_and_ties_are_all_kept():
    rng = np.random.default_rng(1)
    partial, tied = metrics.TepeCoveragePool(), metrics.TepeCoveragePool()
    for t, (gt, flow) in enumerate(_stream(rng)):
        valid = np.ones(gt.shape, bool)
        valid.flat[:4] = False                       # 96 % covered
        depth = gt + 0.01 * t * np.arange(100).reshape(10, 10)   # drifts, most at the end
        partial.add(depth, valid, gt, np.full(gt.shape, 0.9), flow if t else None)
        tied.add(depth, valid, gt, None, flow if t else None)
    want = metrics.tepe(np.where(valid, gt + 0.01 * np.arange(100).reshape(10, 10), 0),
                        np.where(valid, gt + 0.02 * np.arange(100).reshape(10, 10), 0),
                        gt, gt, np.zeros((2, 10, 10)))
    for pool in (partial, tied):      # equal confidences, or none: every covered pixel stays
        assert pool.tepe_at(0.97) is None
        assert pool.tepe_at(0.96) == pytest.approx(want)


def test_tepe_at_coverage_scores_no_first_frame_and_pools_the_threshold_over_sequences():
    """Two sequences: the first frame of each has no TEPE; the threshold is one for both."""
    rng = np.random.default_rng(2)
    pool = metrics.TepeCoveragePool(coverages=(0.5,))
    for s in range(2):
        for t, (gt, flow) in enumerate(_stream(rng, frames=2)):
            depth = gt + (0.1 * t if s == 0 else 0.3 * t)
            confidence = np.full(gt.shape, 0.9 if s == 0 else 0.2)
            pool.add(depth, np.ones(gt.shape, bool), gt, confidence, flow if t else None)
    # the top half of the pooled pixels is the first sequence's: its TEPE alone (0.1 m)
    assert pool.result() == {"TEPE_at_50": pytest.approx(0.1)}
    assert pool.tepe_at(1.0) == pytest.approx(0.2)     # both: (0.1 + 0.3) / 2
