"""Metrics equal hand-computed values (DATA.md definitions), masks and clamped warping included."""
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


def test_sequence_metrics_average_frames_and_skip_tepe_of_the_first():
    gts = [np.full((2, 2), 2.0), np.full((2, 2), 2.0)]
    preds = [np.full((2, 2), 2.2), np.full((2, 2), 1.9)]
    flows = [np.zeros((2, 2, 2))] * 2
    rows = metrics.sequence_frame_metrics(preds, gts, flows)
    assert math.isnan(rows[0]["TEPE"]) and rows[1]["TEPE"] == pytest.approx(0.3)
    m = metrics.sequence_metrics(preds, gts, flows)
    assert m["MAE"] == pytest.approx(0.15) and m["TEPE"] == pytest.approx(0.3)
    assert m["delta1"] == 1.0
