"""giga-tof-st's torch reference (MODEL.md §8): layout, restarts, streams, the temporal
term's pieces and gradients, and its pair training step."""
import math

import numpy as np
import pytest
import torch
from giga_tof_train import models
from giga_tof_train.models import (
    build_model,
    from_tensors,
    parameter_count,
    to_tensors,
    warp_reference,
)
from giga_tof_train.torch_engine import TorchEngine
from test_models import make as he_model

from giga_tof_cl.errors import ModelFileError
from giga_tof_cl.modelfile import default_metadata, expected_shapes, save_model

OPEN_GATE = math.log(0.3)


def make(seed=0, log_sigma=OPEN_GATE, temporal_bias=0.0):
    """Random He-scaled weights (tests/test_models.make), with a gate width and temporal
    head bias that leave the temporal term visibly open on unit-range inputs."""
    model = he_model("giga-tof-st", seed)
    with torch.no_grad():
        model.temporal.log_sigma.fill_(log_sigma)
        model.temporal[1].bias.fill_(temporal_bias)
    return model


def giga_twin(model):
    """A giga-tof with the ST model's non-temporal tensors."""
    twin = build_model("giga-tof")
    tensors = {k: v for k, v in to_tensors(model).items() if not k.startswith("temporal.")}
    return from_tensors(twin, tensors).eval()


def stream(seed, n, h, w, b=1):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(b, 2, h, w, generator=g) * 0.5 for _ in range(n)]


def test_layout_and_parameter_count():
    model = build_model("giga-tof-st")
    got = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert got == expected_shapes("giga-tof-st")
    assert got["temporal.0.weight"] == (2, 96, 3, 3) and got["temporal.log_sigma"] == (2,)
    assert parameter_count(model) == parameter_count(build_model("giga-tof")) + 1770 == 302_660


@pytest.mark.parametrize("size", [(16, 24), (21, 30)])
def test_restart_is_giga_tof_exactly(size):
    model = make()
    x, ref = stream(2, 2, *size)
    twin = giga_twin(model)
    with torch.no_grad():
        assert torch.equal(model(x), twin(x))
        assert torch.equal(model(x, ref), twin(x, ref))
        assert torch.equal(model(x), model(x, x))        # its own reference


def test_the_previous_output_moves_the_output_toward_itself():
    """The property giga-tof lacks: the previous frame's values reach the filter. With the
    gate wide open the term is a weighted mean with the warped previous output, so raising
    that output raises the output everywhere; with a narrow gate it still does on average
    (a value far from the iterate loses weight, so not at every pixel)."""
    x, ref = stream(3, 2, 24, 32)
    for log_sigma, everywhere in ((math.log(100.0), True), (OPEN_GATE, False)):
        model = make(log_sigma=log_sigma)
        with torch.no_grad():
            base = model(x, ref)
            diff = model(x, ref, base + 0.05) - model(x, ref, base - 0.05)
        assert diff.mean() > 0.005
        if everywhere:
            assert diff.min() > 0
        assert diff.max() < 0.1 + 1e-6        # a convex weight: at most the 0.1 moved


def test_warp_samples_at_p_plus_flow_with_clamped_coordinates():
    h, w = 5, 7
    v = torch.arange(h * w, dtype=torch.float32).view(1, 1, h, w)   # v(y, x) = 7 y + x
    flow = torch.zeros(1, 2, h, w)
    flow[:, 0], flow[:, 1] = 1.5, -0.25
    r = warp_reference(v, flow)
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    sx = (xs + 1.5).clamp(0, w - 1)
    sy = (ys - 0.25).clamp(0, h - 1)
    assert torch.allclose(r[0, 0], 7 * sy + sx, atol=1e-5)     # bilinear of a linear ramp


def test_gradients_reach_the_temporal_tensors():
    model = make()
    x, ref, prev = stream(4, 3, 24, 32)
    out = model(x, ref, prev).sum()
    grads = torch.autograd.grad(out, [model.temporal.log_sigma, model.temporal[1].bias])
    assert all(g.abs().sum() > 0 for g in grads)


def test_refuses_what_it_cannot_mean():
    model = make()
    x, ref = stream(5, 2, 16, 16)
    with pytest.raises(ValueError, match="reference frame"):
        model(x, None, ref)
    with pytest.raises(ValueError, match="shape"):
        model(x, ref, ref[..., :8])
    with pytest.raises(ValueError, match="takes no previous output"):
        giga_twin(model)(x, ref, ref)
    with pytest.raises(ModelFileError, match="giga-tof-st has no ablation 'no-fusion'"):
        build_model("giga-tof-st", ablation="no-fusion")
    with pytest.raises(ModelFileError, match="giga-tof has no ablation 'no-motion'"):
        build_model("giga-tof", ablation="no-motion")
    with pytest.raises(ModelFileError, match="does not combine"):
        build_model("giga-tof-st", ablation="no-temporal+no-motion")


@pytest.mark.parametrize("size", [(16, 24), (19, 26)])
def test_stream_equals_explicit_pairs_bitwise(tmp_path, size):
    """TorchEngine keeps each frequency's previous input and output; its stream equals the
    pair form fed the previous input and the previous output explicitly, and a reset
    starts over (the first frame has no previous output)."""
    model = make()
    path = save_model(tmp_path / "st.safetensors", to_tensors(model), default_metadata("giga-tof-st"))
    h, w = size
    rng = np.random.default_rng(0)
    seq = [(0.5 * rng.standard_normal((2, 2, h, w))).astype(np.float32) for _ in range(3)]
    with TorchEngine(path) as engine:
        got = [engine.denoise_iq(x) for x in seq]
        engine.reset()
        again = engine.denoise_iq(seq[1])
    with torch.no_grad():
        for f in range(2):
            prev_x = prev_out = None
            for t, x in enumerate(seq):
                xt = torch.from_numpy(x[f])[None]
                want = model(xt, prev_x, prev_out)[0].numpy()
                assert np.array_equal(got[t][f], want), (t, f)
                prev_x, prev_out = xt, torch.from_numpy(want)[None]
            assert np.array_equal(again[f], model(torch.from_numpy(seq[1][f])[None])[0].numpy())
    assert not np.array_equal(got[1], again)


def test_pair_step_uses_the_restart_output_of_the_reference_frame():
    from giga_tof_train.trainer import LossModel

    model = make()
    x, ref, gt = stream(6, 3, 16, 16, b=2)
    mask = torch.ones(2, 1, 16, 16)
    loss_model = LossModel(model, "l1")
    _, l1, out, _aux = loss_model.losses(x, ref, gt, mask)
    with torch.no_grad():
        want = model(x, ref, model(ref))
    assert torch.equal(out, want)
    assert torch.allclose(l1, (want - gt).abs().sum(dim=(1, 2, 3)) / 256)


def test_init_from_giga_tof_keeps_its_tensors_and_sets_the_gate(tmp_path):
    from giga_tof_train.trainer import TEMPORAL_BIAS_INIT, TrainConfig, Trainer
    from test_trainer import tiny_sequences

    torch.manual_seed(0)
    giga = build_model("giga-tof")
    init = save_model(tmp_path / "giga.safetensors", to_tensors(giga), default_metadata("giga-tof"))
    cfg = TrainConfig(arch="giga-tof-st", loss="release", epochs=1, steps_per_epoch=2, crop=16,
                      batch=2, val_frames=1, val_crop=16, val_samples=2, log_every=1,
                      init=str(init))
    trainer = Trainer(cfg, tiny_sequences(), tmp_path / "run")
    got = to_tensors(trainer.model)
    for name, value in to_tensors(giga).items():
        assert np.array_equal(got[name], value), name
    sigma = trainer.init_info["temporal"]["sigma"]
    assert 0 < sigma < 0.1          # the tiny data's noise is 0.03; the restart output's less
    assert np.allclose(got["temporal.log_sigma"], math.log(sigma))
    assert np.allclose(got["temporal.1.bias"], TEMPORAL_BIAS_INIT)
    records = trainer.fit(progress=False)
    assert all(math.isfinite(r["loss"]) for r in records if r["type"] == "train")


def test_module_level_pieces_are_the_models():
    assert models.MODEL_CLASSES["giga-tof-st"] is models.GigaToFST


def test_output_is_the_temporal_glr_of_its_pieces_toward_warped_minus_bias():
    """MODEL.md §8 (4): the GLR pulls its pre-bias state toward the warped previous output
    minus the current bias, so a stream does not add the bias once more every frame."""
    model = make()
    x, ref, prev = stream(7, 3, 16, 24)
    with torch.no_grad():
        aux = model.forward_aux(x, ref, prev)
        sigma = torch.exp(model.temporal.log_sigma)
        want = models.glr_temporal(x, aux["kernel"], aux["mu"], aux["bias"],
                                   aux["warped"] - aux["bias"], aux["tau"], sigma)
        biased = models.glr_temporal(x, aux["kernel"], aux["mu"], aux["bias"],
                                     aux["warped"], aux["tau"], sigma)
    assert torch.equal(aux["out"], want)
    assert not torch.allclose(aux["out"], biased)


def test_temporal_glr_is_the_release_glr_with_a_gated_fidelity_term():
    """MODEL.md §8 (4) against §3: a closed gate (tau = 0) gives glr_release exactly; one
    iteration with an open gate is the formula written out, its weight from x0."""
    g = torch.Generator().manual_seed(3)
    x0, ref, bias = (torch.randn(2, 2, 8, 12, generator=g) for _ in range(3))
    mu, tau = torch.rand(2, 2, 8, 12, generator=g), torch.rand(2, 2, 8, 12, generator=g)
    kernel = torch.randn(2, 2, 9, 8, 12, generator=g).softmax(2)
    sigma = torch.tensor([0.4, 0.7])
    assert torch.equal(models.glr_temporal(x0, kernel, mu, bias, ref, torch.zeros_like(tau),
                                           sigma, 4, 0.2),
                       models.glr_release(x0, kernel, mu, bias, 4, 0.2))
    w = tau * torch.exp(-(x0 - ref) ** 2 / (2 * sigma.view(1, 2, 1, 1) ** 2))
    want = models.apply_stencil((mu * x0 + 0.1 * x0 + w * ref) / (mu + 0.1 + w), kernel) + bias
    torch.testing.assert_close(models.glr_temporal(x0, kernel, mu, bias, ref, tau, sigma, 1),
                               want, rtol=1e-6, atol=1e-6)


def test_temporal_tensors_learn_at_their_multiple_of_the_learning_rate(tmp_path):
    from giga_tof_train.trainer import TEMPORAL_LR_SCALE, TrainConfig, Trainer
    from test_trainer import tiny_sequences

    cfg = TrainConfig(arch="giga-tof-st", loss="release", epochs=1, steps_per_epoch=1, crop=16,
                      batch=2, val_frames=1, val_crop=16, val_samples=2, log_every=1, lr=1e-3)
    trainer = Trainer(cfg, tiny_sequences(), tmp_path / "run")
    trainer.fit(progress=False)
    groups = trainer.optimizer.param_groups
    temporal = {id(p) for n, p in trainer.model.named_parameters() if n.startswith("temporal.")}
    assert [len(g["params"]) for g in groups] == [len(list(trainer.model.parameters())) - 5, 5]
    assert {id(p) for p in groups[1]["params"]} == temporal
    assert groups[0]["lr"] == pytest.approx(1e-3)
    assert groups[1]["lr"] == pytest.approx(1e-3 * TEMPORAL_LR_SCALE)


def test_ablations_switch_the_parts_of_the_temporal_term():
    whole = make()
    tensors = to_tensors(whole)
    x, ref, prev = stream(9, 3, 16, 24)

    def ablated(name):
        return from_tensors(build_model("giga-tof-st", ablation=name), tensors).eval()

    with torch.no_grad():
        out = whole(x, ref, prev)
        assert torch.equal(ablated("no-temporal")(x, ref, prev), whole(x, ref))
        assert torch.equal(ablated("temporal-input")(x, ref, prev), whole(x, ref, ref))
        still = ablated("no-motion").forward_aux(x, ref, prev)
        assert torch.equal(still["warped"], prev)
        assert not torch.allclose(still["out"], out)



def textured(seed, h, w, b=1):
    """Smooth random I/Q texture (B, 2, h, w): blurred noise, so shifts are unambiguous."""
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(b, 2, h, w, generator=g)
    return torch.nn.functional.avg_pool2d(z, 5, stride=1, padding=2) * 0.3


def test_region_motion_finds_a_known_shift_and_zero_for_equal_frames():
    from giga_tof_train.models import region_motion

    h, w = 128, 192
    big = textured(1, h + 40, w + 40)
    ref = big[..., 20:20 + h, 20:20 + w]
    # frame t at p shows frame t-1 at p + (6, -4): the backward flow is (6, -4) everywhere
    cur = big[..., 20 - 4:20 - 4 + h, 20 + 6:20 + 6 + w]
    motion = region_motion(cur, ref)
    assert motion.shape == (1, 2, 2, 3)
    assert torch.allclose(motion[0, 0], torch.full((2, 3), 6.0), atol=0.05)
    assert torch.allclose(motion[0, 1], torch.full((2, 3), -4.0), atol=0.05)
    assert torch.equal(region_motion(ref, ref), torch.zeros(1, 2, 2, 3))
    # an image edge region averages the pixels it has (ceil): 136 wide -> 3 regions
    assert region_motion(cur[..., :136], ref[..., :136]).shape == (1, 2, 2, 3)


def test_upsample_regions_is_bilinear_between_centres_and_clamped_beyond():
    from giga_tof_train.models import upsample_regions

    m = torch.tensor([[[[0.0, 64.0]], [[1.0, 1.0]]]])            # (1, 2, 1, 2): x ramps
    up = upsample_regions(m, (8, 128), cell=64)
    assert up.shape == (1, 2, 8, 128)
    assert torch.equal(up[0, 1], torch.ones(8, 128))
    assert torch.equal(up[0, 0, :, :32], torch.zeros(8, 32))      # left of the first centre
    assert torch.equal(up[0, 0, :, 96:], torch.full((8, 32), 64.0))
    assert torch.allclose(up[0, 0, 0, 32:96], torch.arange(32, 96) + 0.5 - 32)


def test_the_motion_is_the_region_motion_of_the_padded_frames():
    from giga_tof_train.models import region_motion, upsample_regions

    model = make()
    x, ref, prev = stream(3, 3, 64, 72)
    aux = model.forward_aux(x, ref, prev)
    pad = lambda z: models.pad_input(z)[0]
    want = upsample_regions(region_motion(pad(x), pad(ref)), pad(x).shape[-2:])
    assert torch.equal(aux["flow"], want)
    assert torch.equal(aux["warped"], warp_reference(aux["ref_out"], want))


def moving_trainer(path):
    """A giga-tof-st trainer on tiny sequences with a uniform 2 px motion to the right as their
    ground-truth motion (frame 0 unweighted)."""
    from giga_tof_train.trainer import TrainConfig, Trainer
    from test_trainer import tiny_sequences

    seqs = tiny_sequences(frames=5)
    for s in seqs:
        s.motion = np.zeros((5, 3) + s.mask.shape[1:], np.float32)
        s.motion[:, 0] = 2.0
        s.motion[1:, 2] = s.mask[1:]
    cfg = TrainConfig(arch="giga-tof-st", loss="release", epochs=1, steps_per_epoch=1, crop=16,
                      batch=2, val_frames=1, val_crop=16, val_samples=2, log_every=1)
    return Trainer(cfg, seqs, path)


def test_validation_scores_the_motion_against_the_ground_truth(tmp_path):
    val = moving_trainer(tmp_path / "run").validate()
    assert val["val_flow_zero_px"] == pytest.approx(2.0, abs=1e-5)
    assert 0 <= val["val_flow_px"] <= 24


def test_validation_scores_the_motion_once_per_run(tmp_path, monkeypatch):
    """The region motion has no parameters: a later validation (after a training step moved
    the weights) reports the first one's motion figures without scoring the motion again."""
    from giga_tof_train import trainer

    calls = []
    score = trainer.motion_error_px
    monkeypatch.setattr(trainer, "motion_error_px", lambda *a: calls.append(1) or score(*a))
    run = moving_trainer(tmp_path / "run")
    first = run.validate()
    scored = len(calls)
    assert scored > 0
    run.fit(progress=False)
    later = run.validate()
    assert len(calls) == scored
    assert later["val_l1"] != first["val_l1"]           # the weights did move
    for key in ("val_flow_px", "val_flow_zero_px"):
        assert later[key] == first[key]
    logged = [r for r in trainer.read_log(tmp_path / "run" / "log.jsonl") if r["type"] == "val"]
    assert logged and logged[-1]["val_flow_px"] == first["val_flow_px"]
