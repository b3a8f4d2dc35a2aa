"""Engine end to end against the torch reference (giga_tof_train.models), stream cache vs
recomputation (bitwise), first-frame self reference, bad inputs, no buffer leaks."""
import itertools
import json

import numpy as np
import pytest
import torch
from giga_tof_train.models import to_tensors
from giga_tof_train.validate import random_model

from giga_tof_cl import depth, tof
from giga_tof_cl.engine import Engine, denoise_frame
from giga_tof_cl.errors import DeviceError, InputError, ModelFileError
from giga_tof_cl.io import Frame
from giga_tof_cl.modelfile import METADATA_KEY, default_metadata

ARCHS = ("glrun", "giga-tof", "giga-tof-paper")
E2E_RTOL = 1e-4          # end to end: max abs error <= 1e-4 max|ref|


def frames(n, h, w, seed=1, f=None):
    rng = np.random.default_rng(seed)
    shape = (2, h, w) if f is None else (f, 2, h, w)
    return [(0.5 * rng.standard_normal(shape)).astype(np.float32) for _ in range(n)]


def torch_stream(model, arch, xs):
    """Reference outputs of a stream: GIGA forms get the previous input as reference."""
    outs, prev = [], None
    with torch.no_grad():
        for x in xs:
            t = torch.from_numpy(x)[None]
            if arch == "glrun":
                y = model(t)
            else:
                y = model(t, None if prev is None else torch.from_numpy(prev)[None])
            outs.append(y[0].numpy())
            prev = x
    return outs


def assert_close(got, want, rtol=E2E_RTOL):
    scale = float(np.abs(want).max())
    err = float(np.abs(got - want).max())
    assert err <= rtol * scale, f"max abs err {err:.3g} > {rtol:g} * {scale:.3g}"


@pytest.mark.parametrize("arch", ARCHS)
@pytest.mark.parametrize("h,w", [(24, 40), (17, 30)])
def test_engine_matches_torch_stream(rt, models, arch, h, w):
    model, path = models[arch]
    xs = frames(3, h, w)
    with Engine(path, device=rt) as engine:
        got = [engine.denoise_iq(x) for x in xs]
    for g, want in zip(got, torch_stream(model, arch, xs)):
        assert g.shape == (2, h, w) and g.dtype == np.float32
        assert_close(g, want)


def test_engine_smallest_size(rt, models):
    model, path = models["giga-tof"]
    xs = frames(2, 1, 1)
    with Engine(path, device=rt) as engine:
        got = [engine.denoise_iq(x) for x in xs]
    for g, want in zip(got, torch_stream(model, "giga-tof", xs)):
        assert_close(g, want)


@pytest.mark.parametrize("arch", ["giga-tof", "giga-tof-paper"])
def test_stream_cache_equals_recomputation_exactly(rt, models, arch):
    xs = frames(4, 17, 30, seed=2)
    with Engine(models[arch][1], device=rt) as engine:
        streamed = [engine.denoise_iq(x) for x in xs]
        recomputed = [engine.denoise_pair(xs[0])] + [
            engine.denoise_pair(x, prev) for prev, x in itertools.pairwise(xs)]
    for s, r in zip(streamed, recomputed):
        assert np.array_equal(s, r)
    # and the reference really matters: frame 1 against itself differs
    assert not np.array_equal(streamed[1], engine.denoise_pair(xs[1]))


@pytest.mark.parametrize("arch", ["glrun", "giga-tof", "giga-tof-st"])
def test_pairs_run_bound_like_frames_and_bind_once(rt, models, monkeypatch, arch):
    """run / run_pair enqueue through the network's bound chains, as the frame path does:
    no Launch.enqueue while nothing traces, the same results, and the bound lists are the
    network's own (a second pair adds none)."""
    from giga_tof_cl import ops

    x0, x1 = frames(2, 17, 30, seed=4)
    with Engine(models[arch][1], device=rt) as engine:
        prev = engine.denoise_pair(x0)
        temporal = {"ref_out": prev} if arch == "giga-tof-st" else {}
        want = engine.denoise_pair(x1, x0, **temporal)
        bound = len(engine._net._bound._calls)

        def unbound(*a, **kw):
            raise AssertionError("a launch enqueued unbound")
        monkeypatch.setattr(ops.Launch, "enqueue", unbound)
        for _ in range(2):
            assert np.array_equal(engine.denoise_pair(x1, x0, **temporal), want)
        assert len(engine._net._bound._calls) == bound


def test_first_frame_is_its_own_reference(rt, models):
    model, path = models["giga-tof"]
    x, y = frames(2, 24, 40, seed=3)
    with Engine(path, device=rt) as engine:
        first = engine.denoise_iq(x)
        assert np.array_equal(first, engine.denoise_pair(x, x))
        engine.denoise_iq(y)
        engine.reset()
        assert np.array_equal(engine.denoise_iq(x), first)      # reset restarts the stream
    with torch.no_grad():
        t = torch.from_numpy(x)[None]
        assert_close(first, model(t, t)[0].numpy())


def test_frequencies_are_independent_streams(rt, models):
    path = models["giga-tof"][1]
    xs = frames(3, 17, 30, seed=4, f=2)
    with Engine(path, device=rt) as engine:
        joint = [engine.denoise_iq(x) for x in xs]
    for k in range(2):
        with Engine(path, device=rt) as single:
            for x, j in zip(xs, joint):
                assert np.array_equal(single.denoise_iq(x[k]), j[k])


def test_size_change_mid_stream_needs_reset(rt, models):
    with Engine(models["giga-tof"][1], device=rt) as engine:
        engine.denoise_iq(frames(1, 16, 16)[0])
        with pytest.raises(InputError, match="reset"):
            engine.denoise_iq(frames(1, 8, 16)[0])
        with pytest.raises(InputError, match="reset"):
            engine.denoise_iq(frames(1, 16, 16, f=2)[0])
        engine.reset()
        assert engine.denoise_iq(frames(1, 8, 16)[0]).shape == (2, 8, 16)


def test_glrun_takes_any_size(rt, models):
    model, path = models["glrun"]
    with Engine(path, device=rt) as engine:
        for h, w in ((16, 16), (9, 13)):
            x = frames(1, h, w)[0]
            with torch.no_grad():
                assert_close(engine.denoise_iq(x), model(torch.from_numpy(x)[None])[0].numpy())


@pytest.mark.parametrize("bad", [
    np.zeros((16, 16), np.float32),            # rank
    np.zeros((3, 16, 16), np.float32),         # not 2 components
    np.zeros((1, 1, 2, 16, 16), np.float32),   # rank 5
    np.zeros((2, 16, 16), np.int32),           # dtype
    np.zeros((2, 0, 16), np.float32),          # empty
])
def test_bad_network_input_is_input_error(rt, models, bad):
    with Engine(models["glrun"][1], device=rt) as engine, pytest.raises(InputError):
        engine.denoise_iq(bad)


def test_non_finite_network_input_is_input_error(rt, models):
    x = frames(1, 8, 8)[0]
    x[0, 3, 3] = np.nan
    with Engine(models["glrun"][1], device=rt) as engine, \
            pytest.raises(InputError, match="non-finite"):
        engine.denoise_iq(x)


@pytest.mark.parametrize("bad_value", [np.nan, np.inf, 1e30])
def test_rejected_frame_leaves_the_stream_as_it_was(rt, models, bad_value):
    """A frame refused for its values (in its last frequency here) changes no stream, and
    the next frame's output is the one it gives without the refused call (one frequency a
    call: tests/test_host_io.py)."""
    good = frames(3, 16, 24, f=2)
    bad = good[1].copy()
    bad[1, 0, 5, 7] = bad_value
    with Engine(models["giga-tof"][1], device=rt) as engine:
        expected = [engine.denoise_iq(x) for x in (good[0], good[2])]
        engine.reset()
        engine.denoise_iq(good[0])
        with pytest.raises(InputError, match="non-finite|range"):
            engine.denoise_iq(bad)
        np.testing.assert_array_equal(engine.denoise_iq(good[2]), expected[1])


def test_denoise_frame_masks_non_finite_pixels(rt, models):
    rng = np.random.default_rng(5)
    freqs = (40e6, 100e6 / 3.3, 100e6 / 1.7)
    iq = (300 * rng.standard_normal((3, 2, 17, 30)) + 500).astype(np.float32)
    iq[1, 0, 4, 5] = np.nan
    iq[2, 1, 10, 20] = np.inf
    with Engine(models["giga-tof"][1], device=rt) as engine:
        out = engine.denoise(Frame(iq, freqs))
    assert set(out) == {"depth", "amplitude", "valid", "confidence", "iq"}
    assert out["iq"].shape == iq.shape
    for name in ("depth", "amplitude", "confidence", "iq"):
        assert np.all(np.isfinite(out[name])), name
    assert not out["valid"][4, 5] and not out["valid"][10, 20]
    assert out["depth"][4, 5] == 0 and out["confidence"][10, 20] == 0
    assert out["valid"].sum() > 0.5 * out["valid"].size


@pytest.mark.parametrize("unwrap", depth.UNWRAP_METHODS)
def test_device_depth_stage_equals_host_path(rt, models, unwrap):
    """Engine.denoise (one chain on the device) and denoise_frame (numpy after the same
    network) agree on depth, confidence, validity and amplitude, in both unwrap modes."""
    rng = np.random.default_rng(6)
    freqs = tof.PRESETS["dvtof"].frequencies_hz
    x = np.arange(30)[None, :] * np.ones((17, 1))
    true_depth = 1.0 + 0.1 * x + np.where(x > 15, 2.0, 0.0)
    iq = tof.depth_amplitude_to_frame_iq(true_depth, 600.0, freqs)
    iq = (iq + 60 * rng.standard_normal(iq.shape)).astype(np.float32)
    iq[:, :, 3, 4] = 0.0                    # no signal: masked before the network
    with Engine(models["giga-tof"][1], device=rt, unwrap=unwrap) as engine:
        frames = [Frame(iq, freqs), Frame(iq[:, :, ::-1].copy(), freqs)]
        got = [engine.denoise(fr) for fr in frames]
        engine.reset()
        want = [denoise_frame(engine.denoise_iq, fr, engine.input_space, engine.depth_settings,
                              engine.calibration) for fr in frames]
    for g, h in zip(got, want):
        sure = np.abs(h["confidence"] - engine.depth_settings.threshold(engine.calibration)) > 1e-4
        np.testing.assert_array_equal(g["valid"][sure], h["valid"][sure])
        both = g["valid"] & h["valid"]
        np.testing.assert_allclose(g["depth"][both], h["depth"][both], atol=1e-4)
        np.testing.assert_allclose(g["confidence"], h["confidence"], atol=1e-4)
        np.testing.assert_allclose(g["amplitude"], h["amplitude"], rtol=1e-4, atol=1e-3)
    assert not got[0]["valid"][3, 4] and got[0]["confidence"][3, 4] == 0


def test_new_depth_settings_rebuild_the_depth_stage(rt, models):
    import dataclasses

    freqs = tof.PRESETS["dvtof"].frequencies_hz
    iq = tof.depth_amplitude_to_frame_iq(np.full((8, 16), 3.0), 500.0, freqs)
    with Engine(models["glrun"][1], device=rt) as engine:
        assert engine.denoise(Frame(iq, freqs))["valid"].mean() > 0.9
        engine.depth_settings = dataclasses.replace(engine.depth_settings, min_confidence=1.0)
        out = engine.denoise(Frame(iq, freqs))
    np.testing.assert_array_equal(out["valid"], out["confidence"] >= 1.0)


def test_denoise_takes_a_frame_and_depth_options_are_checked(rt, models):
    with Engine(models["glrun"][1], device=rt) as engine, pytest.raises(InputError, match="Frame"):
        engine.denoise(np.zeros((3, 2, 8, 8), np.float32))
    with pytest.raises(InputError, match="unwrapping method"):
        Engine(models["glrun"][1], device=rt, unwrap="nearest")
    with pytest.raises(InputError, match="min_confidence"):
        Engine(models["glrun"][1], device=rt, min_confidence=-0.1)


def test_model_for_other_architecture_or_missing_tensor(rt, models, tmp_path):
    from safetensors.numpy import save_file
    tensors = to_tensors(random_model("glrun"))
    meta = default_metadata("giga-tof")               # claims giga-tof, lacks its tensors
    path = tmp_path / "bad.safetensors"
    save_file(tensors, str(path), metadata={METADATA_KEY: json.dumps(meta)})
    with pytest.raises(ModelFileError, match="ref_graph.0.weight"):
        Engine(path, device=rt)
    del tensors["mu.1.bias"]
    save_file(tensors, str(path), metadata={METADATA_KEY: json.dumps(default_metadata("glrun"))})
    with pytest.raises(ModelFileError, match="mu.1.bias"):
        Engine(path, device=rt)
    with pytest.raises(ModelFileError):
        Engine(tmp_path / "no-such-model", device=rt)


def test_too_little_memory_is_device_error_and_frees(rt, models, monkeypatch):
    before = (rt.live_buffers, rt.allocated_bytes)
    engine = Engine(models["giga-tof"][1], device=rt)
    real_alloc, calls = rt.alloc, []

    def alloc(nbytes, zero=False):
        calls.append(nbytes)
        if len(calls) > 20:
            raise DeviceError("not enough device memory (simulated)")
        return real_alloc(nbytes, zero)

    monkeypatch.setattr(rt, "alloc", alloc)
    with pytest.raises(DeviceError, match="memory"):
        engine.denoise_iq(frames(1, 24, 40)[0])
    monkeypatch.undo()
    assert (rt.live_buffers, rt.allocated_bytes) == before
    engine.close()


@pytest.mark.parametrize("arch", ARCHS)
def test_no_buffer_leak_across_frames(rt, models, arch):
    before = (rt.live_buffers, rt.allocated_bytes)
    engine = Engine(models[arch][1], device=rt)
    xs = frames(2, 16, 24, f=2)
    engine.denoise_iq(xs[0])
    steady = (rt.live_buffers, rt.allocated_bytes)
    for i in range(12):
        engine.denoise_iq(xs[i % 2])
        assert (rt.live_buffers, rt.allocated_bytes) == steady
    engine.reset()
    engine.denoise_iq(xs[0])
    assert (rt.live_buffers, rt.allocated_bytes) == steady
    engine.close()
    # what is left is giga_ops' per-runtime scratch (shared by every network of a size,
    # kept by design); a second engine's lifetime must leave exactly the same
    after_first = (rt.live_buffers, rt.allocated_bytes)
    assert after_first[1] - before[1] < 0.05 * (steady[1] - before[1])
    with Engine(models[arch][1], device=rt) as again:
        again.denoise_iq(xs[0])
    assert (rt.live_buffers, rt.allocated_bytes) == after_first


def imported_release_model(tmp_path, layout, seed=7):
    """A checkpoint in a public layout (random weights, some subnormals), imported."""
    from giga_tof_train.checkpoint_import import LAYOUTS, import_checkpoint
    arch, names = LAYOUTS[layout]
    canonical = to_tensors(random_model(arch, seed))
    state = {}
    for public, ours in names.items():
        value = torch.from_numpy(canonical[ours].copy())
        if ours.startswith("e3.") and ours.endswith("weight"):
            value.view(-1)[::3] = 1e-40            # subnormal: flushed at import
        state[public] = value
    ckpt = tmp_path / f"{layout}.pth"
    torch.save({"model_state_dict": state, "optimizer_state_dict": {}, "epoch": 1,
                "loss": 0.1}, ckpt)
    out = tmp_path / f"{layout}.safetensors"
    import_checkpoint(ckpt, out)
    return out


@pytest.mark.parametrize("layout", ["glrun-public", "giga-tof-release"])
def test_imported_checkpoints_match_torch(rt, tmp_path, layout):
    from giga_tof_train.torch_engine import TorchEngine
    path = imported_release_model(tmp_path, layout)
    xs = frames(3, 17, 30, seed=8)
    with Engine(path, device=rt) as engine, TorchEngine(path) as reference:
        for x in xs:
            assert_close(engine.denoise_iq(x), reference.denoise_iq(x))


@pytest.mark.slow
@pytest.mark.parametrize("layout", ["glrun-public", "giga-tof-release"])
@pytest.mark.parametrize("h,w", [(240, 320), (424, 512)])
def test_imported_checkpoints_match_torch_large(rt, tmp_path, layout, h, w):
    from giga_tof_train.torch_engine import TorchEngine
    path = imported_release_model(tmp_path, layout)
    xs = frames(3, h, w, seed=9)
    with Engine(path, device=rt) as engine, TorchEngine(path) as reference:
        for x in xs:
            assert_close(engine.denoise_iq(x), reference.denoise_iq(x))


@pytest.mark.slow
@pytest.mark.parametrize("arch", ARCHS)
@pytest.mark.parametrize("h,w", [(240, 320), (424, 512)])
def test_engine_matches_torch_large(rt, models, arch, h, w):
    model, path = models[arch]
    xs = frames(3 if arch != "glrun" else 1, h, w, seed=6)
    with Engine(path, device=rt) as engine:
        got = [engine.denoise_iq(x) for x in xs]
    for g, want in zip(got, torch_stream(model, arch, xs)):
        assert_close(g, want)
