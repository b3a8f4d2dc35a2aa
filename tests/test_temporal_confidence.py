"""giga-tof-st's temporal confidence (docs/DEPTH.md §4) through the engines: the OpenCL
Engine equals the torch backend's host twin, a reset starts it over, the previous frame
changes the confidence, and a calibration without `temporal` leaves it per frame."""
import numpy as np
import pytest
from giga_tof_train.torch_engine import TorchEngine

from giga_tof_cl import Engine, depth, tof
from giga_tof_cl.io import Frame
from giga_tof_cl.modelfile import load_model, resolve_model, save_model

DVTOF = tof.PRESETS["dvtof"].frequencies_hz


def moving_scene(n=3, h=32, w=48, step=3, seed=0, noise=15.0):
    """Frames of a noisy slanted plane with a near box, everything moving `step` px right a
    frame: a depth edge that moves, as validity should."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    frames = []
    for t in range(n):
        d = 2.0 + 0.01 * (x - step * t) + 0.005 * y
        d = np.where((abs(x - 16 - step * t) < 8) & (abs(y - 16) < 8), 1.2, d)
        iq = tof.depth_amplitude_to_frame_iq(d, 400.0, DVTOF)
        frames.append(Frame((iq + rng.normal(0, noise, iq.shape)).astype(np.float32), DVTOF))
    return frames


@pytest.fixture(scope="module")
def temporal_model(tmp_path_factory):
    tensors, meta = load_model(resolve_model("giga-tof-st-dvtof"))
    conf = dict(meta["confidence"])
    conf["temporal"] = {"beta": 0.5, "floor": 0.97}
    conf["min_confidence"] = 0.995
    path = tmp_path_factory.mktemp("st") / "st-temporal.safetensors"
    return save_model(path, tensors, {**meta, "confidence": conf})


def logit(c):
    c = np.clip(np.asarray(c, np.float64), 1e-7, 1 - 1e-7)
    return np.log(c / (1 - c))


def test_engine_equals_the_torch_twin_over_a_stream(temporal_model):
    """Frames 0-2 use both state planes of the engine in turn; then a denoise_iq call, after
    which both start the confidence over."""
    frames = moving_scene(5)
    with Engine(temporal_model) as engine, TorchEngine(temporal_model) as twin:
        for t, frame in enumerate(frames):
            if t == 3:
                iq = tof.to_network(frame.iq, engine.input_space["scale"],
                                    engine.input_space["companding"])
                np.testing.assert_allclose(engine.denoise_iq(iq), twin.denoise_iq(iq), atol=1e-4)
                continue
            a, b = engine.denoise(frame), twin.denoise(frame)
            np.testing.assert_allclose(a["confidence"], b["confidence"], atol=1e-5, err_msg=str(t))
            sure = np.abs(b["confidence"] - 0.995) > 1e-4
            np.testing.assert_array_equal(a["valid"][sure], b["valid"][sure])
            both = a["valid"] & b["valid"]
            np.testing.assert_allclose(a["depth"][both], b["depth"][both], atol=1e-4)


def test_the_previous_frame_changes_the_confidence_and_a_reset_forgets_it(temporal_model):
    frames = moving_scene()
    with Engine(temporal_model) as engine:
        first = engine.denoise(frames[0])["confidence"]
        streamed = engine.denoise(frames[1])["confidence"]
        engine.reset()
        assert np.array_equal(engine.denoise(frames[0])["confidence"], first)
        engine.reset()
        restarted = engine.denoise(frames[1])["confidence"]
    # in logit terms the previous frame moves the confidence by a visible amount
    assert np.abs(logit(streamed) - logit(restarted)).max() > 0.1


def test_without_temporal_the_confidence_is_per_frame(temporal_model, tmp_path):
    tensors, meta = load_model(temporal_model)
    conf = {k: v for k, v in meta["confidence"].items() if k != "temporal"}
    plain = save_model(tmp_path / "plain.safetensors", tensors, {**meta, "confidence": conf})
    frames = moving_scene()
    with Engine(plain) as engine:
        engine.denoise(frames[0])
        streamed = engine.denoise(frames[1])
        engine.reset()
        restarted_first = engine.denoise(frames[1])
    # the network's own temporal term still acts; the confidence is the per-frame logistic
    # of what the network delivered, with no smoothing: per-frame recomputation agrees
    d, margin, residual, amplitude = depth.voted_depth(streamed["iq"], DVTOF)
    cal = depth.Calibration.from_metadata(conf)
    want = depth.confidence(depth.confidence_features(d, margin, residual, amplitude), cal)
    np.testing.assert_allclose(streamed["confidence"], np.where(amplitude > 0, want, 0), atol=1e-5)
    assert restarted_first["confidence"].shape == streamed["confidence"].shape


@pytest.mark.parametrize("backend", ["opencl", "torch"])
def test_another_sensor_mode_mid_stream_needs_a_reset(temporal_model, backend):
    from giga_tof_cl.errors import InputError

    frame = moving_scene(1)[0]
    other = Frame(frame.iq, tuple(2 * f for f in DVTOF))
    with (Engine if backend == "opencl" else TorchEngine)(temporal_model) as engine:
        engine.denoise(frame)
        with pytest.raises(InputError, match="modulation frequencies .* call reset"):
            engine.denoise(other)
        engine.reset()
        engine.denoise(other)


def test_a_depth_settings_change_restarts_the_confidence_on_both_backends(temporal_model):
    from dataclasses import replace

    frames = moving_scene(3, noise=250.0)    # noisy enough for doubtful pixels
    with Engine(temporal_model) as engine, TorchEngine(temporal_model) as twin:
        for t, frame in enumerate(frames):
            if t == 2:      # a new decode range rebuilds the engine's depth stage
                for e in (engine, twin):
                    e.depth_settings = replace(e.depth_settings, max_range=9.0)
            a, b = engine.denoise(frame), twin.denoise(frame)
            # in logits, where float32 resolves them (near 1 a confidence hides what the
            # state holds)
            mid = (b["confidence"] > 1e-3) & (b["confidence"] < 0.999)
            assert mid.sum() > 20
            np.testing.assert_allclose(logit(a["confidence"])[mid], logit(b["confidence"])[mid],
                                       atol=1e-3, err_msg=str(t))
