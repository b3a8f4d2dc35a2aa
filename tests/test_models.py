"""Reference networks (MODEL.md §2-5): layout, padding, streams, pieces, gradients."""
import giga_tof_train
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from giga_tof_train import models
from giga_tof_train.graph import TAP_OFFSETS, dense_mapped_graph, window_offsets
from giga_tof_train.models import build_model, parameter_count, to_tensors

from giga_tof_cl.errors import ModelFileError
from giga_tof_cl.modelfile import expected_shapes, save_model
from giga_tof_cl.padding import pad_to_multiple_of_8

ARCHS = ["glrun", "giga-tof", "giga-tof-paper"]


def run(model, x, ref=None):
    return model(x) if model.architecture == "glrun" else model(x, ref)


def make(arch, seed=0, dtype=torch.float32, **kw):
    """Random weights with He-scaled variance, so every branch visibly moves the output
    (torch's default init makes the reference frame's effect ~1e-8)."""
    torch.manual_seed(seed)
    model = build_model(arch, **kw)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if p.dim() > 1:
                p.normal_(0, (2.0 / p[0].numel()) ** 0.5)
            else:
                p.normal_(0, 0.1)
    return model.to(dtype).eval()


def frames(b, h, w, seed=1, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(b, 2, h, w, generator=g, dtype=dtype) * 0.5 for _ in range(2)]


def test_parameter_counts():
    counts = {arch: parameter_count(build_model(arch)) for arch in ARCHS}
    assert counts == {"glrun": 279_200, "giga-tof": 300_890, "giga-tof-paper": 299_124}


@pytest.mark.parametrize("arch", ARCHS)
def test_state_dict_names_are_canonical(arch):
    state = build_model(arch).state_dict()
    assert {k: tuple(v.shape) for k, v in state.items()} == expected_shapes(arch)


@pytest.mark.parametrize("arch", ARCHS)
def test_batch_frames_are_independent(arch):
    model = make(arch)
    x, ref = frames(2, 16, 24)
    with torch.no_grad():
        both = run(model, x, ref)
        one = run(model, x[1:], ref[1:])
    assert both.shape == (2, 2, 16, 24)
    torch.testing.assert_close(both[1:], one, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("arch", ["giga-tof", "giga-tof-paper"])
def test_first_frame_is_its_own_reference(arch):
    model = make(arch)
    x, ref = frames(1, 16, 16)
    with torch.no_grad():
        first = model(x)
        torch.testing.assert_close(first, model(x, x), rtol=0, atol=0)
        assert (model(x, ref) - first).abs().max() > 1e-6  # the reference matters


@pytest.mark.parametrize("arch", ARCHS)
def test_odd_size_pads_by_edge_replication_and_crops(arch):
    model = make(arch)
    x, ref = frames(1, 21, 13)
    padded = [torch.from_numpy(pad_to_multiple_of_8(t.numpy())) for t in (x, ref)]
    assert padded[0].shape[-2:] == (24, 16)
    with torch.no_grad():
        out = run(model, x, ref)
        full = run(model, *padded)
    assert out.shape == x.shape
    torch.testing.assert_close(out, full[..., :21, :13], rtol=0, atol=0)


@pytest.mark.parametrize("arch", ["giga-tof", "giga-tof-paper"])
def test_model_with_dense_oracle_graph_matches(arch, monkeypatch):
    """The whole network computes the same with the literal N x N mapped graph."""
    model = make(arch, dtype=torch.float64)
    x, ref = frames(1, 24, 16, dtype=torch.float64)
    with torch.no_grad():
        sparse = model(x, ref)
        monkeypatch.setattr(models, "sparse_mapped_graph", dense_mapped_graph)
        dense = model(x, ref)
    torch.testing.assert_close(sparse, dense, rtol=1e-10, atol=1e-12)


def test_apply_stencil_zero_outside():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1, 1, 4, 5, generator=g, dtype=torch.float64)
    k = torch.randn(1, 1, 9, 4, 5, generator=g, dtype=torch.float64)
    out = models.apply_stencil(x, k)
    naive = torch.zeros_like(x)
    for y in range(4):
        for xx in range(5):
            for d, (dy, dx) in enumerate(TAP_OFFSETS):
                if 0 <= y + dy < 4 and 0 <= xx + dx < 5:
                    naive[0, 0, y, xx] += k[0, 0, d, y, xx] * x[0, 0, y + dy, xx + dx]
    torch.testing.assert_close(out, naive)


def test_attention_logits_zero_key_outside():
    g = torch.Generator().manual_seed(0)
    q = torch.randn(1, 4, 3, 4, generator=g, dtype=torch.float64)
    k = torch.randn(1, 4, 3, 4, generator=g, dtype=torch.float64)
    logits = models.attention_logits(q, k, 7)
    for y in range(3):
        for x in range(4):
            for j, (dy, dx) in enumerate(window_offsets(7)):
                inside = 0 <= y + dy < 3 and 0 <= x + dx < 4
                want = (q[0, :, y, x] @ k[0, :, y + dy, x + dx]) / 2 if inside else 0.0
                assert float(logits[0, j, y, x]) == pytest.approx(float(want), abs=1e-12)


def test_up8_is_three_align_corners_steps():
    x = torch.randn(1, 1, 3, 2, dtype=torch.float64)
    out = models.up8(x)
    assert out.shape[-2:] == (24, 16)
    torch.testing.assert_close(out[..., 0, 0], x[..., 0, 0])      # align_corners keeps corners
    torch.testing.assert_close(out[..., -1, -1], x[..., -1, -1])
    one_step = F.interpolate(x, scale_factor=8, mode="bilinear", align_corners=True)
    assert (out - one_step).abs().max() > 1e-6


def test_fuse_release_normalises_and_paper_does_not():
    g = torch.Generator().manual_seed(0)
    taps = torch.randn(1, 2, 9, 4, 4, generator=g, dtype=torch.float64)
    conf = torch.rand(1, 1, 4, 4, generator=g, dtype=torch.float64)
    mapped = torch.rand(1, 2, 9, 4, 4, generator=g, dtype=torch.float64)
    k = models.fuse_release(taps, conf, mapped)
    torch.testing.assert_close(k.sum(dim=2), torch.ones(1, 2, 4, 4, dtype=torch.float64))
    w = models.fuse_paper(taps, conf, mapped)
    torch.testing.assert_close(w, taps.softmax(2) + conf[:, :, None] * mapped)


def test_glr_paper_alternates_i_then_q():
    """Stage 2's Lambda for Q uses the I already updated in stage 2 (documented reading)."""
    g = torch.Generator().manual_seed(0)
    y = torch.randn(1, 2, 5, 6, generator=g, dtype=torch.float64)
    wt = torch.rand(1, 2, 9, 5, 6, generator=g, dtype=torch.float64)
    lambda0 = torch.rand(1, 2, 5, 6, generator=g, dtype=torch.float64) * 10
    lam = torch.randn(1, 2, generator=g, dtype=torch.float64)
    out = models.glr_paper(y, wt, lambda0, lam, inner_iterations=3, lambda_max=10.0)

    def solve(anchor, L, c):
        z = anchor
        for _ in range(3):
            z = (anchor + L * models.apply_stencil(z, wt[:, c:c + 1])) / (1 + L * wt[:, c:c + 1].sum(2))
        return z

    i1 = solve(y[:, :1], lambda0[:, :1], 0)
    q1 = solve(y[:, 1:], lambda0[:, 1:], 1)
    li = torch.clamp(2 * F.softplus(lam[0, 0]) * (i1 ** 2 + q1 ** 2) / (q1 ** 2 + 1e-3), max=10)
    i2 = solve(i1, li, 0)
    lq = torch.clamp(2 * F.softplus(lam[0, 1]) * (i2 ** 2 + q1 ** 2) / (i2 ** 2 + 1e-3), max=10)
    q2 = solve(q1, lq, 1)
    torch.testing.assert_close(out, torch.cat([i2, q2], 1))


def test_glr_release_identity_kernel_keeps_input():
    x = torch.randn(1, 2, 4, 4, dtype=torch.float64)
    kernel = torch.zeros(1, 2, 9, 4, 4, dtype=torch.float64)
    kernel[:, :, 4] = 1
    mu = torch.rand(1, 2, 4, 4, dtype=torch.float64)
    bias = torch.randn(1, 2, 4, 4, dtype=torch.float64)
    torch.testing.assert_close(models.glr_release(x, kernel, mu, bias), x + bias)


# --- gradients (float64, tiny inputs) ------------------------------------------------
def test_gradcheck_fusion():
    g = torch.Generator().manual_seed(0)
    args = [torch.randn(1, 2, 9, 3, 3, generator=g, dtype=torch.float64),
            torch.rand(1, 1, 3, 3, generator=g, dtype=torch.float64),
            torch.rand(1, 2, 9, 3, 3, generator=g, dtype=torch.float64)]
    args = [a.requires_grad_(True) for a in args]
    assert torch.autograd.gradcheck(models.fuse_release, args)
    assert torch.autograd.gradcheck(models.fuse_paper, args)


def test_gradcheck_glr_release():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1, 2, 4, 3, generator=g, dtype=torch.float64)
    kernel = torch.rand(1, 2, 9, 4, 3, generator=g, dtype=torch.float64).softmax(2)
    mu = torch.rand(1, 2, 4, 3, generator=g, dtype=torch.float64)
    bias = torch.randn(1, 2, 4, 3, generator=g, dtype=torch.float64)
    args = [t.requires_grad_(True) for t in (x, kernel, mu, bias)]
    assert torch.autograd.gradcheck(models.glr_release, args)


def test_gradcheck_glr_paper():
    g = torch.Generator().manual_seed(0)
    y = torch.randn(1, 2, 4, 3, generator=g, dtype=torch.float64)
    wt = torch.rand(1, 2, 9, 4, 3, generator=g, dtype=torch.float64)
    lambda0 = torch.rand(1, 2, 4, 3, generator=g, dtype=torch.float64) * 3
    lam = torch.randn(1, 2, generator=g, dtype=torch.float64) - 3  # Lambda below the cap
    args = [t.requires_grad_(True) for t in (y, wt, lambda0, lam)]
    assert torch.autograd.gradcheck(models.glr_paper, args)


@pytest.mark.parametrize("arch", ARCHS)
def test_gradcheck_whole_network_input(arch):
    model = make(arch, dtype=torch.float64)
    if arch == "giga-tof-paper":
        with torch.no_grad():
            model.glr.lam.fill_(-3.0)  # keep Lambda off its min(10, .) kink
    x, ref = (t.requires_grad_(True) for t in frames(1, 8, 8, dtype=torch.float64))
    fn = (lambda a: model(a)) if arch == "glrun" else (lambda a, b: model(a, b))
    assert torch.autograd.gradcheck(fn, (x,) if arch == "glrun" else (x, ref), atol=1e-6,
                                    fast_mode=True)


@pytest.mark.parametrize("arch", ["giga-tof", "giga-tof-paper"])
def test_every_parameter_is_trained(arch):
    model = make(arch).train()
    x, ref = frames(2, 16, 16)
    model(x, ref).abs().mean().backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.any()]
    assert missing == []


# --- ablations -----------------------------------------------------------------------
@pytest.mark.parametrize("arch", ["giga-tof", "giga-tof-paper"])
def test_no_glr_is_input_plus_bias_channel(arch):
    model = make(arch, ablation="no-glr")
    x, ref = frames(1, 16, 16)
    with torch.no_grad():
        aux = model.forward_aux(x, ref)
    torch.testing.assert_close(aux["out"], x + aux["bias"])
    torch.testing.assert_close(aux["out"], model(x, -ref))  # reference unused


@pytest.mark.parametrize("arch", ["giga-tof", "giga-tof-paper"])
def test_feature_fusion_without_attention_adds_reference_features(arch):
    model = make(arch, ablation=["feature-fusion", "no-attention"])
    x, ref = frames(1, 16, 16)
    with torch.no_grad():
        out = model(x, ref)
        e1, e2, e3 = model.encode(x)
        _, _, e3_ref = model.encode(ref)
        G, mu = model.decode(e1, e2, e3 + e3_ref)
        taps, bias = models.split_guide(G)
        if arch == "giga-tof":
            want = models.glr_release(x, taps.softmax(2), mu, bias)
        else:
            want = models.glr_paper(x, taps.softmax(2), 10 * torch.sigmoid(bias), model.glr.lam)
    torch.testing.assert_close(out, want, rtol=1e-5, atol=1e-6)


def test_no_attention_uses_centre_only():
    model = make("giga-tof", ablation="no-attention")
    x, ref = frames(1, 16, 16)
    with torch.no_grad():
        aux = model.forward_aux(x, ref)
    a = aux["attention"]
    assert torch.all(a[:, 24] == 1) and a.sum() == a[:, 24].sum()


def test_unknown_ablation_is_rejected():
    with pytest.raises(Exception, match="unknown ablation"):
        build_model("giga-tof", ablation="no-such-thing")
    with pytest.raises(ValueError):
        build_model("glrun", ablation="no-glr")


@pytest.mark.parametrize("ablation", ["no-glr+no-fusion", "no-fusion+feature-fusion",
                                      "no-attention+no-fusion"])
def test_invalid_ablation_combination_is_a_model_file_error(ablation):
    """A user's bad --ablation gets the one-line GigaTofError, not a crash."""
    with pytest.raises(ModelFileError, match="does not combine"):
        build_model("giga-tof-paper", ablation=ablation)
    build_model("giga-tof-paper", ablation="no-attention+feature-fusion")   # a valid pair


# --- model files ---------------------------------------------------------------------
@pytest.mark.parametrize("arch", ARCHS)
def test_load_model_round_trip(arch, tmp_path):
    model = make(arch)
    path = save_model(tmp_path / f"{arch}.safetensors", to_tensors(model),
                      models.model_metadata(model, provenance={"source": "test"}))
    loaded = giga_tof_train.load_model(path)
    assert not loaded.training and next(loaded.parameters()).dtype == torch.float32
    for name, value in to_tensors(loaded).items():
        np.testing.assert_array_equal(value, to_tensors(model)[name])
    x, ref = frames(1, 16, 8)
    with torch.no_grad():
        torch.testing.assert_close(run(loaded, x, ref), run(model, x, ref), rtol=0, atol=0)
