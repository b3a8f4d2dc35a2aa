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
    temporal_flow,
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


def test_temporal_flow_is_the_expected_window_offset_times_8():
    window = 7
    a = torch.zeros(1, window * window, 2, 3)
    a[:, 7 * (1 + 3) + (2 + 3)] = 0.75              # (dy, dx) = (1, 2)
    a[:, 7 * (-3 + 3) + (0 + 3)] = 0.25             # (dy, dx) = (-3, 0)
    flow = temporal_flow(a, window)
    assert torch.allclose(flow[:, 0], torch.full((1, 2, 3), 8 * 0.75 * 2))
    assert torch.allclose(flow[:, 1], torch.full((1, 2, 3), 8 * (0.75 * 1 - 0.25 * 3)))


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


def test_gradients_reach_q_and_k_through_the_warp():
    """The warped output depends on q and k only through the attention's motion."""
    model = make()
    x, ref, prev = stream(4, 3, 24, 32)
    aux = model.forward_aux(x, ref, prev)
    weight = torch.randn_like(aux["warped"])
    gq, gk = torch.autograd.grad((aux["warped"] * weight).sum(),
                                 [model.attn.q.weight, model.attn.k.weight])
    assert gq.abs().sum() > 0 and gk.abs().sum() > 0
    assert torch.isfinite(gq).all() and torch.isfinite(gk).all()
    # and the output's gradient reaches the temporal tensors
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


def test_motion_term_is_zero_for_the_right_motion_and_reaches_q_k():
    from giga_tof_train.losses import warp_loss
    from giga_tof_train.trainer import LossModel

    gt = torch.randn(2, 2, 16, 16) * 0.1
    mask = torch.ones(2, 1, 16, 16)
    assert torch.equal(warp_loss(gt, gt, mask), torch.zeros(2))
    assert torch.allclose(warp_loss(gt + 0.01, gt, mask), torch.full((2,), 0.01))
    model = make()
    model.train()
    x, ref, target = stream(8, 3, 16, 16, b=2)
    loss = LossModel(model, "release")(x, ref, target, mask).mean()
    gq, = torch.autograd.grad(loss, [model.attn.q.weight])
    assert gq.abs().sum() > 0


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


def test_flow_loss_is_the_clipped_end_point_error_in_nodes_over_weighted_pixels():
    from giga_tof_train.losses import FLOW_CLIP_PX, FLOW_EPS_PX, flow_loss

    motion = torch.zeros(2, 3, 8, 8)
    motion[:, 0], motion[:, 1] = 3.0, -4.0              # gt flow (3, -4): 5 px
    motion[:, 2, :, :4] = 1                              # half of the pixels weighted
    flow = motion[:, :2].clone()
    assert torch.allclose(flow_loss(flow, motion), torch.full((2,), FLOW_EPS_PX / 8))
    assert torch.allclose(flow_loss(torch.zeros_like(flow), motion), torch.full((2,), 5 / 8),
                          atol=1e-5)
    far = flow.clone()
    far[1, 0] += 100                                     # sample 1 off by 100 px: clipped
    assert torch.allclose(flow_loss(far, motion)[1], torch.tensor(FLOW_CLIP_PX / 8))
    off_weight = flow.clone()
    off_weight[:, :, :, 4:] += 7                         # errors only where the weight is 0
    assert torch.allclose(flow_loss(off_weight, motion), flow_loss(flow, motion))


def test_flow_supervision_reaches_q_k_and_the_trainer_logs_the_motion_error(tmp_path):
    from giga_tof_train.trainer import LossModel, TrainConfig, Trainer
    from test_trainer import tiny_sequences

    model = make()
    model.train()
    x, ref, target = stream(8, 3, 16, 16, b=2)
    mask = torch.ones(2, 1, 16, 16)
    motion = torch.cat([torch.full((2, 2, 16, 16), 5.0), mask], 1)
    with_flow = LossModel(model, "release", flow_weight=1.0).losses(x, ref, target, mask,
                                                                     motion=motion)
    without = LossModel(model, "release").losses(x, ref, target, mask)
    assert (with_flow[0] > without[0]).all()             # the model's motion is not (5, 5)
    gq, gk = torch.autograd.grad((with_flow[0] - without[0]).sum(),
                                 [model.attn.q.weight, model.attn.k.weight])
    assert gq.abs().sum() > 0 and gk.abs().sum() > 0

    seqs = tiny_sequences(frames=5)
    for s in seqs:                   # a uniform 2 px motion to the right, frame 0 unweighted
        s.motion = np.zeros((5, 3) + s.mask.shape[1:], np.float32)
        s.motion[:, 0] = 2.0
        s.motion[1:, 2] = s.mask[1:]
    cfg = TrainConfig(arch="giga-tof-st", loss="release", epochs=1, steps_per_epoch=2, crop=16,
                      batch=2, val_frames=1, val_crop=16, val_samples=2, log_every=1,
                      flow_weight=0.1)
    trainer = Trainer(cfg, seqs, tmp_path / "run")
    val = trainer.validate()
    assert val["val_flow_zero_px"] == pytest.approx(2.0, abs=1e-3)
    assert 0 < val["val_flow_px"] < 30
    trainer.fit(progress=False)


def test_flow_supervision_is_refused_where_it_cannot_apply(tmp_path):
    from giga_tof_train.trainer import TrainConfig, Trainer
    from test_trainer import tiny_sequences

    from giga_tof_cl.errors import InputError

    with pytest.raises(InputError, match="--flow-weight supervises giga-tof-st"):
        TrainConfig(arch="giga-tof", flow_weight=0.1).check()
    with pytest.raises(InputError, match="--time-step 1"):
        TrainConfig(arch="giga-tof-st", flow_weight=0.1, time_step=2).check()
    with pytest.raises(InputError, match="finite number"):
        TrainConfig(arch="giga-tof-st", flow_weight=-1.0).check()
    cfg = TrainConfig(arch="giga-tof-st", loss="release", epochs=1, steps_per_epoch=1, crop=16,
                      batch=2, val_frames=1, val_crop=16, val_samples=2, flow_weight=0.1)
    with pytest.raises(InputError, match="ground-truth flow.*sequence seq0 has none"):
        Trainer(cfg, tiny_sequences(), tmp_path / "run")
