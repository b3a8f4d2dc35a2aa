"""From denoised I/Q to depth a user can trust: robust phase unwrapping by kernel-density
voting, flying-pixel features and a calibrated confidence. numpy reference; the OpenCL
twins are in kernels/tof.cl (wrappers: giga_tof_cl.tof_ops), the method in docs/DEPTH.md.

Three steps, each a kernel on the device:

1. `hypotheses`: per pixel, the two wrap-count hypotheses with the smallest phase
   residual (`tof.unwrap`'s enumeration and least-squares depth), and the mean amplitude.
2. `kde_vote`: each hypothesis i of pixel p is scored by the weighted kernel density of
   the neighbours' hypotheses around its depth (Lawin, Forssen and Ovren, ECCV 2016, the
   method of libfreenect2's KDE depth processor):
       score_i(p) = sum_{q in 5x5} g(q - p) sum_j L_j(q) k((d_i(p) - d_j(q))^2 / 2h^2),
       L_j(q) = a(q) k(r_j(q) / 2 s^2)
   with g a Gaussian of SPATIAL_SIGMA px, a the amplitude (0 outside the image and for
   unusable pixels: they do not vote), r the residual (cycles^2) and
   k(u) = max(0, 1 - u/4)^4, a compact approximation of exp(-u) (no exp per term on
   the device). The pixel takes the hypothesis of highest score; margin =
   (s_best - s_other) / (s_best + s_other).
3. `confidence`: a logistic model P(|depth error| <= 0.3 m) of six features (FEATURES),
   fitted per model on its training data (giga_tof_train.calibration), stored in the
   model file; valid = usable input and confidence >= min_confidence. The delivered depth
   is `refine`d: the mean of the 5x5 neighbours' voted depths weighted by
   g(q - p) a(q) k((d(p) - d(q))^2 / 2 h_r^2), an edge-preserving filter in depth (a step
   of more than 2.8 h_r is not blended) that averages out the noise the network leaves.
4. `temporal_confidence` (a calibration with `temporal`, streams of a model with region
   motion: giga-tof-st): the confidence's logit z, smoothed over 3x3 pixels and
   recursively over time along the stream's motion,
       s_t = (1 - beta) G3(z_t) + beta W(s_{t-1}),   s_0 = G3(z_0),
   G3 the normalised 3x3 Gaussian of TEMPORAL_SIGMA px (replicated border), W the bilinear
   warp by the motion (metrics' clamped sampling); the confidence becomes sigmoid(s_t),
   except that a pixel whose own confidence is below the calibration's floor keeps at
   most its own: smoothing never vouches for a pixel that is itself clearly bad. Validity
   then changes where the scene does, not from frame to frame (docs/DEPTH.md §4).

Unusable pixels (non-finite input or zero amplitude at some frequency) get amplitude 0,
take no part in the vote, and come out with depth 0, confidence 0, invalid.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from giga_tof_cl import tof
from giga_tof_cl.errors import InputError, ModelFileError

UNWRAP_METHODS = ("kde", "pixel")
DEFAULT_UNWRAP = "kde"
HYPOTHESES = 2           # hypotheses kept per pixel (libfreenect2 keeps 2 as well)
KDE_RADIUS = 2           # 5x5 neighbourhood
SPATIAL_SIGMA = 1.5      # px
DEPTH_BANDWIDTH = 0.1    # m, h
REFINE_BANDWIDTH = 0.08  # m, h_r
RESIDUAL_SIGMA = 0.007   # cycles, s
NO_HYPOTHESIS = 1e30     # residual of a missing second hypothesis (one candidate only)
OUTLIER_M = 0.3          # the error a confidence is the probability of staying within

FEATURES = ("log_amplitude", "amplitude_ratio", "depth_spread", "dark_edge", "kde_margin",
            "log_residual")
AMPLITUDE_FLOOR = 1e-3   # in log(a + floor)
RATIO_FLOOR = 1e-9
DEPTH_FLOOR = 0.1        # m, in the relative depth spread
RESIDUAL_FLOOR = 1e-9
LOGIT_RANGE = float(np.log((1 - 1e-7) / 1e-7))   # |z| is clamped to it (+-16.1)
TEMPORAL_SIGMA = 1.0     # px, G3
TEMPORAL_BETA = 0.5      # the weight of the previous frame's smoothed logit
TEMPORAL_FLOOR_SHARE = 0.005   # the floor: the confidence below which 0.5 % of training pixels lie


@dataclass(frozen=True)
class Calibration:
    """The confidence model: logistic weights per FEATURES, bias, and the default
    threshold chosen on the training data (valid = confidence >= min_confidence)."""
    weights: tuple
    bias: float
    min_confidence: float
    temporal: tuple | None = None     # (beta, floor) of `temporal_confidence`, or None

    def to_metadata(self) -> dict:
        meta = {"features": list(FEATURES), "weights": [float(w) for w in self.weights],
                "bias": float(self.bias), "min_confidence": float(self.min_confidence)}
        if self.temporal is not None:
            meta["temporal"] = {"beta": float(self.temporal[0]), "floor": float(self.temporal[1])}
        return meta

    @classmethod
    def from_metadata(cls, meta) -> Calibration:
        if not isinstance(meta, dict):
            raise ModelFileError("model metadata 'confidence' must be a JSON object")
        if meta.get("features") != list(FEATURES):
            raise ModelFileError(f"model confidence features {meta.get('features')} are not "
                                 f"this engine's {list(FEATURES)}")
        weights, bias, threshold = meta.get("weights"), meta.get("bias"), meta.get("min_confidence")
        numbers = (weights if isinstance(weights, list) else []) + [bias, threshold]
        if (not isinstance(weights, list) or len(weights) != len(FEATURES)
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                           and math.isfinite(v) and abs(v) < 1e6 for v in numbers)):
            raise ModelFileError("model metadata 'confidence' needs finite weights (one per "
                                 "feature), bias and min_confidence")
        if not 0.0 <= threshold <= 1.0:
            raise ModelFileError(f"model confidence min_confidence {threshold} is not in [0, 1]")
        temporal = meta.get("temporal")
        if temporal is not None:
            values = [temporal.get(k) for k in ("beta", "floor")] if isinstance(temporal, dict) else []
            if (len(values) != 2 or set(temporal) != {"beta", "floor"}
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                               and 0.0 <= v < 1.0 for v in values)):
                raise ModelFileError("model confidence 'temporal' needs beta and floor, each in "
                                     "[0, 1)")
            temporal = tuple(float(v) for v in values)
        return cls(tuple(float(w) for w in weights), float(bias), float(threshold), temporal)


# Fitted on the giga-tof-dvtof model's output on the dvtof training split (the shipped
# models carry their own); used for model files without a calibration.
DEFAULT_CALIBRATION = Calibration((1.2792, 5.5993, -1.3189, 1.3747, 1.7993, -0.36851), -6.6432,
                                  0.9919)


@dataclass(frozen=True)
class DepthSettings:
    """How denoised I/Q becomes depth: unwrapping method, confidence threshold (None: the
    calibration's), decode range."""
    unwrap: str = DEFAULT_UNWRAP
    min_confidence: float | None = None
    max_range: float = tof.DEFAULT_MAX_RANGE

    def __post_init__(self):
        if self.unwrap not in UNWRAP_METHODS:
            raise InputError(f"unknown unwrapping method '{self.unwrap}' "
                             f"(known: {', '.join(UNWRAP_METHODS)})")
        mc = self.min_confidence
        if mc is not None and not (isinstance(mc, (int, float)) and 0.0 <= mc <= 1.0):
            raise InputError(f"min_confidence must be in [0, 1], got {mc}")

    def threshold(self, calibration: Calibration) -> float:
        if self.min_confidence is not None:
            return float(self.min_confidence)
        return calibration.min_confidence if self.unwrap == "kde" else 0.0


def kernel_k(u):
    """k(u) = max(0, 1 - u/4)^4 ~ exp(-u) for u >= 0, exactly 0 from u = 4."""
    v = np.maximum(1.0 - np.asarray(u) * 0.25, 0.0)
    v = v * v
    return v * v


def spatial_weights() -> np.ndarray:
    """g over the (2R+1)^2 window, row-major from (-R, -R)."""
    r = np.arange(-KDE_RADIUS, KDE_RADIUS + 1)
    dy, dx = np.meshgrid(r, r, indexing="ij")
    return np.exp(-(dy * dy + dx * dx) / (2.0 * SPATIAL_SIGMA ** 2)).reshape(-1)


def _shifted(a, dy: int, dx: int):
    """a[..., y + dy, x + dx], 0 outside the image (as the kernels' zero border)."""
    h, w = a.shape[-2:]
    r = max(abs(dy), abs(dx))
    padded = np.pad(a, [(0, 0)] * (a.ndim - 2) + [(r, r), (r, r)])
    return padded[..., r + dy:r + dy + h, r + dx:r + dx + w]


def _window(radius: int):
    return [(dy, dx) for dy in range(-radius, radius + 1) for dx in range(-radius, radius + 1)]


def hypotheses(iq, freqs, max_range: float = tof.DEFAULT_MAX_RANGE):
    """Sensor I/Q (F, 2, H, W) -> (depth (2, H, W), residual (2, H, W), amplitude (H, W)):
    the two hypotheses of smallest residual (ties: the smaller wrap count first), depth
    clamped to [0, max_range]; amplitude = mean over frequencies, 0 for unusable pixels
    (their hypotheses are 0 too)."""
    plan = tof.unwrap_plan(freqs, max_range)
    iq = np.asarray(iq, np.float64)
    if iq.ndim != 4 or iq.shape[1] != 2 or iq.shape[0] != len(plan.frequencies_hz):
        raise InputError(f"I/Q has shape {iq.shape}; expected ({len(plan.frequencies_hz)}, 2, H, W)")
    finite = np.all(np.isfinite(iq), axis=(0, 1))
    iq = np.where(finite[None, None], iq, 0.0)
    amp = np.sqrt(iq[:, 0] ** 2 + iq[:, 1] ** 2)
    usable = finite & np.all(amp > 0, axis=0)
    t = np.mod(np.arctan2(iq[:, 1], iq[:, 0]) / tof.TWO_PI, 1.0)
    t = np.where(t >= 1.0, 0.0, t)
    R = plan.unit_range[:, None, None]
    w = plan.ls_weight[:, None, None]
    depths, residuals = [], []
    for n in range(plan.num_candidates):
        hypothesis = (t[plan.finest] + n) * plan.unit_range[plan.finest]
        wraps = np.floor(hypothesis / R - t + 0.5)
        wraps[plan.finest] = n
        u = t + wraps
        d = np.sum(w * u, axis=0)
        depths.append(d)
        residuals.append(np.sum((u - d / R) ** 2, axis=0))
    depths, residuals = np.stack(depths), np.stack(residuals)
    if plan.num_candidates == 1:
        depths = np.concatenate([depths, depths])
        residuals = np.concatenate([residuals, np.full_like(residuals, NO_HYPOTHESIS)])
    order = np.argsort(residuals, axis=0, kind="stable")[:HYPOTHESES]
    hd = np.clip(np.take_along_axis(depths, order, 0), 0.0, plan.max_range)
    hr = np.take_along_axis(residuals, order, 0)
    hd = np.where(usable[None], hd, 0.0)
    hr = np.where(usable[None], hr, 0.0)
    return hd, hr, np.where(usable, amp.mean(axis=0), 0.0)


def kde_vote(hyp_depth, hyp_residual, amplitude):
    """-> (depth, margin, residual) (H, W): the hypothesis each pixel's neighbourhood
    supports most (module docstring), the vote margin in [0, 1] and its residual."""
    hd = np.asarray(hyp_depth, np.float64)
    hr = np.asarray(hyp_residual, np.float64)
    a = np.asarray(amplitude, np.float64)
    vote = a[None] * kernel_k(hr / (2.0 * RESIDUAL_SIGMA ** 2))
    score = np.zeros_like(hd)
    inv_2h2 = 1.0 / (2.0 * DEPTH_BANDWIDTH ** 2)
    for g, (dy, dx) in zip(spatial_weights(), _window(KDE_RADIUS)):
        qd, qv = _shifted(hd, dy, dx), _shifted(vote, dy, dx)
        for j in range(HYPOTHESES):
            score += g * qv[j][None] * kernel_k((hd - qd[j][None]) ** 2 * inv_2h2)
    second = score[1] > score[0]
    depth = np.where(second, hd[1], hd[0])
    residual = np.where(second, hr[1], hr[0])
    hi, lo = np.maximum(score[0], score[1]), np.minimum(score[0], score[1])
    total = hi + lo
    with np.errstate(invalid="ignore", divide="ignore"):
        margin = np.where(total > 0, (hi - lo) / total, 0.0)
    usable = a > 0
    return (np.where(usable, depth, 0.0), np.where(usable, margin, 0.0),
            np.where(usable, residual, 0.0))


def refine(depth, amplitude) -> np.ndarray:
    """The delivered depth: the weighted mean of the 5x5 neighbours' voted depths (module
    docstring); unusable pixels keep 0."""
    d = np.asarray(depth, np.float64)
    a = np.asarray(amplitude, np.float64)
    num, den = np.zeros_like(d), np.zeros_like(d)
    inv_2h2 = 1.0 / (2.0 * REFINE_BANDWIDTH ** 2)
    for g, (dy, dx) in zip(spatial_weights(), _window(KDE_RADIUS)):
        qd = _shifted(d, dy, dx)
        weight = g * _shifted(a, dy, dx) * kernel_k((d - qd) ** 2 * inv_2h2)
        num += weight * qd
        den += weight
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / den, 0.0)


def confidence_features(depth, margin, residual, amplitude) -> np.ndarray:
    """(len(FEATURES), H, W): log amplitude, amplitude ratio to the brightest 3x3
    neighbour, relative 3x3 depth spread (over usable neighbours), their product (1 - ratio) * spread (a dark
    pixel at a depth edge: a flying pixel), vote margin, log residual."""
    d = np.asarray(depth, np.float64)
    a = np.asarray(amplitude, np.float64)
    near = _window(1)
    brightest = np.max(np.stack([_shifted(a, dy, dx) for dy, dx in near]), axis=0)
    ratio = a / np.maximum(brightest, RATIO_FLOOR)
    spread = np.max(np.stack([np.where(_shifted(a, dy, dx) > 0, np.abs(_shifted(d, dy, dx) - d), 0.0)
                              for dy, dx in near]), axis=0)
    spread = spread / np.maximum(d, DEPTH_FLOOR)
    return np.stack([np.log(a + AMPLITUDE_FLOOR), ratio, spread, (1.0 - ratio) * spread,
                     np.asarray(margin, np.float64),
                     np.log(np.asarray(residual, np.float64) + RESIDUAL_FLOOR)])


def confidence_logit(features, calibration: Calibration) -> np.ndarray:
    """z = bias + weights . features: the confidence is sigmoid(z)."""
    return calibration.bias + np.tensordot(np.asarray(calibration.weights), features, axes=1)


def confidence(features, calibration: Calibration) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-confidence_logit(features, calibration)))


def temporal_weights() -> np.ndarray:
    """G3 over the 3x3 window, row-major from (-1, -1), summing to 1."""
    g = np.exp(-np.array([dy * dy + dx * dx for dy, dx in _window(1)]) / (2.0 * TEMPORAL_SIGMA ** 2))
    return g / g.sum()


def warp(image, motion) -> np.ndarray:
    """image (H, W) bilinearly sampled at (x + motion[0], y + motion[1]), the point clamped
    into the image (border replicate)."""
    a = np.asarray(image, np.float64)
    h, w = a.shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    x = np.clip(x + motion[0], 0, w - 1)
    y = np.clip(y + motion[1], 0, h - 1)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    lx, ly = x - x0, y - y0
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    top = (1 - lx) * a[y0, x0] + lx * a[y0, x1]
    return (1 - ly) * top + ly * ((1 - lx) * a[y1, x0] + lx * a[y1, x1])


def region_flow(motion, h: int, w: int, cell: float) -> np.ndarray:
    """Region motion (2, rh, rw) -> (2, h, w): bilinear between region centres `cell` px
    apart, each coordinate clamped to the centres (docs/MODEL.md §8 (2))."""
    m = np.asarray(motion, np.float64)
    rh, rw = m.shape[1:]

    def axis(n, cells):
        u = np.clip((np.arange(n) + 0.5) / cell - 0.5, 0, cells - 1)
        i0 = np.floor(u).astype(np.int64)
        return i0, np.minimum(i0 + 1, cells - 1), u - i0
    y0, y1, ly = axis(h, rh)
    x0, x1, lx = axis(w, rw)
    rows = m[:, y0, :] * (1 - ly)[:, None] + m[:, y1, :] * ly[:, None]
    return rows[:, :, x0] * (1 - lx) + rows[:, :, x1] * lx


@dataclass
class TemporalState:
    """One stream's `temporal_confidence` state: the previous frame's smoothed logit s_{t-1}
    (None after a reset) and the motion from this frame to the previous one ((2, H, W)
    pixels, x first; set by the caller before each frame after the first)."""
    previous: np.ndarray | None = None
    motion: np.ndarray | None = None

    def reset(self) -> None:
        self.previous = self.motion = None


def temporal_confidence(logit, usable, state: TemporalState, calibration: Calibration):
    """Step 4 (module docstring): the logit z (H, W) of this frame -> its confidence (H, W),
    0 for unusable pixels; updates state.previous. z is clamped to +-LOGIT_RANGE (unusable
    pixels: -LOGIT_RANGE) so that a certain pixel cannot outweigh its neighbours without bound."""
    beta, floor = calibration.temporal
    z = np.where(usable, np.clip(np.asarray(logit, np.float64), -LOGIT_RANGE, LOGIT_RANGE),
                 -LOGIT_RANGE)
    h, w = z.shape
    padded = np.pad(z, 1, mode="edge")
    s = sum(g * padded[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
            for g, (dy, dx) in zip(temporal_weights(), _window(1)))
    if state.previous is not None:
        s = (1.0 - beta) * s + beta * warp(state.previous, state.motion)
    state.previous = s
    smoothed, own = 1.0 / (1.0 + np.exp(-s)), 1.0 / (1.0 + np.exp(-z))
    return np.where(usable, np.where(own < floor, np.minimum(own, smoothed), smoothed), 0.0)


def voted_depth(iq, freqs, max_range: float = tof.DEFAULT_MAX_RANGE):
    """Steps 1 and 2: sensor I/Q (F, 2, H, W) -> (voted depth, margin, residual,
    amplitude), each (H, W)."""
    hd, hr, amplitude = hypotheses(iq, freqs, max_range)
    return (*kde_vote(hd, hr, amplitude), amplitude)


def trusted_depth(iq, freqs, settings: DepthSettings = DepthSettings(),
                  calibration: Calibration = DEFAULT_CALIBRATION,
                  temporal: TemporalState | None = None):
    """Sensor I/Q (F, 2, H, W) -> (depth, confidence, valid, amplitude), each (H, W):
    depth float32 (0 where invalid), confidence float32 (0 for unusable pixels), valid
    bool, mean amplitude float32 (0 for unusable pixels). With a stream's `temporal` state
    and a calibration with `temporal`, the confidence is `temporal_confidence`'s."""
    threshold = settings.threshold(calibration)
    if settings.unwrap == "pixel":
        iq64 = np.asarray(iq, np.float64)
        phases, amplitudes = zip(*[tof.iq_to_phase_depth_amplitude(iq64[k, 0], iq64[k, 1], f)[::2]
                                   for k, f in enumerate(freqs)])
        amplitudes = np.stack(amplitudes)
        depth, conf, valid = tof.unwrap(np.stack(phases), amplitudes, freqs, settings.max_range,
                                        min_confidence=threshold)
        amplitude = np.where(np.all(amplitudes > 0, axis=0), amplitudes.mean(axis=0), 0.0)
        return depth, conf, valid, amplitude.astype(np.float32)
    depth, margin, residual, amplitude = voted_depth(iq, freqs, settings.max_range)
    z = confidence_logit(confidence_features(depth, margin, residual, amplitude), calibration)
    usable = amplitude > 0
    if temporal is not None and calibration.temporal is not None:
        conf = temporal_confidence(z, usable, temporal, calibration)
    else:
        conf = np.where(usable, 1.0 / (1.0 + np.exp(-z)), 0.0)
    valid = usable & (conf >= threshold)
    return (np.where(valid, refine(depth, amplitude), 0.0).astype(np.float32),
            conf.astype(np.float32), valid, amplitude.astype(np.float32))
