"""Fitting the depth confidence of a model (giga_tof_cl.depth) on its training data.

The confidence is a logistic model of P(|depth error| <= depth.OUTLIER_M) from the
features `depth.confidence_features`; it is fitted by Newton's method (IRLS) on
standardised features with a small ridge, then written back in raw-feature form. The
default threshold min_confidence is the confidence below which the given fraction of
ground-truth-valid training pixels lies (default 1.5 %: coverage 98.5 % on the training
data). numpy only: the engine computes the features, nothing here needs torch.
"""
from __future__ import annotations

import numpy as np

from giga_tof_cl import depth
from giga_tof_cl.errors import InputError

GT_MIN, GT_MAX = 0.01, 10.0   # ground-truth-valid depths, as the metrics' mask
DEFAULT_REJECT = 0.015


def gt_valid(gt):
    """The ground-truth-valid pixels of a depth map: GT_MIN < gt < GT_MAX."""
    return (gt > GT_MIN) & (gt < GT_MAX)


def frame_samples(den_iq, freqs, gt_depth, max_range=depth.tof.DEFAULT_MAX_RANGE):
    """(features (len(FEATURES), N), |error| (N)) of one frame's gt-valid usable pixels,
    from its denoised sensor-space I/Q (F, 2, H, W), through the KDE unwrapping; the error
    is the delivered (refined) depth's."""
    d, margin, residual, amplitude = depth.voted_depth(den_iq, freqs, max_range)
    feats = depth.confidence_features(d, margin, residual, amplitude)
    gt = np.asarray(gt_depth, np.float64)
    keep = gt_valid(gt) & (amplitude > 0)
    return feats[:, keep], np.abs(depth.refine(d, amplitude) - gt)[keep]


def streamed(engine, sequences, load_sequence):
    """(t, frame, engine output) of every frame of each sequence, each sequence streamed
    through `engine` (an Engine or TorchEngine) from a reset."""
    for seq in sequences:
        frames, _ = load_sequence(seq)
        engine.reset()
        for t, frame in enumerate(frames):
            yield t, frame, engine.denoise(frame)


def collect(engine, sequences, load_sequence, every: int = 4):
    """Features and errors of every `every`-th frame of each sequence, each sequence
    streamed through `engine` (an Engine or TorchEngine) from a reset."""
    feats, errs = [], []
    for t, frame, out in streamed(engine, sequences, load_sequence):
        if t % every == every - 1:
            f, e = frame_samples(out["iq"], frame.frequencies_hz, frame.channels["gt.depth"])
            feats.append(f)
            errs.append(e)
    if not errs:
        raise InputError("no frames to calibrate on (sequences shorter than --every?)")
    return np.concatenate(feats, axis=1), np.concatenate(errs)


def fit(features, errors, reject: float = DEFAULT_REJECT, ridge: float = 1e-3,
        iterations: int = 25) -> depth.Calibration:
    """Logistic regression of (error <= OUTLIER_M) on the features -> Calibration."""
    x = np.asarray(features, np.float64).T
    y = (np.asarray(errors) <= depth.OUTLIER_M).astype(np.float64)
    if x.shape[0] != y.size or x.shape[1] != len(depth.FEATURES):
        raise InputError(f"features {x.shape} and errors {y.shape} do not match")
    if not 0.0 < reject < 0.5:
        raise InputError(f"reject fraction must be in (0, 0.5), got {reject}")
    mu, sd = x.mean(axis=0), x.std(axis=0) + 1e-12
    z = np.c_[np.ones(len(x)), (x - mu) / sd]
    w = np.zeros(z.shape[1])
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-z @ w))
        grad = z.T @ (p - y) + ridge * w
        hess = (z * (p * (1.0 - p))[:, None]).T @ z + ridge * np.eye(len(w))
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.abs(step).max() < 1e-8:
            break
    weights = w[1:] / sd
    bias = w[0] - float(np.sum(weights * mu))
    provisional = depth.Calibration(tuple(weights.tolist()), float(bias), 0.0)
    conf = depth.confidence(np.asarray(features, np.float64), provisional)
    threshold = float(np.quantile(conf, reject))
    return depth.Calibration(provisional.weights, provisional.bias, threshold)


def fit_temporal(engine, sequences, load_sequence, fitted: depth.Calibration, features,
                 every: int = 4, reject: float = DEFAULT_REJECT):
    """The temporal confidence (depth.temporal_confidence) of a model with region motion on
    top of `fitted` (its weights; `features` the ones it was fitted on): the floor is the
    per-frame confidence below which TEMPORAL_FLOOR_SHARE of those pixels lie, and the
    threshold the temporal confidence below which `reject` of the pixels lie when every
    sequence is streamed through `engine` (a fresh Engine of the model, built with
    min_confidence=0 so that every usable pixel keeps its depth).
    -> (Calibration, confidence, |error|) over the gt-valid usable pixels of every
    `every`-th frame."""
    raw = depth.confidence(np.asarray(features, np.float64), fitted)
    temporal = (depth.TEMPORAL_BETA, float(np.quantile(raw, depth.TEMPORAL_FLOOR_SHARE)))
    # read when the engine's first frame builds its depth stage
    engine.calibration = depth.Calibration(fitted.weights, fitted.bias, 0.0, temporal)
    conf, errs = [], []
    for t, frame, out in streamed(engine, sequences, load_sequence):
        if t % every == every - 1:
            gt = np.asarray(frame.channels["gt.depth"], np.float64)
            keep = gt_valid(gt) & (out["amplitude"] > 0)
            conf.append(out["confidence"][keep])
            errs.append(np.abs(out["depth"] - gt)[keep])
    conf, errs = np.concatenate(conf).astype(np.float64), np.concatenate(errs)
    threshold = float(np.quantile(conf, reject))
    return depth.Calibration(fitted.weights, fitted.bias, threshold, temporal), conf, errs


def coverage_report(features, errors, calibration: depth.Calibration) -> dict:
    """Coverage, outlier fraction, MAE and RMSE at the calibration's threshold."""
    conf = depth.confidence(np.asarray(features, np.float64), calibration)
    return confidence_report(conf, errors, calibration.min_confidence)


def confidence_report(conf, errors, threshold: float) -> dict:
    """coverage_report of given confidences."""
    keep = np.asarray(conf) >= threshold
    e = np.asarray(errors, np.float64)
    kept = e[keep]
    return {"pixels": int(e.size), "coverage": float(keep.mean()),
            "outliers": float(np.sum(kept > depth.OUTLIER_M) / e.size),
            "MAE_valid": float(kept.mean()), "RMSE_valid": float(np.sqrt(np.mean(kept ** 2))),
            "outliers_all": float(np.mean(e > depth.OUTLIER_M)), "MAE_all": float(e.mean())}


def reliability(confidence, errors, bins: int = 10) -> list[dict]:
    """Per confidence decile (lowest first; equal pixel counts, ties kept together by a
    stable order): mean predicted confidence, observed inlier rate (|error| <= OUTLIER_M),
    outlier rate and MAE. The reliability check: predicted ~ observed, and the outlier rate
    does not rise from one decile to the next."""
    c = np.asarray(confidence, np.float64)
    e = np.asarray(errors, np.float64)
    if c.shape != e.shape or c.size < bins:
        raise InputError(f"need at least {bins} pixels with a confidence and an error each")
    order = np.argsort(c, kind="stable")
    rows = []
    for part in np.array_split(order, bins):
        outlier = e[part] > depth.OUTLIER_M
        rows.append({"confidence": float(c[part].mean()), "inliers": float(1 - outlier.mean()),
                     "outliers": float(outlier.mean()), "MAE": float(e[part].mean()),
                     "pixels": int(part.size)})
    return rows
