"""Baselines: noisy = unwrapped input, bilateral = libfreenect2-style two-stage filter."""
import numpy as np
import pytest
from giga_tof_train import baselines, metrics
from giga_tof_train.synth import dataset

from giga_tof_cl import tof


@pytest.fixture(scope="module")
def sequence():
    spec = dataset.SequenceSpec(width=96, height=72, frames=4, seed=21)
    return list(dataset.generate_frames(spec))


def test_noisy_baseline_of_clean_iq_is_the_ground_truth(sequence):
    f = sequence[0]
    clean = np.stack([[f.channels[f"gt.f{k}.I"], f.channels[f"gt.f{k}.Q"]] for k in range(3)])
    depth = baselines.noisy_depth(clean, f.frequencies_hz)
    valid = f.channels["gt.valid"] > 0
    assert np.abs(depth - f.channels["gt.depth"])[valid].max() < 1e-3


def test_joint_bilateral_keeps_a_constant_phasor_field_and_smooths_noise():
    rng = np.random.default_rng(0)
    depth = np.full((20, 20), 2.0)
    freqs = tof.PRESETS["dvtof"].frequencies_hz
    clean = tof.depth_amplitude_to_frame_iq(depth, 400.0, freqs)
    np.testing.assert_allclose(baselines.joint_bilateral_iq(clean, 1.0, 0.5), clean, rtol=1e-5, atol=1e-3)
    noisy = clean + rng.normal(0, 20, clean.shape)
    filtered = baselines.joint_bilateral_iq(noisy, 1.0, 0.5)
    assert np.std(filtered - clean) < 0.6 * np.std(noisy - clean)


def test_edge_aware_filter_drops_flying_pixels_only():
    depth = np.full((5, 5), 2.0)
    depth[2, 2] = 3.0  # a flying pixel: it and its neighbours see a 1 m spread
    out = baselines.edge_aware_drop(depth, np.ones((5, 5), bool), 0.05)
    assert out[2, 2] == 0 and out[1, 1] == 0 and out[0, 0] == 2.0 and (out > 0).sum() == 16


def test_bilateral_beats_noisy_in_mae_on_a_generated_sequence(sequence):
    rows = {m: [] for m in baselines.BASELINES}
    for f in sequence:
        for m, fn in baselines.BASELINES.items():
            out = fn(f.iq, f.frequencies_hz)
            rows[m].append(metrics.frame_metrics(metrics.delivered_depth(out["depth"], out["valid"]),
                                                 f.channels["gt.depth"]))
    mae = {m: metrics.average(r)["MAE"] for m, r in rows.items()}
    assert mae["bilateral"] < 0.8 * mae["noisy"], mae


def test_bilateral_returns_its_mask_and_the_depth_it_would_have_kept(sequence):
    """The edge-aware stage marks pixels invalid instead of zeroing them, so coverage sees
    every pixel it drops; the delivered depth is the one the stage used to return."""
    f = sequence[1]
    params = baselines.load_params()
    out = baselines.bilateral(f.iq, f.frequencies_hz, params)
    assert set(out) == {"depth", "valid", "confidence"} and out["confidence"] is None
    filtered = baselines.joint_bilateral_iq(f.iq, params["sigma_spatial"], params["sigma_range"])
    depth, _, unwrapped = baselines.unwrap_iq(filtered, f.frequencies_hz)
    np.testing.assert_array_equal(out["depth"], depth)
    dropped = unwrapped & ~out["valid"]
    assert dropped.any() and (out["depth"][dropped] > 0).all()
    np.testing.assert_array_equal(metrics.delivered_depth(out["depth"], out["valid"]),
                                  baselines.edge_aware_drop(depth, unwrapped, params["max_spread_rel"]))
    noisy = baselines.noisy(f.iq, f.frequencies_hz)
    gt = f.channels["gt.depth"]
    assert (metrics.coverage_metrics(out["depth"], out["valid"], gt)["coverage"]
            < metrics.coverage_metrics(noisy["depth"], noisy["valid"], gt)["coverage"])


def test_tuning_uses_the_training_split_and_keeps_pixels(tmp_path):
    dataset.write_dataset(tmp_path / "d", 2, 1, 2, width=48, height=32)
    small = {"sigma_spatial": (0.8,), "sigma_range": (0.3, 0.6), "max_spread_rel": (0.04, 1e9)}
    params = baselines.tune_bilateral(tmp_path / "d", max_frames=2, grid=small, out=tmp_path / "p.json")
    assert set(params) == {"sigma_spatial", "sigma_range", "max_spread_rel"}
    record = __import__("json").loads((tmp_path / "p.json").read_text())
    assert record["tuned_on"]["train_dir"].endswith("train") and record["kept_share"] >= baselines.MIN_KEPT_SHARE
    assert baselines.load_params(tmp_path / "p.json") == params
    with pytest.raises(Exception, match="training split"):
        baselines.tune_bilateral(tmp_path / "d" / "test", grid=small, out=None)
