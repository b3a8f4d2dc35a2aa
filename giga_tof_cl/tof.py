"""Time-of-Flight physics (paper §3, DATA.md), numpy reference.

Conventions used everywhere in the project:

- I/Q arrays are sensor space unless a name says "network"; stacked I/Q have shape
  (..., 2, H, W) with I at [..., 0, :, :] and Q at [..., 1, :, :].
- Phase phi = atan2(Q, I) mod 2 pi in [0, 2 pi); radial depth r = c phi / (4 pi f) (eq. 4);
  amplitude sqrt(I^2 + Q^2). ToF measures the distance along the pixel's ray, not z.
- No scale is applied to eq. (3): for N equally spaced phase steps and samples
  c_k = (alpha/2) cos(phi + theta_k) + beta, I = (N alpha / 4) cos(phi), Q = (N alpha / 4) sin(phi).
- A pixel whose phase is undefined (zero amplitude) or whose input is not finite gets
  phase, depth and amplitude 0 -- never NaN; amplitude 0 marks it invalid in `unwrap`.

The OpenCL twins of these functions live in kernels/tof.cl (wrappers: giga_tof_cl.tof_ops).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from giga_tof_cl.errors import InputError

C_LIGHT = 299_792_458.0  # m/s
TWO_PI = 2.0 * math.pi

#: The GIGA-ToF release decodes depth in [0, 10] m; our default unwrapping range.
DEFAULT_MAX_RANGE = 10.0
#: Most wrap-count candidates `unwrap` will enumerate per pixel (guards absurd ranges).
MAX_CANDIDATES = 4096
COMPANDINGS = ("none", "sqrt")


@dataclass(frozen=True)
class SensorPreset:
    name: str
    frequencies_hz: tuple
    phase_steps: int
    width: int
    height: int

    @property
    def thetas(self) -> np.ndarray:
        """Phase offsets of the correlation samples: N equally spaced steps from 0."""
        return np.arange(self.phase_steps) * (TWO_PI / self.phase_steps)

    @property
    def unambiguous_range(self) -> float:
        return unambiguous_range(self.frequencies_hz)


PRESETS = {
    # DVToF follows the FLAT/Kinect raw conventions of the GLRUN and GIGA-ToF releases:
    # I/Q per frequency (4-step nominal); 320x240 in the paper.
    "dvtof": SensorPreset("dvtof", (40e6, 100e6 / 3.3, 100e6 / 1.7), 4, 320, 240),
    # Kinect v2: 80/16/120 MHz in libfreenect2's channel order, 3 steps at 0, 2pi/3, 4pi/3.
    "kinect-v2": SensorPreset("kinect-v2", (80e6, 16e6, 120e6), 3, 512, 424),
}


def get_preset(name: str) -> SensorPreset:
    try:
        return PRESETS[name]
    except KeyError:
        raise InputError(f"unknown sensor preset '{name}' (known: {', '.join(PRESETS)})") from None


# --- single frequency ----------------------------------------------------------------------

def unit_range(f: float) -> float:
    """Ambiguity range of one modulation frequency: c / (2 f) metres (one phase cycle)."""
    return C_LIGHT / (2.0 * float(f))


def correlation_to_iq(samples, thetas):
    """Eq. (3): I = sum_k cos(theta_k) c_k, Q = -sum_k sin(theta_k) c_k.

    samples: (N, ...) correlation samples c_theta for the N >= 3 phase offsets `thetas`
    (radians). Returns (i, q), each of shape samples.shape[1:], float32."""
    samples = np.asarray(samples)
    thetas = np.asarray(thetas, dtype=np.float64).reshape(-1)
    if samples.ndim < 1 or samples.shape[0] != thetas.size:
        raise InputError(f"correlation samples have shape {samples.shape}; expected "
                         f"({thetas.size}, ...) for {thetas.size} phase offsets")
    if thetas.size < 3:
        raise InputError(f"need at least 3 phase steps, got {thetas.size}")
    # A float32 sum, one sample at a time: for ADC counts (< 2^24) it agrees with a float64
    # sum to ~1e-5 counts (exactly for 4 steps, whose cos/sin are 0/+-1 up to 1e-16) at a
    # twentieth of the cost of converting the samples to float64.
    i = np.zeros(samples.shape[1:], np.float32)
    q = np.zeros(samples.shape[1:], np.float32)
    for c, s, sample in zip(np.cos(thetas), np.sin(thetas), samples):
        sample = np.asarray(sample, np.float32)
        i += np.float32(c) * sample
        q -= np.float32(s) * sample
    return i, q


def iq_to_phase_depth_amplitude(i, q, f):
    """Eq. (4): phase atan2(Q, I) mod 2 pi, radial depth c phi / (4 pi f), amplitude |I + jQ|.

    Zero-amplitude and non-finite pixels get 0 for all three (see the module docstring).
    Returns float32 arrays (phase, depth, amplitude)."""
    i = np.asarray(i, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    if i.shape != q.shape:
        raise InputError(f"I and Q shapes differ: {i.shape} vs {q.shape}")
    f = _check_frequency(f)
    good = np.isfinite(i) & np.isfinite(q)
    i = np.where(good, i, 0.0)
    q = np.where(good, q, 0.0)
    amplitude = np.hypot(i, q)
    phase = np.mod(np.arctan2(q, i), TWO_PI)
    phase = np.where(phase >= TWO_PI, 0.0, phase)  # mod of -tiny rounds up to 2 pi
    depth = phase * (C_LIGHT / (4.0 * math.pi * f))
    return phase.astype(np.float32), depth.astype(np.float32), amplitude.astype(np.float32)


def depth_amplitude_to_iq(depth, amplitude, f, precision=np.float64):
    """Synthesis, inverse of eq. (4): phi = 4 pi f r / c, I = A cos(phi), Q = A sin(phi).

    The phase is formed from the fractional number of cycles 2 f r / c so that long
    ranges keep their precision. Returns (i, q) float32, broadcast over depth and amplitude.
    `precision` float32 computes in float32 (several times faster; the phase is then good
    to ~1.5e-6 rad at 10 m and 59 MHz, 5e-6 rad at 120 MHz: for simulation, where the noise
    is far larger; ground truth uses the float64 default)."""
    precision = np.dtype(precision)
    if precision not in (np.float32, np.float64):
        raise InputError(f"precision must be float32 or float64, got {precision}")
    depth = np.asarray(depth, dtype=precision)
    amplitude = np.asarray(amplitude, dtype=precision)
    f = _check_frequency(f)
    cycles = depth * precision.type(2.0 * f / C_LIGHT)
    phase = precision.type(TWO_PI) * (cycles - np.floor(cycles))
    return ((amplitude * np.cos(phase)).astype(np.float32, copy=False),
            (amplitude * np.sin(phase)).astype(np.float32, copy=False))


def depth_amplitude_to_frame_iq(depth, amplitude, freqs, precision=np.float64) -> np.ndarray:
    """A multi-frequency frame's I/Q from depth: depth_amplitude_to_iq at every frequency of
    `freqs`, stacked as a frame's I/Q (F, 2, ...) float32 (the shape of depth and amplitude
    broadcast)."""
    return np.stack([np.stack(depth_amplitude_to_iq(depth, amplitude, f, precision))
                     for f in freqs])


def _check_frequency(f) -> float:
    f = float(f)
    if not (math.isfinite(f) and f > 0):
        raise InputError(f"modulation frequency must be a positive number of Hz, got {f}")
    return f


# --- network space (MODEL.md §1) ------------------------------------------------------------
#
# With m = |i| + |q|: compress multiplies (i, q) by (16 sqrt(m + 36) - 96) / m and expand by
# ((m/16 + 6)^2 - 36) / m; m = 0 leaves the pixel unchanged. Algebraically the factors are
# 16 / (sqrt(m + 36) + 6) and m / 256 + 3/4: the same numbers without the cancellation
# (and the division by m) that costs float32 precision at small m. Zero pixels stay zero.

def _companding_factor(m, compress: bool):
    if compress:
        return 16.0 / (np.sqrt(m + 36.0) + 6.0)
    return m / 256.0 + 0.75


def _check_network_args(iq, scale, companding):
    iq = np.asarray(iq)
    if iq.ndim < 3 or iq.shape[-3] != 2:
        raise InputError(f"I/Q array has shape {iq.shape}; expected (..., 2, H, W)")
    if companding not in COMPANDINGS:
        raise InputError(f"unknown companding '{companding}' (known: {', '.join(COMPANDINGS)})")
    scale = float(scale)
    if not (math.isfinite(scale) and scale > 0):
        raise InputError(f"network input scale must be positive, got {scale}")
    return iq, scale


def to_network(iq, scale: float, companding: str):
    """Sensor I/Q (..., 2, H, W) -> network space: compress(iq) * scale. float32.

    This is the one implementation of the conversion; NaN passes through unchanged
    (value validation belongs to the engine)."""
    iq, scale = _check_network_args(iq, scale, companding)
    x = iq.astype(np.float64)
    if companding == "sqrt":
        with np.errstate(invalid="ignore"):
            m = np.abs(x[..., 0:1, :, :]) + np.abs(x[..., 1:2, :, :])
            x = x * _companding_factor(m, compress=True)
    return (x * scale).astype(np.float32)


def from_network(iq, scale: float, companding: str):
    """Network-space I/Q (..., 2, H, W) -> sensor space: expand(iq / scale). float32."""
    iq, scale = _check_network_args(iq, scale, companding)
    x = iq.astype(np.float64) / scale
    if companding == "sqrt":
        with np.errstate(invalid="ignore"):
            m = np.abs(x[..., 0:1, :, :]) + np.abs(x[..., 1:2, :, :])
            x = x * _companding_factor(m, compress=False)
    return x.astype(np.float32)


# --- multi-frequency phase unwrapping -------------------------------------------------------

def _check_frequencies(freqs) -> np.ndarray:
    freqs = np.asarray(freqs, dtype=np.float64).reshape(-1)
    if freqs.size < 1:
        raise InputError("phase unwrapping needs at least one modulation frequency")
    for f in freqs:
        _check_frequency(f)
    return freqs


def unambiguous_range(freqs, max_denominator: int = 1000) -> float:
    """Combined unambiguous range c / (2 gcd(f_1, ..., f_F)) in metres.

    Each frequency is read as a rational number (denominator <= `max_denominator`, so
    100e6/3.3 = 10^9/33 Hz exactly); the gcd of rationals is gcd(numerators) / lcm(denominators).
    dvtof: 40, 1000/33, 1000/17 MHz -> gcd 40/561 MHz -> about 2102 m. kinect-v2: 8 MHz ->
    18.737 m (libfreenect2 quotes 18.75 m with c = 3e8)."""
    freqs = _check_frequencies(freqs)
    fracs = [Fraction(float(f)).limit_denominator(max_denominator) for f in freqs]
    num = 0
    den = 1
    for fr in fracs:
        num = math.gcd(num, fr.numerator)
        den = den * fr.denominator // math.gcd(den, fr.denominator)
    return C_LIGHT / (2.0 * num / den)


@dataclass(frozen=True)
class UnwrapPlan:
    """Per-frequency constants and the wrap-count enumeration shared by numpy and OpenCL.

    unit_range[k] = c / (2 f_k); the finest frequency (largest f) is enumerated over
    n in [0, num_candidates); ls_weight[k] = (1/R_k) / sum_j 1/R_j^2 gives the least-squares
    depth d = sum_k ls_weight[k] (t_k + n_k) from unwrapped phase cycles."""
    frequencies_hz: tuple
    unit_range: np.ndarray
    ls_weight: np.ndarray
    finest: int
    num_candidates: int
    max_range: float


def unwrap_plan(freqs, max_range: float = DEFAULT_MAX_RANGE) -> UnwrapPlan:
    freqs = _check_frequencies(freqs)
    max_range = float(max_range)
    combined = unambiguous_range(freqs)
    if not (math.isfinite(max_range) and max_range > 0):
        raise InputError(f"max_range must be a positive number of metres, got {max_range}")
    if max_range > combined * (1 + 1e-9):
        raise InputError(f"max_range {max_range:g} m exceeds the combined unambiguous range "
                         f"{combined:.4g} m of frequencies {tuple(freqs.tolist())} Hz")
    ranges = C_LIGHT / (2.0 * freqs)
    finest = int(np.argmin(ranges))
    count = max(1, math.ceil(max_range / ranges[finest] - 1e-9))
    if count > MAX_CANDIDATES:
        raise InputError(f"max_range {max_range:g} m needs {count} wrap candidates "
                         f"(limit {MAX_CANDIDATES}); choose a smaller range")
    inv = 1.0 / ranges
    return UnwrapPlan(tuple(freqs.tolist()), ranges, inv / np.sum(inv * inv), finest, count,
                      max_range)


def unwrap(phases, amplitudes, freqs, max_range: float = DEFAULT_MAX_RANGE,
           min_amplitude: float = 0.0, min_amplitude_sum: float = 0.0,
           min_confidence: float = 0.0):
    """Multi-frequency phase unwrapping -> (depth, confidence, valid), each (H, W).

    phases (F, H, W) in radians (any finite value; reduced mod 2 pi), amplitudes (F, H, W),
    freqs (F,) Hz. Depth is radial, metres, in [0, max_range].

    Method (the choice, documented): per pixel, with t_k = phi_k / 2 pi the phase in cycles
    and R_k = c / (2 f_k), enumerate the wrap count n of the finest frequency (largest f,
    hence the smallest depth noise) over [0, ceil(max_range / R_fine)); each gives a depth
    hypothesis (t_fine + n) R_fine, every other frequency takes the wrap count nearest to that
    hypothesis (round(d / R_k - t_k), which also absorbs a phase that noise carried across
    2 pi), and the least-squares depth of the unwrapped phases, d = argmin
    sum_k (t_k + n_k - d / R_k)^2, is scored by that residual -- the objective of the GIGA-ToF
    release's brute force (equal weight per frequency's phase), without its 5000-step grid.
    On clean data the right hypothesis has residual 0 and every other one a positive residual
    as long as max_range does not exceed the combined unambiguous range (checked), so the
    result equals the brute force up to its 2 mm grid. For dvtof the default 10 m is the
    release's decode range (the combined range is ~2102 m); for kinect-v2 pass
    max_range=unambiguous_range(freqs) (18.74 m, libfreenect2's range) together with its
    amplitude thresholds (min_amplitude=3, min_amplitude_sum=10) if wanted.

    confidence = 1 - sqrt(best residual / second-best residual) in [0, 1]: a dealiasing
    margin; 1 on clean data, near 0 when another wrap count explains the phases about as well
    (1 when there is only one candidate).

    valid: all phases and amplitudes finite, every amplitude > min_amplitude (so zero
    amplitude is always invalid), summed amplitude >= min_amplitude_sum, confidence >=
    min_confidence. A depth that noise puts just outside [0, max_range] is clamped to it (as
    the brute force's grid would). Invalid pixels get depth 0 and confidence 0; outputs never
    contain NaN. Returns float32 depth, float32 confidence,
    bool valid."""
    plan = unwrap_plan(freqs, max_range)
    phases = np.asarray(phases, dtype=np.float64)
    amplitudes = np.asarray(amplitudes, dtype=np.float64)
    nf = len(plan.frequencies_hz)
    if phases.ndim != 3 or phases.shape[0] != nf:
        raise InputError(f"phases have shape {phases.shape}; expected ({nf}, H, W) for "
                         f"{nf} frequencies")
    if amplitudes.shape != phases.shape:
        raise InputError(f"amplitudes have shape {amplitudes.shape}; expected {phases.shape}")

    finite = np.all(np.isfinite(phases), axis=0) & np.all(np.isfinite(amplitudes), axis=0)
    phases = np.where(np.isfinite(phases), phases, 0.0)
    amplitudes = np.where(np.isfinite(amplitudes), amplitudes, 0.0)
    cycles = phases / TWO_PI
    t = cycles - np.floor(cycles)  # [0, 1)
    t = np.where(t >= 1.0, 0.0, t)

    R = plan.unit_range[:, None, None]
    w = plan.ls_weight[:, None, None]
    best = np.full(phases.shape[1:], np.inf)
    second = np.full(phases.shape[1:], np.inf)
    depth = np.zeros(phases.shape[1:])
    for n in range(plan.num_candidates):
        hypothesis = (t[plan.finest] + n) * plan.unit_range[plan.finest]
        wraps = np.floor(hypothesis / R - t + 0.5)  # nearest wrap (as the kernel rounds)
        wraps[plan.finest] = n
        u = t + wraps
        d = np.sum(w * u, axis=0)
        res = np.sum((u - d / R) ** 2, axis=0)
        better = res < best
        second = np.where(better, best, np.minimum(second, res))
        best = np.where(better, res, best)
        depth = np.where(better, d, depth)

    if plan.num_candidates == 1:
        confidence = np.ones_like(best)
    else:
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio = np.where(second > 0, best / second, 1.0)
        confidence = 1.0 - np.sqrt(np.clip(ratio, 0.0, 1.0))

    valid = (finite & np.all(amplitudes > min_amplitude, axis=0)
             & (np.sum(amplitudes, axis=0) >= min_amplitude_sum)
             & (confidence >= min_confidence))
    depth = np.where(valid, np.clip(depth, 0.0, plan.max_range), 0.0)
    confidence = np.where(valid, confidence, 0.0)
    return depth.astype(np.float32), confidence.astype(np.float32), valid
