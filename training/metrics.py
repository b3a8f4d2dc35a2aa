"""Depth metrics as the GIGA-ToF release computes them (DATA.md, "Metrics"); numpy, torch-free.

Per frame: predictions >= 10 m or <= 0 become 0; the mask is 0.01 < gt < 10 and pred > 0;
MAE, RMSE, AbsRel = mean |p - g| / g, delta1 = fraction with max(g/p, p/g) < 1.25.
TEPE for frame t (with a predecessor): mask 0.001 < gt_t < 10 and pred_t > 0,
mean |(Wp(gt_{t-1}) - gt_t) - (Wp(pred_{t-1}) - pred_t)|, Wp bilinear sampling at
(u + flow_t[0], v + flow_t[1]) with clamped indices. Each metric is averaged over frames
(frames whose mask is empty are skipped). Units: metres.

TEPE_nocc (ours, beside TEPE): the same with occluded pixels removed from the mask.
"""
from __future__ import annotations

import numpy as np

MAX_DEPTH = 10.0
FRAME_METRICS = ("MAE", "RMSE", "AbsRel", "delta1")
TEMPORAL_METRICS = ("TEPE", "TEPE_nocc")
METRICS = FRAME_METRICS + TEMPORAL_METRICS


def clamp_prediction(pred):
    """Predictions outside (0, 10) m become 0 (= no prediction)."""
    pred = np.asarray(pred, np.float64)
    return np.where((pred >= MAX_DEPTH) | (pred <= 0) | ~np.isfinite(pred), 0.0, pred)


def frame_metrics(pred, gt) -> dict:
    """MAE, RMSE, AbsRel, delta1 of one frame (NaN for all when the mask is empty)."""
    p = clamp_prediction(pred)
    g = np.asarray(gt, np.float64)
    mask = (g > 0.01) & (g < MAX_DEPTH) & (p > 0)
    if not mask.any():
        return {k: float("nan") for k in FRAME_METRICS}
    p, g = p[mask], g[mask]
    err = np.abs(p - g)
    return {"MAE": float(err.mean()), "RMSE": float(np.sqrt(np.mean(err ** 2))),
            "AbsRel": float(np.mean(err / g)),
            "delta1": float(np.mean(np.maximum(g / p, p / g) < 1.25))}


def warp_bilinear(image, flow):
    """image sampled bilinearly at (u + flow[0], v + flow[1]); the four neighbour indices are
    clamped to the image (so samples beyond the border take the border's values)."""
    image = np.asarray(image, np.float64)
    h, w = image.shape
    v, u = np.mgrid[0:h, 0:w]
    x = u + np.asarray(flow[0], np.float64)
    y = v + np.asarray(flow[1], np.float64)
    x0, y0 = np.floor(x), np.floor(y)
    wx, wy = x - x0, y - y0
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    xa, xb = np.clip(x0, 0, w - 1), np.clip(x0 + 1, 0, w - 1)
    ya, yb = np.clip(y0, 0, h - 1), np.clip(y0 + 1, 0, h - 1)
    return ((1 - wx) * (1 - wy) * image[ya, xa] + wx * (1 - wy) * image[ya, xb]
            + (1 - wx) * wy * image[yb, xa] + wx * wy * image[yb, xb])


def tepe(pred_prev, pred, gt_prev, gt, flow, occluded=None) -> float:
    """Temporal end-point error of frame t (NaN when the mask is empty); with `occluded`
    given, those pixels are left out too (TEPE_nocc)."""
    p_prev, p = clamp_prediction(pred_prev), clamp_prediction(pred)
    g_prev, g = np.asarray(gt_prev, np.float64), np.asarray(gt, np.float64)
    mask = (g > 0.001) & (g < MAX_DEPTH) & (p > 0)
    if occluded is not None:
        mask &= ~np.asarray(occluded, bool)
    if not mask.any():
        return float("nan")
    diff = (warp_bilinear(g_prev, flow) - g) - (warp_bilinear(p_prev, flow) - p)
    return float(np.abs(diff[mask]).mean())


def sequence_frame_metrics(preds, gts, flows=None, occluded=None) -> list:
    """Per-frame metric dicts of one sequence: frame metrics for every frame, TEPE and
    TEPE_nocc for frames t >= 1 (NaN for frame 0 and when no flow is given)."""
    rows = []
    for t, (p, g) in enumerate(zip(preds, gts)):
        row = frame_metrics(p, g)
        row["TEPE"] = row["TEPE_nocc"] = float("nan")
        if flows is not None and t >= 1:
            row["TEPE"] = tepe(preds[t - 1], p, gts[t - 1], g, flows[t])
            if occluded is not None:
                row["TEPE_nocc"] = tepe(preds[t - 1], p, gts[t - 1], g, flows[t], occluded[t])
        rows.append(row)
    return rows


def average(rows) -> dict:
    """Each metric averaged over the frames where it is defined (NaN if none)."""
    out = {}
    for k in METRICS:
        vals = np.array([r[k] for r in rows if k in r], np.float64)
        vals = vals[np.isfinite(vals)]
        out[k] = float(vals.mean()) if vals.size else float("nan")
    return out


def sequence_metrics(preds, gts, flows=None, occluded=None) -> dict:
    """Metrics of one sequence, each averaged over its frames."""
    return average(sequence_frame_metrics(preds, gts, flows, occluded))
