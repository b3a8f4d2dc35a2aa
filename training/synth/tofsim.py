"""Time-of-Flight simulation of a rendered view (DATA.md); the ground-truth flow and
occlusion come from the renderer (render.py).

Signal model, per pixel and modulation frequency f (same amplitude for every frequency):

    A   = k * albedo * cos(incidence) / r^2       k: a white wall facing the camera at 1 m
                                                     gives A = `white_wall_counts`
    Z   = A exp(j phi), phi = 4 pi f r / c        clean phasor = ground-truth I/Q
    c_n = (2/N) Re(Z exp(j theta_n)) + beta       N correlation samples, theta_n = 2 pi n / N
    beta = 2A/N + ambient * albedo                the signal's own DC (modulation contrast 1,
                                                     so c_n >= 0) plus reflected ambient light
    c_n += sqrt(sigma_read^2 + kappa * max(c_n, 0)) * N(0, 1)     read + shot noise
    c_n  = round(clip(c_n, 0, saturation))       saturation, then the ADC's integer counts

and eq. (3) of giga_tof_cl.tof turns the samples back into I/Q; with this scaling the
noise-free I/Q equal Z exactly (I = A cos phi, Q = A sin phi).

Edge noise (the paper's "augmented" test set; optional). Applied to the phasors before the
samples are formed, so read/shot noise comes on top:
- discontinuities: pixels with a 3x3 neighbour whose radial distance differs by more than
  max(5 cm, 3 % of r);
- mixed pixels: every pixel within a band of 1 or 2 px around a discontinuity (the width is a
  coarse random field, so it varies along an edge) measures alpha * Z_fg + (1 - alpha) * Z_bg,
  alpha ~ U(0, 1) per pixel, Z_bg the phasor of the pixel in its 5x5 window whose distance
  differs most from its own (the other side of the edge);
- flying pixels: a fraction `flying_fraction` of the band pixels instead gets a clean phasor
  at a distance uniformly between its own and the other side's, with its own amplitude --
  a consistent wrong depth, unlike the frequency-dependent phase of a mixed pixel.
The ground truth stays the unmixed scene.
"""
from __future__ import annotations

import functools
import statistics
from dataclasses import asdict, dataclass

import numpy as np

from giga_tof_cl import tof


# Defaults: chosen so that the noisy input's MAE on the default test split lies in DATA.md's
# 5-15 cm band (most of it from wrong wrap counts at weak pixels, like a raw Kinect v2).
@dataclass(frozen=True)
class NoiseModel:
    white_wall_counts: float = 3000.0  # amplitude of a white wall facing the camera at 1 m
    ambient: float = 150.0  # counts per sample of reflected ambient light for albedo 1
    sigma_read: float = 9.0  # read noise std per sample, counts
    kappa: float = 1.2  # shot noise variance per count of sample value
    saturation: float = 12000.0  # per-sample clip, counts

    def as_dict(self):
        return asdict(self)


@dataclass(frozen=True)
class EdgeNoise:
    jump_abs_m: float = 0.05
    jump_rel: float = 0.03
    flying_fraction: float = 0.05

    def as_dict(self):
        return asdict(self)


def amplitude(geom, noise: NoiseModel):
    """A = k albedo cos(incidence) / r^2 (0 where nothing was rendered), float32."""
    r = geom.radial
    covered = r > 0
    a = np.float32(noise.white_wall_counts) * geom.albedo * geom.cos_incidence
    a /= np.where(covered, r * r, np.float32(1))
    a[~covered] = 0
    return a


def standard_normal(rng, shape):
    """float32 N(0, 1) draws: 16 random bits each pick one of 65,536 equally likely normal
    quantiles (`_normal_quantiles`). Twice as fast as Box-Muller on float32 uniforms here,
    six times numpy's float32 ziggurat: four draws from one 64-bit random word and a table
    look-up (the table stays in the L2 cache). The draws are within 4.3 of 0 (probability
    1.5e-5 beyond that for a normal); neighbouring quantiles are 4e-5 apart near 0, far
    finer than the integer counts the noise is rounded to."""
    n = int(np.prod(shape))
    bits = rng.bit_generator.random_raw((n + 3) // 4).view(np.uint16)[:n]
    return np.take(_normal_quantiles(), bits).reshape(shape)


@functools.lru_cache(maxsize=1)
def _normal_quantiles():
    """The normal quantiles at the centres of 65,536 equal-probability bins, scaled to unit
    variance (the bins' centres alone give 0.99998), float32."""
    nd = statistics.NormalDist()
    q = np.array([nd.inv_cdf((k + 0.5) / 65536) for k in range(65536)])
    q /= np.sqrt(np.mean(q * q))
    q = q.astype(np.float32)
    q.flags.writeable = False
    return q


def correlation_samples(iq, amp, albedo, thetas, noise: NoiseModel, rng):
    """Noisy, clipped, integer correlation samples (N, F, H, W) float32 for phasors iq
    (F, 2, H, W) with signal amplitude `amp` (for the DC term) and `albedo` (ambient).
    The noise is drawn per frequency, (N, H, W) at a time, in frequency order."""
    n = len(thetas)
    c = np.empty((n,) + iq[:, 0].shape, np.float32)
    dc = np.float32(2.0 / n) * amp
    dc += np.float32(noise.ambient) * albedo  # (H, W)
    tmp = np.empty((n,) + amp.shape, np.float32)
    # one frequency at a time: its N samples (1.2 MB at 320x240) stay in the cache
    for f in range(iq.shape[0]):
        cf = c[:, f]
        for k, theta in enumerate(thetas):  # c_k = (2/N) Re(Z exp(j theta_k)) + beta
            np.multiply(iq[f, 0], np.float32(2.0 / n * np.cos(theta)), out=cf[k])
            np.multiply(iq[f, 1], np.float32(2.0 / n * np.sin(theta)), out=tmp[k])
            cf[k] -= tmp[k]
            cf[k] += dc
        std = np.maximum(cf, np.float32(0), out=tmp)
        std *= np.float32(noise.kappa)
        std += np.float32(noise.sigma_read ** 2)
        np.sqrt(std, out=std)
        std *= standard_normal(rng, std.shape)
        cf += std
        np.clip(cf, np.float32(0), np.float32(noise.saturation), out=cf)
        np.rint(cf, out=cf)
    return c


def simulate(geom, freqs, thetas, noise: NoiseModel, rng, edge: EdgeNoise | None = None,
             edge_rng=None):
    """Noisy sensor I/Q (F, 2, H, W) float32 and the clean amplitude (H, W) of one view."""
    amp = amplitude(geom, noise)
    z = tof.depth_amplitude_to_frame_iq(geom.radial, amp, freqs, np.float32)
    if edge is not None:
        z, _ = apply_edge_noise(z, geom.radial, amp, geom.valid, freqs, edge, edge_rng)
    iq = np.empty_like(z)
    # one frequency at a time, so eq. (3) reads the samples while they are in the cache;
    # the noise comes in the order correlation_samples of all frequencies would draw it
    for f in range(len(freqs)):
        samples = correlation_samples(z[f:f + 1], amp, geom.albedo, thetas, noise, rng)
        iq[f] = samples_to_iq(samples, thetas)[0]
    return iq, amp


def samples_to_iq(samples, thetas):
    """(N, F, H, W) samples -> (F, 2, H, W) I/Q by eq. (3)."""
    i, q = tof.correlation_to_iq(samples, thetas)
    return np.stack([i, q], axis=1)


def iq_noise_std(iq, amp, albedo, thetas, noise: NoiseModel):
    """The model's standard deviation of I and Q (each (F, H, W)) before clipping:
    var(I) = sum_n cos^2(theta_n) var(c_n), var(Q) = sum_n sin^2(theta_n) var(c_n)."""
    n = len(thetas)
    cos_t = np.cos(thetas)[:, None, None, None]
    sin_t = np.sin(thetas)[:, None, None, None]
    c = (2.0 / n) * (iq[None, :, 0] * cos_t - iq[None, :, 1] * sin_t) + (2.0 / n) * amp + noise.ambient * albedo
    var = noise.sigma_read ** 2 + noise.kappa * np.maximum(c, 0)
    return np.sqrt((cos_t ** 2 * var).sum(0)), np.sqrt((sin_t ** 2 * var).sum(0))


# ---------------------------------------------------------------- edge noise

def _shift(a, dy, dx):
    """a shifted so that out[y, x] = a[y + dy, x + dx], edges replicated."""
    h, w = a.shape[-2:]
    ys = np.clip(np.arange(h) + dy, 0, h - 1)
    xs = np.clip(np.arange(w) + dx, 0, w - 1)
    return a[..., ys[:, None], xs[None, :]]


def discontinuities(radial, valid, edge: EdgeNoise):
    thr = np.maximum(edge.jump_abs_m, edge.jump_rel * radial)
    jump = np.zeros(radial.shape, bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy or dx:
                jump |= np.abs(_shift(radial, dy, dx) - radial) > thr
    return jump & (radial > 0)


def apply_edge_noise(iq, radial, amp, valid, freqs, edge: EdgeNoise, rng):
    """Mixed and flying pixels around depth discontinuities (module docstring); returns the
    modified phasors (F, 2, H, W) and the band mask."""
    h, w = radial.shape
    jump = discontinuities(radial, valid, edge)
    band1 = np.zeros_like(jump)
    band2 = np.zeros_like(jump)
    for dy in range(-2, 3):
        for dx in range(-2, 3):
            s = _shift(jump, dy, dx)
            band2 |= s
            if abs(dy) <= 1 and abs(dx) <= 1:
                band1 |= s
    # band width 2 where a coarse random field says so, else 1
    coarse = rng.random((h // 16 + 1, w // 16 + 1)) < 0.5
    wide = np.repeat(np.repeat(coarse, 16, 0), 16, 1)[:h, :w]
    band = (band1 | (band2 & wide)) & (radial > 0)
    # the other side of the edge: the 5x5 neighbour whose distance differs most
    best = np.zeros((h, w))
    other_iq = iq.copy()
    other_r = radial.copy()
    for dy in range(-2, 3):
        for dx in range(-2, 3):
            r_n = _shift(radial, dy, dx)
            diff = np.abs(r_n - radial)
            take = (diff > best) & (r_n > 0)
            best = np.where(take, diff, best)
            other_r = np.where(take, r_n, other_r)
            other_iq = np.where(take, _shift(iq, dy, dx), other_iq)
    band &= best > np.maximum(edge.jump_abs_m, edge.jump_rel * radial)
    alpha = rng.random((h, w)).astype(np.float32)
    mixed = alpha * iq + (1 - alpha) * other_iq
    flying = band & (rng.random((h, w)) < edge.flying_fraction)
    r_fly = radial + rng.random((h, w)) * (other_r - radial)
    fly_iq = tof.depth_amplitude_to_frame_iq(r_fly.astype(np.float32), amp, freqs)
    out = np.where(band, mixed, iq)
    out = np.where(flying, fly_iq, out)
    return out.astype(np.float32), band
