"""Depth metrics as the GIGA-ToF release computes them (DATA.md, "Metrics"); numpy, torch-free.

Per frame: predictions >= 10 m or <= 0 become 0; the mask is 0.01 < gt < 10 and pred > 0;
MAE, RMSE, AbsRel = mean |p - g| / g, delta1 = fraction with max(g/p, p/g) < 1.25.
TEPE for frame t (with a predecessor): mask 0.001 < gt_t < 10 and pred_t > 0,
mean |(Wp(gt_{t-1}) - gt_t) - (Wp(pred_{t-1}) - pred_t)|, Wp bilinear sampling at
(u + flow_t[0], v + flow_t[1]) with clamped indices. Each metric is averaged over frames
(frames whose mask is empty are skipped). Units: metres.

TEPE_nocc (ours, beside TEPE): the same with occluded pixels removed from the mask.
TEPE_valid (ours): the same over the pixels a method delivers in both frames: pred_t > 0
and every pixel of pred_{t-1} the bilinear warp reads > 0. A method that marks pixels
invalid (depth 0) otherwise pays TEPE for the jump to 0 around each of them in the
previous frame; TEPE_valid compares temporal consistency of the depths it delivers.
TEPE by motion (ours; `FlowPool`): the TEPE-scored pixels of every frame, pooled, split
into equal thirds by their ground-truth motion |flow_t| (px per frame).
The release columns score the depth a method delivers: 0 where it marks a pixel invalid
(`delivered_depth`), so they only see the pixels a method keeps.

Equal-coverage metrics (ours; `CoveragePool`), which a method cannot improve by dropping
pixels. Every ground-truth-valid pixel (0.01 < gt < 10) is scored; a method covers the
ones it marks valid (with a finite depth). Pixels are pooled over all frames of the
evaluated set (one ranking over the whole set, not a mean of per-frame values):
- coverage: covered / gt-valid pixels;
- outliers: covered pixels with |depth - gt| > 0.3 m, over the gt-valid pixels;
- MAE_valid, RMSE_valid: over the covered pixels;
- MAE_at_95: MAE over the 95 % of the gt-valid pixels the method ranks most confident.
  Covered pixels rank by confidence (higher first; a method without one ranks all of them
  equal), uncovered ones last, so a method covering less than 95 % has no value (None);
- the sparsification curve: the same MAE at coverage 100 %, 99 %, ..., 80 %.
Ties (equal confidence; confidences are binned in 65536 steps uniform in log-odds over
[1e-7, 1 - 1e-7], so that confidences close to 1 keep their order) share the boundary: the pixels
tied at the cut count with their mean error times the share of them the cut takes, the
expected value over every order of the tied pixels.

TEPE at equal coverage (ours; `TepeCoveragePool`), which a method cannot improve by
dropping pixels either: TEPE_at_97 / TEPE_at_96 is the release TEPE of the depth a method
delivers with its validity threshold raised to the confidence at which it keeps 97 % / 96 %
of the gt-valid pixels pooled over the evaluated frames (covered pixels ranked by
confidence, as for MAE_at_95; the pixels tied at the threshold are all kept, so a method
without a confidence keeps every pixel it covers), averaged over the frames with a
predecessor; None for a method that covers less. Raising the threshold only removes
pixels, so it works from a method's normal outputs.
"""
from __future__ import annotations

import numpy as np

from giga_tof_cl.depth import warp

MAX_DEPTH = 10.0
MIN_GT_DEPTH = 0.01
FRAME_METRICS = ("MAE", "RMSE", "AbsRel", "delta1")
TEMPORAL_METRICS = ("TEPE", "TEPE_nocc", "TEPE_valid")
METRICS = FRAME_METRICS + TEMPORAL_METRICS
OUTLIER_M = 0.3
COVERAGE_METRICS = ("coverage", "outliers", "MAE_at_95", "MAE_valid", "RMSE_valid")
TEPE_COVERAGES = (0.97, 0.96)


def tepe_coverage_key(coverage: float) -> str:
    """The result key of TEPE at `coverage` (0.97 -> TEPE_at_97)."""
    return f"TEPE_at_{round(100 * coverage)}"


TEPE_COVERAGE_METRICS = tuple(tepe_coverage_key(c) for c in TEPE_COVERAGES)
# coverage levels of the sparsification curve, 100 % down to 80 % in steps of 1 %
SPARSIFICATION_COVERAGES = tuple(round(1.0 - 0.01 * i, 2) for i in range(21))
CONFIDENCE_BINS = 65536
CONFIDENCE_LOGIT_RANGE = float(np.log((1 - 1e-7) / 1e-7))   # +-16.1


def clamp_prediction(pred):
    """Predictions outside (0, 10) m become 0 (= no prediction)."""
    pred = np.asarray(pred, np.float64)
    return np.where((pred >= MAX_DEPTH) | (pred <= 0) | ~np.isfinite(pred), 0.0, pred)


def delivered_depth(depth, valid):
    """The depth a method hands a user: 0 (no prediction) where it marks a pixel invalid."""
    return np.where(np.asarray(valid, bool), depth, 0).astype(np.float32)


def gt_valid(gt):
    """The ground-truth-valid pixels every metric scores: 0.01 < gt < 10."""
    g = np.asarray(gt, np.float64)
    return (g > MIN_GT_DEPTH) & (g < MAX_DEPTH)


def frame_metrics(pred, gt) -> dict:
    """MAE, RMSE, AbsRel, delta1 of one frame (NaN for all when the mask is empty)."""
    p = clamp_prediction(pred)
    g = np.asarray(gt, np.float64)
    mask = gt_valid(g) & (p > 0)
    if not mask.any():
        return {k: float("nan") for k in FRAME_METRICS}
    p, g = p[mask], g[mask]
    err = np.abs(p - g)
    return {"MAE": float(err.mean()), "RMSE": float(np.sqrt(np.mean(err ** 2))),
            "AbsRel": float(np.mean(err / g)),
            "delta1": float(np.mean(np.maximum(g / p, p / g) < 1.25))}


def warp_bilinear(image, flow):
    """image sampled bilinearly at (u + flow[0], v + flow[1]), the sample point clamped to
    the image (samples beyond the border take the border's values, as the release's clamped
    neighbour indices give them): the engine's own numpy warp, `giga_tof_cl.depth.warp`."""
    return warp(image, flow)


def tepe_scored(gt):
    """The pixels TEPE scores whatever the method delivers: 0.001 < gt_t < 10."""
    g = np.asarray(gt, np.float64)
    return (g > 0.001) & (g < MAX_DEPTH)


def temporal_error(pred_prev, pred, gt_prev, gt, flow):
    """(|(Wp(gt_{t-1}) - gt_t) - (Wp(pred_{t-1}) - pred_t)| per pixel (H, W), the TEPE mask
    (H, W): `tepe_scored` and pred_t > 0)."""
    p_prev, p = clamp_prediction(pred_prev), clamp_prediction(pred)
    g_prev, g = np.asarray(gt_prev, np.float64), np.asarray(gt, np.float64)
    diff = (warp_bilinear(g_prev, flow) - g) - (warp_bilinear(p_prev, flow) - p)
    return np.abs(diff), tepe_scored(g) & (p > 0)


def tepe(pred_prev, pred, gt_prev, gt, flow, occluded=None, delivered_only=False) -> float:
    """Temporal end-point error of frame t (NaN when the mask is empty); with `occluded`
    given, those pixels are left out too (TEPE_nocc); delivered_only: only where the
    warp reads delivered pixels of frame t-1 (TEPE_valid)."""
    err, mask = temporal_error(pred_prev, pred, gt_prev, gt, flow)
    if occluded is not None:
        mask &= ~np.asarray(occluded, bool)
    if delivered_only:   # the bilinear warp of the delivered mask is 1 only if all 4 are
        mask &= warp_bilinear(clamp_prediction(pred_prev) > 0, flow) > 1.0 - 1e-9
    if not mask.any():
        return float("nan")
    return float(err[mask].mean())


def frame_row(pred, gt, pred_prev=None, gt_prev=None, flow=None, occluded=None) -> dict:
    """All METRICS of one frame: the frame metrics, and TEPE / TEPE_nocc against the
    previous frame (NaN without a previous frame or flow; TEPE_nocc NaN without `occluded`)."""
    row = frame_metrics(pred, gt)
    row["TEPE"] = row["TEPE_nocc"] = row["TEPE_valid"] = float("nan")
    if pred_prev is not None and flow is not None:
        row["TEPE"] = tepe(pred_prev, pred, gt_prev, gt, flow)
        row["TEPE_valid"] = tepe(pred_prev, pred, gt_prev, gt, flow, delivered_only=True)
        if occluded is not None:
            row["TEPE_nocc"] = tepe(pred_prev, pred, gt_prev, gt, flow, occluded)
    return row


def sequence_frame_metrics(preds, gts, flows=None, occluded=None) -> list:
    """Per-frame metric dicts of one sequence: frame metrics for every frame, TEPE and
    TEPE_nocc for frames t >= 1 (NaN for frame 0 and when no flow is given)."""
    rows = []
    for t, (p, g) in enumerate(zip(preds, gts)):
        if t == 0 or flows is None:
            rows.append(frame_row(p, g))
        else:
            rows.append(frame_row(p, g, preds[t - 1], gts[t - 1], flows[t],
                                  None if occluded is None else occluded[t]))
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


class CoveragePool:
    """The equal-coverage metrics (module docstring) pooled over every frame `add`ed.

    Keeps per confidence bin the number of covered pixels and their summed absolute error,
    so memory does not grow with the number of frames."""

    def __init__(self, bins: int = CONFIDENCE_BINS):
        self.bins = bins
        self.count = np.zeros(bins, np.int64)
        self.error = np.zeros(bins, np.float64)
        self.gt_pixels = 0
        self.squared_error = 0.0
        self.outlier_pixels = 0

    def add(self, depth, valid, gt, confidence=None) -> None:
        """One frame (or a stack of frames): depth (m), valid (bool) and optional confidence
        (higher = more trusted, clipped to [0, 1]; None ranks every covered pixel equal),
        all of gt's shape."""
        g = np.asarray(gt, np.float64)
        d = np.asarray(depth, np.float64)
        valid = np.asarray(valid, bool)
        if d.shape != g.shape or valid.shape != g.shape:
            raise ValueError(f"depth {d.shape} and valid {valid.shape} must have the ground "
                             f"truth's shape {g.shape}")
        scored = gt_valid(g)
        with np.errstate(invalid="ignore"):
            covered = scored & valid & np.isfinite(d)
        err = np.abs(d[covered] - g[covered])
        if confidence is None:
            bin_index = np.full(err.shape, self.bins - 1, np.int64)
        else:
            c = np.asarray(confidence, np.float64)
            if c.shape != g.shape:
                raise ValueError(f"confidence {c.shape} must have the ground truth's shape "
                                 f"{g.shape}")
            c = c[covered]
            c = np.clip(np.where(np.isfinite(c), c, 0.0), 1e-7, 1.0 - 1e-7)
            z = np.log(c / (1.0 - c)) / CONFIDENCE_LOGIT_RANGE       # [-1, 1]
            bin_index = np.clip(np.rint((z + 1.0) * 0.5 * (self.bins - 1)), 0,
                                self.bins - 1).astype(np.int64)
        self.count += np.bincount(bin_index, minlength=self.bins)
        self.error += np.bincount(bin_index, weights=err, minlength=self.bins)
        self.gt_pixels += int(np.count_nonzero(scored))
        self.squared_error += float(np.sum(err ** 2))
        self.outlier_pixels += int(np.count_nonzero(err > OUTLIER_M))

    @property
    def covered_pixels(self) -> int:
        return int(self.count.sum())

    def mae_at(self, coverage: float) -> float | None:
        """MAE over the `coverage` share of the gt-valid pixels ranked most confident; None
        when the method covers fewer pixels than that (or there are none)."""
        wanted = coverage * self.gt_pixels
        covered = self.covered_pixels
        if wanted <= 0 or wanted > covered + 1e-9 * self.gt_pixels:
            return None
        wanted = min(wanted, covered)
        count, error = self.count[::-1], self.error[::-1]    # most confident first
        cum_count, cum_error = np.cumsum(count), np.cumsum(error)
        k = int(np.searchsorted(cum_count, wanted))            # the bin the cut falls in
        k = min(k, len(count) - 1)
        before_count = cum_count[k] - count[k]
        before_error = cum_error[k] - error[k]
        share = (wanted - before_count) / count[k] if count[k] else 0.0
        return float((before_error + share * error[k]) / wanted)

    def result(self) -> dict:
        """coverage, outliers, MAE_at_95, MAE_valid, RMSE_valid and the sparsification curve
        {"coverage": [1.0, ..., 0.8], "MAE": [...]} (None where a value does not exist)."""
        n, covered = self.gt_pixels, self.covered_pixels
        out = {"coverage": covered / n if n else None,
               "outliers": self.outlier_pixels / n if n else None,
               "MAE_at_95": self.mae_at(0.95),
               "MAE_valid": float(self.error.sum() / covered) if covered else None,
               "RMSE_valid": float(np.sqrt(self.squared_error / covered)) if covered else None}
        out["sparsification"] = {"coverage": list(SPARSIFICATION_COVERAGES),
                                 "MAE": [self.mae_at(c) for c in SPARSIFICATION_COVERAGES]}
        return out


class TepeCoveragePool:
    """TEPE at equal coverage (module docstring) over the frames `add`ed in stream order.

    Keeps every frame's delivered depth and confidence (float32 copies) and its ground
    truth and flow as given (not copied: an evaluation hands every method the same
    arrays), since the threshold is known only once every frame is in: unlike the other
    pools its memory grows with the frames, 8 bytes a pixel per method (a 320x240 test
    set of 80 frames: 49 MB) and 12 for the shared ground truth and flow."""

    def __init__(self, coverages=TEPE_COVERAGES):
        self.coverages = tuple(coverages)
        self.frames = []        # (depth, rank: confidence, -inf where not covered, gt, flow)
        self.gt_pixels = 0

    def add(self, depth, valid, gt, confidence=None, flow=None) -> None:
        """Frame t of a stream (the arguments of CoveragePool.add); flow (2, H, W): the
        ground-truth motion from frame t-1, None for the first frame of a sequence."""
        g = np.asarray(gt)
        d = np.asarray(depth, np.float32)
        with np.errstate(invalid="ignore"):
            covered = np.asarray(valid, bool) & np.isfinite(d)
        if confidence is None:
            c = np.ones(g.shape, np.float32)
        else:
            c = np.asarray(confidence, np.float32)
            c = np.clip(np.where(np.isfinite(c), c, 0.0), 0.0, 1.0)
        self.frames.append((np.where(covered, d, np.float32(0)),
                            np.where(covered, c, -np.inf).astype(np.float32), g, flow))
        self.gt_pixels += int(np.count_nonzero(gt_valid(g)))

    def tepe_at(self, coverage: float) -> float | None:
        """TEPE of the depth kept at the confidence that `coverage` of the gt-valid pixels
        reach; None when fewer are covered (or no frame has a predecessor)."""
        ranks = np.concatenate([r[gt_valid(g)] for _, r, g, _ in self.frames]) \
            if self.frames else np.zeros(0, np.float32)
        keep = round(coverage * self.gt_pixels)
        if keep < 1 or keep > ranks.size:
            return None
        threshold = np.partition(ranks, ranks.size - keep)[ranks.size - keep]
        if not np.isfinite(threshold):          # fewer covered pixels than `keep`
            return None
        tepes, previous = [], None
        for depth, rank, g, flow in self.frames:
            delivered = np.where(rank >= threshold, depth, np.float32(0))
            if flow is not None and previous is not None:
                value = tepe(previous[0], delivered, previous[1], g, flow)
                if np.isfinite(value):
                    tepes.append(value)
            previous = (delivered, g)
        return float(np.mean(tepes)) if tepes else None

    def result(self) -> dict:
        return {tepe_coverage_key(c): self.tepe_at(c) for c in self.coverages}


FLOW_PARTS = 3
FLOW_BINS = 4096
FLOW_LOG10_RANGE = (-3.0, 3.0)      # |flow| binned log-uniformly over 0.001-1000 px


class FlowPool:
    """TEPE by motion, pooled over every frame `add`ed: the TEPE-scored pixels
    (`tepe_scored`: ground truth only, so the same pixels for every method) are split into
    FLOW_PARTS equal shares by their ground-truth |flow_t|, slowest first; a share's TEPE
    is the mean temporal error over the pixels of it the method keeps (pred_t > 0).

    Keeps per |flow| bin the scored pixels, the kept ones and their summed error, so memory
    does not grow with the number of frames; a bin that a share boundary cuts counts with
    the share of its pixels on each side (the expected value over their order, as
    CoveragePool's ties)."""

    def __init__(self, parts: int = FLOW_PARTS, bins: int = FLOW_BINS):
        self.parts, self.bins = parts, bins
        self.scored = np.zeros(bins, np.int64)
        self.kept = np.zeros(bins, np.int64)
        self.error = np.zeros(bins, np.float64)

    def _bin(self, magnitude):
        lo, hi = FLOW_LOG10_RANGE
        z = (np.log10(np.maximum(magnitude, 1e-30)) - lo) / (hi - lo)
        return np.clip(np.floor(z * self.bins), 0, self.bins - 1).astype(np.int64)

    def _bin_edge(self, position: float) -> float:
        """|flow| (px) at a fractional bin position (log-uniform within a bin)."""
        lo, hi = FLOW_LOG10_RANGE
        return float(10 ** (lo + (hi - lo) * position / self.bins))

    def add(self, pred_prev, pred, gt_prev, gt, flow) -> None:
        """Frame t (the arguments of `tepe`)."""
        err, kept = temporal_error(pred_prev, pred, gt_prev, gt, flow)
        scored = tepe_scored(gt)
        index = self._bin(np.hypot(flow[0], flow[1]))
        self.scored += np.bincount(index[scored], minlength=self.bins)
        self.kept += np.bincount(index[kept], minlength=self.bins)
        self.error += np.bincount(index[kept], weights=err[kept], minlength=self.bins)

    def result(self) -> dict | None:
        """{"flow_px": the FLOW_PARTS - 1 |flow| boundaries between the shares (px per
        frame), "TEPE": per share (None where the method keeps none of it)}; None when no
        pixel was scored."""
        total = int(self.scored.sum())
        if total == 0:
            return None
        end = np.cumsum(self.scored).astype(np.float64)
        start = end - self.scored
        tepes, edges = [], []
        for k in range(self.parts):
            lo, hi = total * k / self.parts, total * (k + 1) / self.parts
            overlap = np.clip(np.minimum(end, hi) - np.maximum(start, lo), 0, None)
            share = np.divide(overlap, self.scored, out=np.zeros(self.bins),
                              where=self.scored > 0)
            kept = float(np.sum(share * self.kept))
            tepes.append(float(np.sum(share * self.error) / kept) if kept > 0 else None)
            if k < self.parts - 1:
                b = min(int(np.searchsorted(end, hi)), self.bins - 1)
                within = (hi - start[b]) / self.scored[b] if self.scored[b] else 0.0
                edges.append(self._bin_edge(b + within))
        return {"flow_px": edges, "TEPE": tepes}


def coverage_metrics(depth, valid, gt, confidence=None) -> dict:
    """CoveragePool.result() of one array or one stack of frames (T, H, W): pooled."""
    pool = CoveragePool()
    pool.add(depth, valid, gt, confidence)
    return pool.result()
