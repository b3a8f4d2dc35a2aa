"""Trusted depth (giga_tof_cl.depth): hypotheses, KDE vote, confidence, and the kernels of
kernels/tof.cl against them."""
import numpy as np
import pytest

from giga_tof_cl import depth, tof, tof_ops
from giga_tof_cl.errors import InputError, ModelFileError

DVTOF = tof.PRESETS["dvtof"].frequencies_hz
KINECT = tof.PRESETS["kinect-v2"].frequencies_hz
KINECT_RANGE = tof.unambiguous_range(KINECT)
SINGLE = (20e6,)
SINGLE_RANGE = tof.unit_range(20e6)


def noisy_scene(freqs, max_range, h=20, w=29, sigma=40.0, seed=0):
    """A tilted plane with a step (a depth edge) and I/Q noise; odd width on purpose."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    true_depth = 0.2 * max_range + 0.4 * max_range * x / w + 0.02 * y
    true_depth[:, w // 2:] += 0.2 * max_range
    amplitude = np.where(x < w // 2, 800.0, 300.0)
    iq = (tof.depth_amplitude_to_frame_iq(true_depth, amplitude, freqs)
          + rng.normal(0, sigma, (len(freqs), 2, h, w)))
    return iq.astype(np.float32), true_depth


# --- numpy reference ------------------------------------------------------------------------

@pytest.mark.parametrize("freqs,max_range", [(DVTOF, 10.0), (KINECT, KINECT_RANGE),
                                             (SINGLE, SINGLE_RANGE)])
def test_hypotheses_rank_the_true_depth_first_on_clean_data(freqs, max_range):
    true_depth = np.linspace(0.05, 0.98 * max_range, 6 * 11).reshape(6, 11)
    iq = tof.depth_amplitude_to_frame_iq(true_depth, 1000.0, freqs)
    hd, hr, amplitude = depth.hypotheses(iq, freqs, max_range)
    np.testing.assert_allclose(hd[0], true_depth, atol=1e-6 * max_range)
    assert hr[0].max() < 1e-10
    assert np.all(hr[1] > hr[0])
    np.testing.assert_allclose(amplitude, 1000.0, rtol=1e-6)  # float32 I/Q


def test_kde_vote_corrects_isolated_wrap_errors():
    """Pixels whose best hypothesis is a wrong wrap (swapped on purpose) take the one their
    neighbours support."""
    rng = np.random.default_rng(1)
    h, w = 16, 16
    truth = 3.0 + 0.01 * np.arange(w)[None, :] + np.zeros((h, 1))
    hd = np.stack([truth, truth + 2.548])           # second: one wrap of the finest frequency
    hr = np.stack([np.full((h, w), 1e-4), np.full((h, w), 5e-4)])
    wrong = rng.random((h, w)) < 0.08
    hd[:, wrong] = hd[::-1, wrong]
    hr[:, wrong] = np.stack([np.full(wrong.sum(), 4e-5), np.full(wrong.sum(), 6e-5)])
    d, margin, residual = depth.kde_vote(hd, hr, np.full((h, w), 500.0))
    np.testing.assert_allclose(d, truth, atol=1e-12)
    assert np.all(margin > 0)
    np.testing.assert_array_equal(residual[wrong], 6e-5)


def test_flying_pixels_at_a_depth_edge_get_low_confidence_and_are_rejected():
    """A dark mixed pixel (30 % of each surface's return) between a near bright surface and a
    far darker one: its depth lies between them; the default calibration rejects it."""
    h, w = 12, 12
    x = np.arange(w)[None, :] * np.ones((h, 1))
    near = tof.depth_amplitude_to_frame_iq(np.full((h, w), 2.0), 900.0, DVTOF)
    far = tof.depth_amplitude_to_frame_iq(np.full((h, w), 3.5), 400.0, DVTOF)
    iq = np.where(x < 6, near, far)
    iq[:, :, :, 6] = (0.3 * near + 0.3 * far)[:, :, :, 6]
    d, conf, valid, _ = depth.trusted_depth(iq, DVTOF)
    assert not valid[:, 6].any() and np.all(d[:, 6] == 0)
    assert valid[:, np.arange(w) != 6].all()
    assert conf[:, 6].max() < conf[:, np.arange(w) != 6].min()


def test_trusted_depth_on_noisy_scene_beats_per_pixel_unwrapping():
    iq, truth = noisy_scene(DVTOF, 10.0, sigma=120.0, seed=3)
    d_kde, conf, valid, _ = depth.trusted_depth(iq, DVTOF, depth.DepthSettings(min_confidence=0.0))
    d_px, _, valid_px, _ = depth.trusted_depth(iq, DVTOF, depth.DepthSettings(unwrap="pixel"))
    assert valid.all() and valid_px.all()
    px_errors = int(np.sum(np.abs(d_px - truth) > 0.5))
    assert px_errors > 0
    assert int(np.sum(np.abs(d_kde - truth) > 0.5)) < px_errors
    assert np.all((conf >= 0) & (conf <= 1))


def test_refine_averages_noise_and_keeps_a_depth_step():
    rng = np.random.default_rng(4)
    h, w = 20, 20
    truth = np.where(np.arange(w)[None, :] < 10, 2.0, 2.5) * np.ones((h, 1))
    noisy = truth + rng.normal(0, 0.01, (h, w))
    refined = depth.refine(noisy, np.full((h, w), 300.0))
    inner = np.abs(np.arange(w) - 9.5) > 3
    assert np.abs(refined - truth)[:, inner].mean() < 0.6 * np.abs(noisy - truth)[:, inner].mean()
    assert np.abs(refined - truth).max() < 0.05          # the 0.5 m step is not blended


def test_trusted_depth_unusable_pixels_are_invalid_zero_never_nan():
    iq = tof.depth_amplitude_to_frame_iq(np.full((3, 10), 4.0), 1000.0, DVTOF)
    iq[0, 0, 0, 0] = np.nan
    iq[1, 1, 0, 1] = np.inf
    iq[2, :, 0, 2] = 0.0
    for unwrap in depth.UNWRAP_METHODS:
        d, conf, valid, amplitude = depth.trusted_depth(iq, DVTOF, depth.DepthSettings(unwrap))
        for a in (d, conf, amplitude):
            assert np.all(np.isfinite(a))
        assert not valid[0, :3].any() and valid[1:].all()
        assert np.all(d[0, :3] == 0) and np.all(conf[0, :3] == 0) and np.all(amplitude[0, :3] == 0)


def test_min_confidence_one_marks_everything_below_it_invalid():
    iq, _ = noisy_scene(DVTOF, 10.0)
    _, conf, valid, _ = depth.trusted_depth(iq, DVTOF, depth.DepthSettings(min_confidence=1.0))
    np.testing.assert_array_equal(valid, conf >= 1.0)


def test_settings_and_calibration_reject_bad_values():
    with pytest.raises(InputError, match="unwrapping method"):
        depth.DepthSettings(unwrap="median")
    with pytest.raises(InputError, match="min_confidence"):
        depth.DepthSettings(min_confidence=1.5)
    good = depth.DEFAULT_CALIBRATION.to_metadata()
    assert depth.Calibration.from_metadata(good) == depth.DEFAULT_CALIBRATION
    for bad in ({**good, "features": ["x"]}, {**good, "weights": [1.0]},
                {**good, "bias": float("nan")}, {**good, "min_confidence": 2.0},
                {**good, "weights": ["1"] * 6}, "not a dict"):
        with pytest.raises(ModelFileError):
            depth.Calibration.from_metadata(bad)


# --- kernels vs numpy -----------------------------------------------------------------------

@pytest.mark.parametrize("freqs,max_range", [(DVTOF, 10.0), (KINECT, KINECT_RANGE),
                                             (SINGLE, SINGLE_RANGE)])
def test_kernel_depth_stage_matches_numpy(rt, freqs, max_range):
    iq, _ = noisy_scene(freqs, max_range, seed=5)
    iq[0, 0, 2, 3] = np.nan
    hd, hr, amplitude = depth.hypotheses(iq, freqs, max_range)
    k_hd, k_hr, k_amplitude = tof_ops.unwrap_hypotheses(rt, iq, freqs, max_range)
    np.testing.assert_allclose(k_amplitude, amplitude, rtol=1e-6)
    decided = hr[1] - hr[0] > 1e-6 * np.maximum(hr[1], 1e-30)    # no near-tie of the two
    np.testing.assert_allclose(k_hd[:, decided], hd[:, decided], atol=2e-6 * max_range)
    np.testing.assert_allclose(k_hr[0], hr[0], atol=1e-6)

    d, margin, residual = depth.kde_vote(hd, hr, amplitude)
    k_d, k_margin, k_residual = tof_ops.unwrap_kde(rt, hd, hr, amplitude)
    clear = margin > 1e-4
    np.testing.assert_allclose(k_d[clear], d[clear], atol=1e-6 * max_range)
    np.testing.assert_allclose(k_margin, margin, atol=1e-5)
    np.testing.assert_allclose(k_residual[clear], residual[clear], atol=1e-7)

    cal = depth.DEFAULT_CALIBRATION
    conf = depth.confidence(depth.confidence_features(d, margin, residual, amplitude), cal)
    conf = np.where(amplitude > 0, conf, 0.0)
    k_depth, k_conf, k_valid = tof_ops.depth_confidence(rt, d, margin, residual, amplitude, cal,
                                                        cal.min_confidence)
    np.testing.assert_allclose(k_conf, conf, atol=2e-6)
    sure = np.abs(conf - cal.min_confidence) > 1e-5
    np.testing.assert_array_equal(k_valid[sure], ((conf >= cal.min_confidence)
                                                  & (amplitude > 0))[sure])
    refined = depth.refine(d, amplitude)
    np.testing.assert_allclose(k_depth[k_valid], refined[k_valid], atol=2e-6 * max_range)
    assert np.all(k_depth[~k_valid] == 0)


# --- temporal confidence (giga-tof-st) ---------------------------------------------------------

TEMPORAL_CAL = depth.Calibration(depth.DEFAULT_CALIBRATION.weights, depth.DEFAULT_CALIBRATION.bias,
                                 0.99, (0.5, 0.97))


def test_temporal_calibration_round_trips_and_rejects_bad_values():
    meta = TEMPORAL_CAL.to_metadata()
    assert meta["temporal"] == {"beta": 0.5, "floor": 0.97}
    assert depth.Calibration.from_metadata(meta) == TEMPORAL_CAL
    assert "temporal" not in depth.DEFAULT_CALIBRATION.to_metadata()
    for bad in ({"beta": 1.0, "floor": 0.9}, {"beta": 0.5}, {"beta": 0.5, "floor": -0.1},
                {"beta": True, "floor": 0.9}, {"beta": 0.5, "floor": 0.9, "x": 1}, [0.5, 0.9]):
        with pytest.raises(ModelFileError, match="temporal"):
            depth.Calibration.from_metadata({**meta, "temporal": bad})


def test_temporal_confidence_smooths_in_space_then_follows_the_motion():
    h, w = 12, 20
    z = np.full((h, w), 8.0)
    z[5, 7] = -3.0                      # one doubtful pixel among sure ones
    usable = np.ones((h, w), bool)
    usable[0, 0] = False
    state = depth.TemporalState()
    first = depth.temporal_confidence(z, usable, state, TEMPORAL_CAL)
    g = depth.temporal_weights()
    assert g.sum() == pytest.approx(1.0) and g[4] == g.max()
    # its own confidence is below the floor: it keeps at most that
    assert first[5, 7] == pytest.approx(1 / (1 + np.exp(3.0)))
    # a neighbour is pulled down by it (G3), a far pixel is not
    assert first[5, 8] < first[2, 15] == pytest.approx(1 / (1 + np.exp(-8.0)))
    assert first[0, 0] == 0.0
    # the next frame: everything sure now; the previous state, moved 3 px right, still
    # holds the doubt where the motion puts it
    state.motion = np.stack([np.full((h, w), -3.0), np.zeros((h, w))])
    second = depth.temporal_confidence(np.full((h, w), 8.0), np.ones((h, w), bool), state,
                                       TEMPORAL_CAL)
    assert second[5, 10] < second[5, 7]
    assert np.argmin(second[3:8, 3:]) == np.ravel_multi_index((2, 7), (5, w - 3))
    np.testing.assert_allclose(state.previous[2, 15], 8.0)


def test_region_flow_is_constant_for_one_region_and_bilinear_between_centres():
    one = depth.region_flow(np.array([[[2.0]], [[-1.0]]]), 5, 7, 64.0)
    assert np.all(one[0] == 2.0) and np.all(one[1] == -1.0)
    two = depth.region_flow(np.array([[[0.0, 64.0]], [[0.0, 0.0]]]), 1, 128, 64.0)
    # centres at x = 31.5 and 95.5: clamped outside them, linear between
    assert two[0, 0, 0] == 0.0 and two[0, 0, 127] == 64.0
    np.testing.assert_allclose(two[0, 0, 63:65], [31.5, 32.5])


@pytest.mark.parametrize("first", [True, False])
def test_kernel_temporal_confidence_matches_numpy(rt, first):
    iq, _ = noisy_scene(DVTOF, 10.0, h=37, w=70, seed=3)
    iq[:, :, 4, 6] = 0.0                # an unusable pixel
    d, margin, residual, amplitude = depth.voted_depth(iq, DVTOF)
    z = depth.confidence_logit(depth.confidence_features(d, margin, residual, amplitude),
                               TEMPORAL_CAL)
    rng = np.random.default_rng(1)
    state = depth.TemporalState()
    previous = motion = None
    if not first:
        previous = state.previous = rng.uniform(-5, 12, z.shape)
        motion = rng.uniform(-15, 15, (2, 1, 2))
        state.motion = depth.region_flow(motion, *z.shape, 64.0)
    want = depth.temporal_confidence(z, amplitude > 0, state, TEMPORAL_CAL)
    k_depth, k_conf, k_valid, k_state = tof_ops.temporal_confidence(
        rt, d, margin, residual, amplitude, TEMPORAL_CAL, TEMPORAL_CAL.min_confidence,
        previous, motion)
    np.testing.assert_allclose(k_state, state.previous, atol=2e-5 * np.abs(state.previous).max())
    np.testing.assert_allclose(k_conf, want, atol=2e-6)
    sure = np.abs(want - TEMPORAL_CAL.min_confidence) > 1e-5
    valid = (want >= TEMPORAL_CAL.min_confidence) & (amplitude > 0)
    np.testing.assert_array_equal(k_valid[sure], valid[sure])
    assert not k_valid[4, 6] and k_conf[4, 6] == 0.0
    np.testing.assert_allclose(k_depth[k_valid], depth.refine(d, amplitude)[k_valid], atol=2e-5)
    assert np.all(k_depth[~k_valid] == 0)
