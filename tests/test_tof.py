"""ToF physics: numpy reference (giga_tof_cl.tof) properties, and kernels/tof.cl against it."""
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from giga_tof_cl import tof, tof_ops
from giga_tof_cl.errors import InputError

DVTOF = tof.PRESETS["dvtof"].frequencies_hz
KINECT = tof.PRESETS["kinect-v2"].frequencies_hz
KINECT_RANGE = tof.unambiguous_range(KINECT)
GENERIC = (20e6, 50e6)  # gcd 10 MHz -> 14.99 m
GENERIC_RANGE = tof.unambiguous_range(GENERIC)
BRUTE_FORCE_STEP = 10.0 / 4999  # the release's grid spacing over [0, 10] m


def synth_phases(depth, freqs, amplitude=1000.0):
    """Clean phases and amplitudes (F, ...) of radial `depth` through I/Q (float32)."""
    phases, amps = [], []
    for f in freqs:
        i, q = tof.depth_amplitude_to_iq(depth, amplitude, f)
        p, _, a = tof.iq_to_phase_depth_amplitude(i, q, f)
        phases.append(p)
        amps.append(a)
    return np.stack(phases), np.stack(amps)


def circular_diff(a, b, period):
    d = np.mod(np.asarray(a, np.float64) - b, period)
    return np.minimum(d, period - d)


def unwrap_brute_force(phases, freqs, max_range: float = tof.DEFAULT_MAX_RANGE, steps: int = 5000,
                       chunk: int = 4096):
    """The GIGA-ToF release's decoder, as a test reference: the d on an evenly spaced grid of
    `steps` points over [0, max_range] minimising sum_f (phi_f - mod(4 pi d f / c, 2 pi))^2.
    phases (F, H, W) radians -> depth (H, W) float32. Slow: O(steps * F) per pixel."""
    freqs = np.asarray(freqs, dtype=np.float64)
    phases = np.asarray(phases, dtype=np.float64)
    if phases.ndim != 3 or phases.shape[0] != freqs.size:
        raise ValueError(f"phases have shape {phases.shape}; expected ({freqs.size}, H, W)")
    grid = np.linspace(0.0, float(max_range), int(steps))
    model = np.mod(4.0 * np.pi * grid[:, None] * freqs[None, :] / tof.C_LIGHT, tof.TWO_PI)  # (S, F)
    flat = phases.reshape(freqs.size, -1).T  # (P, F)
    out = np.empty(flat.shape[0])
    for start in range(0, flat.shape[0], chunk):
        block = flat[start:start + chunk]
        cost = np.sum((block[:, None, :] - model[None, :, :]) ** 2, axis=2)  # (P, S)
        out[start:start + chunk] = grid[np.argmin(cost, axis=1)]
    return out.reshape(phases.shape[1:]).astype(np.float32)


# --- numpy reference ------------------------------------------------------------------------

def test_presets_match_data_md():
    assert DVTOF == pytest.approx((40e6, 30.3030303e6, 58.8235294e6))
    assert tof.PRESETS["dvtof"].width == 320 and tof.PRESETS["dvtof"].height == 240
    k = tof.PRESETS["kinect-v2"]
    assert k.frequencies_hz == (80e6, 16e6, 120e6) and k.phase_steps == 3
    np.testing.assert_allclose(k.thetas, [0, 2 * np.pi / 3, 4 * np.pi / 3])
    assert (k.width, k.height) == (512, 424)


def test_unambiguous_range_is_gcd_frequency_range():
    assert KINECT_RANGE == pytest.approx(tof.C_LIGHT / (2 * 8e6))  # 18.74 m
    # dvtof: gcd(40, 1000/33, 1000/17) MHz = 40/561 MHz
    assert tof.unambiguous_range(DVTOF) == pytest.approx(tof.C_LIGHT / (2 * 40e6 / 561))
    assert GENERIC_RANGE == pytest.approx(tof.C_LIGHT / (2 * 10e6))


@pytest.mark.parametrize("steps", [3, 4, 5, 8])
def test_correlation_to_iq_recovers_phase_and_amplitude(steps):
    rng = np.random.default_rng(steps)
    phi = rng.uniform(0, 2 * np.pi, (6, 7))
    alpha = rng.uniform(10, 1000, phi.shape)
    beta = rng.uniform(0, 500, phi.shape)
    thetas = np.arange(steps) * 2 * np.pi / steps
    samples = alpha / 2 * np.cos(phi + thetas[:, None, None]) + beta  # eq. (2)
    i, q = tof.correlation_to_iq(samples, thetas)
    phase, _, amplitude = tof.iq_to_phase_depth_amplitude(i, q, 40e6)
    np.testing.assert_allclose(circular_diff(phase, phi, 2 * np.pi), 0, atol=1e-5)
    # eq. (3) without scale: amplitude = N alpha / 4 for equally spaced steps; beta cancels
    np.testing.assert_allclose(amplitude, steps * alpha / 4, rtol=1e-5)


def test_correlation_to_iq_rejects_bad_shapes():
    with pytest.raises(InputError, match="at least 3"):
        tof.correlation_to_iq(np.zeros((2, 4, 4)), [0, np.pi])
    with pytest.raises(InputError, match="phase offsets"):
        tof.correlation_to_iq(np.zeros((4, 4, 4)), [0, 1, 2])


def test_depth_of_eq4_is_c_phi_over_4_pi_f():
    _, depth, _ = tof.iq_to_phase_depth_amplitude(np.array([0.0]), np.array([1.0]), 30e6)
    assert depth[0] == pytest.approx(tof.C_LIGHT * (np.pi / 2) / (4 * np.pi * 30e6), rel=1e-6)


def test_zero_and_nonfinite_iq_give_zero_never_nan():
    i = np.array([0.0, np.nan, np.inf, 1.0, -np.inf])
    q = np.array([0.0, 1.0, 1.0, np.nan, 0.0])
    for out in tof.iq_to_phase_depth_amplitude(i, q, 40e6):
        assert np.all(np.isfinite(out))
        assert np.all(out == 0)


@settings(max_examples=200, deadline=None)
@given(depth=st.floats(0.0, 18.0), amplitude=st.floats(1.0, 1e5),
       f=st.sampled_from(DVTOF + KINECT))
def test_depth_to_iq_to_depth_round_trip_modulo_ambiguity_range(depth, amplitude, f):
    i, q = tof.depth_amplitude_to_iq(np.array([depth]), amplitude, f)
    _, d, a = tof.iq_to_phase_depth_amplitude(i, q, f)
    r = tof.unit_range(f)
    assert circular_diff(d[0], depth, r) < 1e-6 * r + 1e-6
    assert a[0] == pytest.approx(amplitude, rel=1e-5)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(-1e4, 1e4, width=32), min_size=8, max_size=8),
       st.sampled_from([0.002, 1.0]), st.sampled_from(tof.COMPANDINGS))
def test_network_space_round_trip(values, scale, companding):
    iq = np.array(values, np.float32).reshape(2, 2, 2)
    back = tof.from_network(tof.to_network(iq, scale, companding), scale, companding)
    np.testing.assert_allclose(back, iq, rtol=1e-5, atol=1e-3)


def test_to_network_matches_model_md_formula():
    rng = np.random.default_rng(1)
    iq = rng.normal(0, 2000, (3, 2, 4, 5))
    iq[0, :, 0, 0] = 0  # m = 0 leaves the pixel unchanged
    m = np.abs(iq[:, 0:1]) + np.abs(iq[:, 1:2])
    with np.errstate(invalid="ignore", divide="ignore"):
        literal = np.where(m > 0, iq * (16 * np.sqrt(m + 36) - 96) / m, iq) / 500
    np.testing.assert_allclose(tof.to_network(iq, 1 / 500, "sqrt"), literal, rtol=1e-6)
    assert np.all(tof.to_network(iq, 1 / 500, "sqrt")[0, :, 0, 0] == 0)
    np.testing.assert_allclose(tof.to_network(iq, 0.5, "none"), iq * 0.5, rtol=1e-6)


def test_network_conversion_rejects_bad_arguments():
    with pytest.raises(InputError, match="companding"):
        tof.to_network(np.zeros((2, 2, 2)), 1.0, "log")
    with pytest.raises(InputError, match=r"\(\.\.\., 2, H, W\)"):
        tof.to_network(np.zeros((3, 2, 2)), 1.0, "none")
    with pytest.raises(InputError, match="scale"):
        tof.from_network(np.zeros((2, 2, 2)), 0.0, "sqrt")


# --- unwrapping -----------------------------------------------------------------------------

@pytest.mark.parametrize("freqs,max_range", [(DVTOF, 10.0), (KINECT, KINECT_RANGE),
                                             (GENERIC, GENERIC_RANGE)])
def test_unwrap_recovers_clean_depth_over_the_whole_range(freqs, max_range):
    depth = np.linspace(0, max_range, 4001, endpoint=False)[None, :]
    phases, amps = synth_phases(depth, freqs)
    d, conf, valid = tof.unwrap(phases, amps, freqs, max_range=max_range)
    assert valid.all()
    np.testing.assert_allclose(d, depth, atol=1e-5)
    assert conf.min() > 0.99


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), which=st.sampled_from(["dvtof", "kinect-v2", "generic"]))
def test_unwrap_property_clean_depth_anywhere_in_range(data, which):
    freqs, max_range = {"dvtof": (DVTOF, 10.0), "kinect-v2": (KINECT, KINECT_RANGE),
                        "generic": (GENERIC, GENERIC_RANGE)}[which]
    depth = np.array(data.draw(st.lists(st.floats(0.0, max_range * (1 - 1e-7)), min_size=1,
                                        max_size=16)))[None, :]
    amplitude = data.draw(st.floats(1.0, 1e4))
    phases, amps = synth_phases(depth, freqs, amplitude)
    d, _, valid = tof.unwrap(phases, amps, freqs, max_range=max_range)
    assert valid.all()
    np.testing.assert_allclose(d, depth, atol=2e-5 * max(1.0, max_range / 10))


def test_unwrap_equals_brute_force_on_clean_data():
    rng = np.random.default_rng(3)
    depth = rng.uniform(0, 10, (8, 50))
    phases, amps = synth_phases(depth, DVTOF)
    d, _, _ = tof.unwrap(phases, amps, DVTOF)
    brute = unwrap_brute_force(phases, DVTOF)
    # the brute force is exact up to half its grid step
    assert np.abs(brute - depth).max() <= BRUTE_FORCE_STEP / 2 + 1e-5
    assert np.abs(d - brute).max() <= BRUTE_FORCE_STEP / 2 + 1e-5


def test_unwrap_on_noisy_data_is_no_worse_than_brute_force_and_reports_confidence():
    rng = np.random.default_rng(4)
    depth = rng.uniform(0.3, 9.7, (20, 50))
    phases, amps = synth_phases(depth, DVTOF)
    noisy = np.mod(phases + rng.normal(0, 0.08, phases.shape), 2 * np.pi)
    d, conf, _ = tof.unwrap(noisy, amps, DVTOF)
    brute = unwrap_brute_force(noisy, DVTOF)
    wrong = np.abs(d - depth) > 0.5
    assert wrong.mean() <= (np.abs(brute - depth) > 0.5).mean()
    assert conf.min() >= 0 and conf.max() <= 1
    # confidence separates correctly and wrongly unwrapped pixels
    if wrong.any():
        assert conf[wrong].mean() < conf[~wrong].mean()
    clean_conf = tof.unwrap(phases, amps, DVTOF)[1]
    assert np.median(conf) < np.median(clean_conf)


def test_unwrap_invalid_pixels_get_zero_never_nan():
    phases, amps = synth_phases(np.full((1, 6), 4.2), DVTOF)
    phases[0, 0, 0] = np.nan
    phases[1, 0, 1] = np.inf
    amps[2, 0, 2] = np.nan
    amps[:, 0, 3] = 0.0  # zero amplitude: phase undefined
    amps[1, 0, 4] = 0.0
    d, conf, valid = tof.unwrap(phases, amps, DVTOF)
    assert valid.tolist() == [[False, False, False, False, False, True]]
    assert np.all(np.isfinite(d)) and np.all(np.isfinite(conf))
    assert np.all(d[~valid] == 0) and np.all(conf[~valid] == 0)
    assert d[0, 5] == pytest.approx(4.2, abs=1e-5)


def test_unwrap_amplitude_thresholds():
    phases, amps = synth_phases(np.full((1, 3), 2.0), KINECT)
    amps[:, 0, 0] = [2.0, 50, 50]  # smallest amplitude below 3
    amps[:, 0, 1] = [3.5, 3.5, 2.5]  # summed 9.5 < 10
    amps[:, 0, 2] = [4.0, 4.0, 4.0]  # summed 12 >= 10
    _, _, valid = tof.unwrap(phases, amps, KINECT, max_range=KINECT_RANGE, min_amplitude=3,
                             min_amplitude_sum=10)
    assert valid.tolist() == [[False, False, True]]


def test_unwrap_rejects_bad_arguments():
    phases = np.zeros((3, 2, 2))
    with pytest.raises(InputError, match="unambiguous range"):
        tof.unwrap(phases, phases, KINECT, max_range=20.0)
    with pytest.raises(InputError, match=r"\(3, H, W\)"):
        tof.unwrap(np.zeros((2, 2, 2)), np.zeros((2, 2, 2)), DVTOF)
    with pytest.raises(InputError, match="amplitudes"):
        tof.unwrap(phases, np.zeros((3, 2, 3)), DVTOF)
    with pytest.raises(InputError, match="frequency"):
        tof.unwrap(phases, phases, (40e6, -1.0, 3e6))
    with pytest.raises(InputError, match="wrap candidates"):
        tof.unwrap(np.zeros((2, 2, 2)), np.zeros((2, 2, 2)), (1e9, 1e9 + 1), max_range=1e4)


# --- kernels vs numpy -----------------------------------------------------------------------

@pytest.mark.parametrize("companding", tof.COMPANDINGS)
def test_kernel_network_conversion_matches_numpy(rt, companding):
    rng = np.random.default_rng(13)
    iq = rng.normal(0, 2000, (3, 2, 8, 13)).astype(np.float32)
    iq[1, :, 2, 3] = 0
    net = tof_ops.to_network(rt, iq, 1 / 500, companding)
    np.testing.assert_allclose(net, tof.to_network(iq, 1 / 500, companding), rtol=2e-6,
                               atol=1e-7)
    back = tof_ops.from_network(rt, net, 1 / 500, companding)
    np.testing.assert_allclose(back, tof.from_network(net, 1 / 500, companding), rtol=2e-6,
                               atol=1e-4)
    np.testing.assert_allclose(back, iq, rtol=1e-5, atol=2e-2)
    single = tof_ops.to_network(rt, iq[0], 1 / 500, companding)  # (2, H, W) form
    np.testing.assert_array_equal(single, net[0])


def numpy_unwrap_iq(iq, freqs, max_range, **kw):
    pa = [tof.iq_to_phase_depth_amplitude(iq[k, 0], iq[k, 1], f) for k, f in enumerate(freqs)]
    return tof.unwrap(np.stack([p for p, _, _ in pa]), np.stack([a for _, _, a in pa]), freqs,
                      max_range=max_range, **kw)


# widths that are not a multiple of the kernels' vector width on purpose
@pytest.mark.parametrize("freqs,max_range", [(DVTOF, 10.0), (KINECT, KINECT_RANGE),
                                             (GENERIC, GENERIC_RANGE)])
def test_kernel_unwrap_iq_matches_numpy_on_clean_and_noisy_data(rt, freqs, max_range):
    rng = np.random.default_rng(14)
    depth = rng.uniform(0, max_range, (24, 37))
    iq = tof.depth_amplitude_to_frame_iq(depth, 1000.0, freqs)
    d, conf, valid = tof_ops.unwrap_iq(rt, iq, freqs, max_range=max_range)
    assert valid.all()
    np.testing.assert_allclose(d, depth, atol=2e-5 * max_range)
    assert conf.min() > 0.99

    noisy = (iq + rng.normal(0, 60, iq.shape)).astype(np.float32)
    d_cl, c_cl, v_cl = tof_ops.unwrap_iq(rt, noisy, freqs, max_range=max_range)
    d_np, c_np, v_np = numpy_unwrap_iq(noisy, freqs, max_range)
    np.testing.assert_array_equal(v_cl, v_np)
    # the candidate choice may differ only where two candidates nearly tie
    decided = c_np > 1e-3
    np.testing.assert_allclose(d_cl[decided], d_np[decided], atol=1e-5 * max_range)
    np.testing.assert_allclose(c_cl[decided], c_np[decided], atol=1e-3)


def test_kernel_unwrap_iq_min_confidence_marks_ambiguous_pixels_invalid(rt):
    rng = np.random.default_rng(15)
    iq = (tof.depth_amplitude_to_frame_iq(rng.uniform(0, 10, (16, 21)), 1000.0, DVTOF)
          + rng.normal(0, 500, (3, 2, 16, 21)))
    _, conf, valid = tof_ops.unwrap_iq(rt, iq.astype(np.float32), DVTOF, min_confidence=0.5)
    _, _, valid_np = numpy_unwrap_iq(iq.astype(np.float32), DVTOF, 10.0, min_confidence=0.5)
    assert 0 < valid.sum() < valid.size
    np.testing.assert_array_equal(valid, valid_np)
    assert np.all(conf[valid] >= 0.5) and np.all(conf[~valid] == 0)


def test_kernel_unwrap_invalid_pixels_never_nan(rt):
    iq = tof.depth_amplitude_to_frame_iq(np.full((2, 5), 6.5), 1000.0, DVTOF)
    iq[0, 0, 0, 0] = np.nan
    iq[1, 1, 0, 1] = -np.inf
    iq[2, :, 0, 2] = 0.0           # zero amplitude at one frequency
    iq[:, :, 1, 3] = 0.0           # no signal at all
    d, conf, valid = tof_ops.unwrap_iq(rt, iq, DVTOF)
    want = np.ones((2, 5), bool)
    want[0, :3] = False
    want[1, 3] = False
    np.testing.assert_array_equal(valid, want)
    assert np.all(np.isfinite(d)) and np.all(np.isfinite(conf))
    assert np.all(d[~valid] == 0) and np.all(conf[~valid] == 0)
    np.testing.assert_allclose(d[valid], 6.5, atol=1e-4)


def test_kernel_wrappers_reject_bad_shapes(rt):
    with pytest.raises(InputError):
        tof_ops.unwrap_iq(rt, np.zeros((2, 2, 4, 4)), DVTOF)
    with pytest.raises(InputError):
        tof_ops.unwrap_iq(rt, np.zeros((3, 3, 4, 4)), DVTOF)
    with pytest.raises(InputError):
        tof_ops.to_network(rt, np.zeros((3, 4, 4)), 1.0, "sqrt")


def test_kernel_wrappers_release_their_buffers(rt):
    before = rt.live_buffers
    iq = tof.depth_amplitude_to_frame_iq(np.full((4, 4), 3.0), 1000.0, DVTOF)
    for _ in range(3):
        tof_ops.unwrap_iq(rt, iq, DVTOF)
        tof_ops.unwrap_hypotheses(rt, iq, DVTOF)
    assert rt.live_buffers == before


def test_unit_range_matches_single_frequency_ambiguity():
    assert tof.unit_range(80e6) == pytest.approx(tof.C_LIGHT / 160e6)
    assert math.isclose(tof.unit_range(16e6), 9.3685, rel_tol=1e-4)
