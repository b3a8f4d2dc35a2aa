"""giga-tof-st's kernels and network (docs/MODEL.md §8): validate's temporal rows (torch
references) at small and full sizes, the same engine forms against numpy references written
from the equations, and the network end to end against the torch model over a stream:
streaming equals the explicit pair form bitwise, and a stream's first frame is giga-tof's."""
import itertools

import numpy as np
import pytest
import torch
from giga_tof_train import validate as validation
from giga_tof_train.models import to_tensors
from test_giga_ops import softmax

from giga_tof_cl import giga_ops, ops
from giga_tof_cl.engine import Engine
from giga_tof_cl.errors import InputError
from giga_tof_cl.modelfile import default_metadata, save_model

TEMPORAL_CHECKS = [c for c in validation.KERNEL_CHECKS
                   if "temporal" in c.name or c.name.startswith("region_costs")]


def assert_close(got, ref, tolerance=validation.KERNEL_TOLERANCE, scale=None):
    row = validation.compare("temporal op", np.shape(ref), got, ref, tolerance, scale=scale)
    assert row.passed, row


def test_the_table_has_the_temporal_rows():
    names = {c.name for c in TEMPORAL_CHECKS}
    assert {"temporal_inputs", "temporal_inputs (rows)",
            "region_costs + region_softmax (after motion_pool)",
            "glr_iteration x5 + bias (temporal)", "glr_fused (5 iterations + bias) (temporal)"} <= names


@pytest.mark.parametrize("size", [validation.Size(1, 1), validation.Size(17, 30),
                                  validation.Size(240, 320)], ids=lambda s: f"{s.w}x{s.h}")
@pytest.mark.parametrize("check", TEMPORAL_CHECKS, ids=lambda c: f"{c.name} {c.parts}")
def test_kernel_matches_reference(rt, check, size):
    rows = check.at(rt, size)
    assert rows and all(r.passed for r in rows), rows


# -- numpy references ---------------------------------------------------------------------

def ref_warp(v, flow):
    """docs/MODEL.md §8: v (C, H, W) bilinear at p + flow(p), coordinates clamped (float64)."""
    _, h, w = v.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    x = np.clip(xs + flow[0], 0, w - 1)
    y = np.clip(ys + flow[1], 0, h - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    lx, ly = x - x0, y - y0
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    v = v.astype(np.float64)
    return ((1 - ly) * ((1 - lx) * v[:, y0, x0] + lx * v[:, y0, x1])
            + ly * ((1 - lx) * v[:, y1, x0] + lx * v[:, y1, x1]))


def ref_temporal_glr(x0, mu, kernel, bias, r, tau, log_sigma, iterations=5, anchor=0.1):
    """docs/MODEL.md §8 GLR in float64: per iteration the temporal weight from the x entering
    it, the fidelity step, the 3x3 stencil (zero outside); + bias."""
    x0, mu, kernel, r, tau = (a.astype(np.float64) for a in (x0, mu, kernel, r, tau))
    two_s2 = 2 * np.exp(log_sigma.astype(np.float64))[:, None, None] ** 2
    _, h, w = x0.shape
    x = x0
    for _ in range(iterations):
        wt = tau * np.exp(-(x - r) ** 2 / two_s2)
        f = np.pad((mu * x + anchor * x0 + wt * r) / (mu + anchor + wt), ((0, 0), (1, 1), (1, 1)))
        x = sum(kernel[:, 3 * (dy + 1) + dx + 1] * f[:, 1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
                for dy, dx in itertools.product((-1, 0, 1), repeat=2))
    return x + bias


def ref_upsample_regions(motion, h, w, cell=64):
    """docs/MODEL.md §8 (2): region motion (2, rh, rw) bilinear between region centres,
    coordinates clamped to the centres (float64) -> (2, h, w)."""
    _, rh, rw = motion.shape

    def axis(n, cells):
        u = np.clip((np.arange(n) + 0.5) / cell - 0.5, 0, cells - 1)
        i0 = np.floor(u).astype(int)
        return i0, np.minimum(i0 + 1, cells - 1), u - i0
    y0, y1, ly = axis(h, rh)
    x0, x1, lx = axis(w, rw)
    m = motion.astype(np.float64)
    top = m[:, y0] * (1 - ly)[:, None] + m[:, y1] * ly[:, None]
    return top[:, :, x0] * (1 - lx) + top[:, :, x1] * lx


def temporal_inputs(rt, v, conf, motion, G, bias=None):
    """(the warped v, tau): temporal_inputs' target plus the bias it subtracted."""
    bias = np.zeros_like(v) if bias is None else bias
    target, tau = validation.temporal_inputs(rt, v, conf, motion, G, bias)
    return target + bias, tau


@pytest.mark.opencl_portable
@pytest.mark.parametrize("h, w", [(8, 8), (16, 24), (40, 56), (136, 200)])
def test_warp_and_weight_match_numpy(rt, h, w):
    rng = np.random.default_rng(h * 100 + w)
    v = rng.standard_normal((2, h, w)).astype(np.float32)
    # motions reaching well past every border, and some exactly integer
    regions = giga_ops.region_grid(h, w)
    motion = np.round(rng.standard_normal((2, *regions)) * 12, 1).astype(np.float32)
    conf = rng.random((1, h, w)).astype(np.float32)
    G = rng.standard_normal((24, h, w)).astype(np.float32)
    bias = rng.standard_normal((2, h, w)).astype(np.float32)
    target, tau = validation.temporal_inputs(rt, v, conf, motion, G, bias)
    flow = ref_upsample_regions(motion, h, w)
    assert_close(target, ref_warp(v, flow) - bias)
    assert_close(tau, conf[0] / (1 + np.exp(-G[22:24].astype(np.float64))))


@pytest.mark.opencl_portable
def test_integer_flow_is_a_shift_with_border_replication(rt):
    rng = np.random.default_rng(1)
    h, w = 16, 24
    v = rng.standard_normal((2, h, w)).astype(np.float32)
    motion = np.array([3.0, -2.0], np.float32).reshape(2, 1, 1)   # sample at (x + 3, y - 2)
    r, _ = temporal_inputs(rt, v, np.ones((1, h, w), np.float32), motion,
                           np.zeros((24, h, w), np.float32))
    ys = np.clip(np.arange(h) - 2, 0, h - 1)
    xs = np.clip(np.arange(w) + 3, 0, w - 1)
    np.testing.assert_array_equal(r, v[:, ys][:, :, xs])


def random_glr_inputs(rng, h, w):
    x0 = rng.standard_normal((2, h, w)).astype(np.float32)
    mu = (1 / (1 + np.exp(-2 * rng.standard_normal((2, h, w))))).astype(np.float32)
    kernel = softmax(2 * rng.standard_normal((2, 9, h, w)), axis=1).astype(np.float32)
    bias = rng.standard_normal((2, h, w)).astype(np.float32)
    r = (x0 + 0.3 * rng.standard_normal((2, h, w))).astype(np.float32)
    tau = rng.random((2, h, w)).astype(np.float32) * 3
    return x0, mu, kernel, bias, r, tau


@pytest.mark.opencl_portable
@pytest.mark.parametrize("fused", [False, True], ids=["per iteration", "fused"])
@pytest.mark.parametrize("h, w", [(8, 8), (24, 40), (40, 16)])
def test_temporal_glr_matches_numpy(rt, fused, h, w):
    rng = np.random.default_rng(h + w + fused)
    inputs = random_glr_inputs(rng, h, w)
    log_sigma = np.array([-1.0, -0.4], np.float32)
    got = validation.glr_release(rt, *inputs[:4], fused=fused, temporal=(*inputs[4:], log_sigma),
                                 band=8)
    assert_close(got, ref_temporal_glr(*inputs, log_sigma))
    # the temporal term matters here: without it the output differs
    plain = validation.glr_release(rt, *inputs[:4], fused=fused, band=8)
    assert np.abs(got - plain).max() > 1e-2


def test_temporal_glr_paths_agree_and_zero_weight_is_the_plain_glr(rt):
    rng = np.random.default_rng(5)
    x0, mu, kernel, bias, r, tau = random_glr_inputs(rng, 40, 24)
    log_sigma = np.array([-0.5, -0.5], np.float32)
    fused, per_iteration = (validation.glr_release(rt, x0, mu, kernel, bias, fused=f,
                                                   temporal=(r, tau, log_sigma))
                            for f in (True, False))
    assert_close(fused, per_iteration, tolerance=1e-6)
    zero = validation.glr_release(rt, x0, mu, kernel, bias, fused=True,
                                  temporal=(r, np.zeros_like(tau), log_sigma))
    assert_close(zero, validation.glr_release(rt, x0, mu, kernel, bias, fused=True),
                 tolerance=1e-6)


# -- the network ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def st_model(tmp_path_factory):
    """giga-tof-st with random weights whose temporal term is strong (tg bias +2, s = 0.6),
    and its model file."""
    model = validation.random_model("giga-tof-st", seed=3)
    with torch.no_grad():
        model.temporal[1].bias.fill_(2.0)
        model.temporal.log_sigma.fill_(-0.5)
    path = tmp_path_factory.mktemp("st") / "st.safetensors"
    return model, save_model(path, to_tensors(model), default_metadata("giga-tof-st"))


def moving_frames(n, h, w, seed=4):
    """n frames of validate's moving scene (2 px a frame, fresh noise each frame)."""
    rng = np.random.default_rng(seed)
    return [validation.moving_scene(rng, h, w, t) for t in range(n)]


def torch_stream(model, xs):
    outs, prev, prev_out = [], None, None
    with torch.no_grad():
        for x in xs:
            y = model(torch.from_numpy(x)[None], prev, prev_out)
            outs.append(y[0].numpy())
            prev, prev_out = torch.from_numpy(x)[None], y
    return outs


@pytest.mark.parametrize("h, w", [(24, 40), (17, 30)])
def test_network_matches_torch_over_a_stream(rt, st_model, h, w):
    model, path = st_model
    xs = moving_frames(4, h, w)
    with Engine(path, device=rt) as engine:
        got = [engine.denoise_iq(x) for x in xs]
    want = torch_stream(model, xs)
    for g, ref in zip(got, want):
        assert_close(g, ref, validation.END_TO_END_TOLERANCE)
    # the previous output really enters: against the frame pair alone the output moves
    with torch.no_grad():
        pair_only = model(torch.from_numpy(xs[2])[None], torch.from_numpy(xs[1])[None])[0]
    assert np.abs(want[2] - pair_only.numpy()).max() > 1e-2


def test_per_iteration_glr_path_matches_torch(rt, st_model, monkeypatch):
    """The GPU form of the GLR (one launch per iteration, ops.glr_fused_pays False) with the
    temporal term, end to end."""
    monkeypatch.setattr(ops, "glr_fused_pays", lambda rt: False)
    model, path = st_model
    xs = moving_frames(3, 24, 40, seed=9)
    with Engine(path, device=rt) as engine:
        got = [engine.denoise_iq(x) for x in xs]
    for g, ref in zip(got, torch_stream(model, xs)):
        assert_close(g, ref, validation.END_TO_END_TOLERANCE)


def test_streaming_equals_the_explicit_pair_form_bitwise(rt, st_model):
    xs = moving_frames(4, 17, 30, seed=5)
    with Engine(st_model[1], device=rt) as engine:
        streamed = [engine.denoise_iq(x) for x in xs]
        paired = [engine.denoise_pair(xs[0])] + [
            engine.denoise_pair(x, prev, prev_out)
            for prev, x, prev_out in zip(xs, xs[1:], streamed)]
        for s, p in zip(streamed, paired):
            assert np.array_equal(s, p)
        # without the previous output the pair is a restart's temporal-free step
        assert not np.array_equal(streamed[1], engine.denoise_pair(xs[1], xs[0]))
        # and streaming after a reset starts over
        engine.reset()
        assert np.array_equal(engine.denoise_iq(xs[0]), streamed[0])


def test_a_pair_takes_its_reference_frame_motion_whatever_ran_before(rt, st_model):
    """The pair form's reference frame hands over its own H/2 mean too, not what the
    previous call left: pairs out of order, on a fresh engine, equal the stream bitwise."""
    xs = moving_frames(4, 17, 30, seed=8)
    with Engine(st_model[1], device=rt) as engine:
        streamed = [engine.denoise_iq(x) for x in xs]
    with Engine(st_model[1], device=rt) as engine:
        for i in (3, 1, 2):
            assert np.array_equal(engine.denoise_pair(xs[i], xs[i - 1], streamed[i - 1]),
                                  streamed[i]), i


def test_frequencies_keep_their_own_previous_output(rt, st_model):
    frames = [np.stack(pair) for pair in zip(moving_frames(3, 16, 24, seed=6),
                                              moving_frames(3, 16, 24, seed=7))]
    with Engine(st_model[1], device=rt) as engine:
        joint = [engine.denoise_iq(x) for x in frames]
    for k in range(2):
        with Engine(st_model[1], device=rt) as single:
            for x, j in zip(frames, joint):
                assert np.array_equal(single.denoise_iq(x[k]), j[k])


def test_first_frame_is_giga_tof(rt, st_model, tmp_path):
    """After a reset there is no temporal term: the frame is giga-tof's output of the same
    weights, bitwise (the same kernels on the same values)."""
    tensors = {n: a for n, a in to_tensors(st_model[0]).items() if not n.startswith("temporal")}
    giga = save_model(tmp_path / "giga.safetensors", tensors, default_metadata("giga-tof"))
    x = moving_frames(1, 17, 30, seed=8)[0]
    with Engine(st_model[1], device=rt) as st, Engine(giga, device=rt) as plain:
        assert np.array_equal(st.denoise_iq(x), plain.denoise_iq(x))


def test_previous_output_is_checked(rt, st_model, models):
    x = moving_frames(1, 16, 24)[0]
    with Engine(st_model[1], device=rt) as engine:
        with pytest.raises(InputError, match="previous output shape"):
            engine.denoise_pair(x, x, x[:, :8])
        with pytest.raises(InputError, match="non-finite"):
            engine.denoise_pair(x, x, np.full_like(x, np.nan))
        with pytest.raises(InputError, match="needs its reference frame"):
            engine.denoise_pair(x, None, x)
    with Engine(models["giga-tof"].path, device=rt) as engine, \
            pytest.raises(InputError, match="giga-tof-st only"):
        engine.denoise_pair(x, x, x)



def test_no_buffer_leak_across_frames_and_pairs(rt, st_model):
    xs = moving_frames(3, 16, 24, seed=10)
    before = (rt.live_buffers, rt.allocated_bytes)
    engine = Engine(st_model[1], device=rt)
    out = engine.denoise_iq(xs[0])
    engine.denoise_pair(xs[1], xs[0], out)
    steady = (rt.live_buffers, rt.allocated_bytes)
    for i in range(6):
        out = engine.denoise_iq(xs[i % 3])
        engine.denoise_pair(xs[(i + 1) % 3], xs[i % 3], out)
        assert (rt.live_buffers, rt.allocated_bytes) == steady
    engine.reset()
    engine.denoise_iq(xs[0])
    assert (rt.live_buffers, rt.allocated_bytes) == steady
    engine.close()
    assert rt.allocated_bytes - before[1] < 0.05 * (steady[1] - before[1])
