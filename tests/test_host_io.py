"""A frame's way in and out of the device (Engine.denoise_iq, Network.denoise_frames): the
zero-copy path of CPU devices (ops.HostArray over host memory) gives the frames the copy
path gives, bitwise; a returned result is never touched by a later frame; and the value
check on the device (the input padding's flag) refuses what the host check refuses, and
leaves the stream as it was."""
import numpy as np
import pytest

from giga_tof_cl import ops
from giga_tof_cl.engine import Engine
from giga_tof_cl.errors import InputError
from giga_tof_cl.modelfile import MAX_NETWORK_IQ

ARCHS = ("glrun", "giga-tof", "giga-tof-paper", "giga-tof-st")
# 320x240-like (no padding, the GLR writes the output buffer) and a padded size
SIZES = ((16, 24), (17, 30))


def frames(n, shape, seed=1):
    rng = np.random.default_rng(seed)
    return [(0.5 * rng.standard_normal(shape)).astype(np.float32) for _ in range(n)]


def stream(engine, xs):
    return [engine.denoise_iq(x) for x in xs]


@pytest.fixture
def copy_path(monkeypatch):
    """Networks built while this is active move their frames by queued copies."""
    monkeypatch.setattr(ops, "host_memory_io", lambda rt: False)


def test_cpu_devices_take_the_zero_copy_path(rt):
    """Decided by the device type: a CPU device's buffers are host memory; a simulator
    that claims several types (Oclgrind) keeps its own copy, so it takes the copy path."""
    from giga_tof_cl.runtime import device_kind

    with Engine("glrun-dvtof", device=rt) as engine:
        engine.denoise_iq(frames(1, (2, 16, 24))[0])
        net = engine._net
        cpu = device_kind(rt.device.platform, rt.device) == "CPU"
        assert net.input_host.zero_copy == net.output_host.zero_copy == net.bad.zero_copy == cpu


@pytest.mark.parametrize("arch", ARCHS)
@pytest.mark.parametrize("h,w", SIZES)
def test_zero_copy_frames_equal_the_copy_path(rt, models, monkeypatch, arch, h, w):
    xs = frames(4, (2, h, w), seed=3)
    with Engine(models[arch].path, device=rt) as engine:
        direct = stream(engine, xs)
        direct_zero_copy = engine._net.input_host.zero_copy
    monkeypatch.setattr(ops, "host_memory_io", lambda rt: False)
    with Engine(models[arch].path, device=rt) as engine:
        copied = stream(engine, xs)
        assert not engine._net.input_host.zero_copy
    if not direct_zero_copy:
        pytest.skip("this device takes the copy path anyway")
    for a, b in zip(direct, copied):
        assert np.array_equal(a, b)


@pytest.mark.parametrize("arch", ARCHS)
@pytest.mark.parametrize("path", ["zero-copy", "copy"])
def test_a_returned_frame_is_not_overwritten_by_the_next(rt, models, monkeypatch, arch, path):
    """A caller holding frame t's result sees it unchanged after frames t+1, t+2, and a
    multi-frequency call's frames are each their own."""
    if path == "copy":
        monkeypatch.setattr(ops, "host_memory_io", lambda rt: False)
    xs = frames(3, (2, 16, 24), seed=4)
    with Engine(models[arch].path, device=rt) as engine:
        held = engine.denoise_iq(xs[0])
        kept = held.copy()
        later = [engine.denoise_iq(x) for x in xs[1:]]
        assert np.array_equal(held, kept)
        assert not any(np.shares_memory(held, a) for a in later)
        engine.reset()
        both = engine.denoise_iq(np.stack(xs[:2]))
        kept = both.copy()
        engine.denoise_iq(np.stack(xs[1:]))
        assert np.array_equal(both, kept)
        assert not np.array_equal(both[0], both[1])


@pytest.mark.parametrize("arch", ARCHS)
@pytest.mark.parametrize("h,w", SIZES)
# each fails another part of the test: NaN both comparisons, -Inf v >= -limit, 1e30 v <= limit
@pytest.mark.parametrize("bad_value", [np.nan, -np.inf, 1e30])
def test_a_frame_refused_on_the_device_leaves_the_stream(rt, models, arch, h, w, bad_value):
    """One frame a call: checked by the padding kernel, after the frame ran; the stream is
    put back (giga-tof-st: its previous output too), so the next frame gives what it gives
    without the refused call. The bad
    value sits in the vector path (inside), at the last column (the padded sizes' scalar
    path) and in the second channel."""
    good = frames(3, (2, h, w), seed=5)
    with Engine(models[arch].path, device=rt) as engine:
        expected = stream(engine, (good[0], good[2]))
        for where in ((0, 3, 4), (1, h - 1, w - 1), (1, 0, 0)):
            bad = good[1].copy()
            bad[where] = bad_value
            engine.reset()
            engine.denoise_iq(good[0])
            with pytest.raises(InputError, match="non-finite|range"):
                engine.denoise_iq(bad)
            assert np.array_equal(engine.denoise_iq(good[2]), expected[1]), where
            if arch != "glrun":     # a refused first frame leaves the stream unstarted
                engine.reset()
                with pytest.raises(InputError):
                    engine.denoise_iq(bad)
                assert np.array_equal(engine.denoise_iq(good[0]), expected[0])


def test_the_device_check_takes_what_the_host_check_takes(rt, models):
    """The limit itself passes, the next float32 above it is refused, as on the host."""
    limit = np.float32(MAX_NETWORK_IQ)
    x = frames(1, (2, 16, 24), seed=6)[0]
    with Engine(models["giga-tof"].path, device=rt) as engine:
        for value in (limit, -limit):
            x[0, 5, 5] = value
            engine.denoise_iq(x)
        x[0, 5, 5] = np.nextafter(limit, np.float32(np.inf))
        with pytest.raises(InputError, match="range"):
            engine.denoise_iq(x)
