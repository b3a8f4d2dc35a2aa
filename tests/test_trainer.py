"""Trainer: losses, sampling, learning-rate schedule, loss decrease, exact resume, DDP.

Run as a script under torchrun (`torchrun --nproc_per_node 2 tests/test_trainer.py OUT`) it is
the data-parallel worker of test_ddp_two_processes_match_one_process.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch") if __name__ != "__main__" else __import__("torch")

from giga_tof_train.losses import (
    compute_loss,
    edge_pixel_weight,
    l1_loss,
    metres_per_radian,
    phase_chord,
    phase_depth_loss,
    phase_fraction,
    release_loss,
)
from giga_tof_train.trainer import PairSampler, Sequence, TrainConfig, Trainer

TINY_FREQS = (40e6, 58.8e6, 30.3e6)


def tiny_sequences(n_seq=2, frames=6, n_freq=2, size=24, seed=0, with_depth=False):
    """Smooth network-space I/Q that drifts over time, plus Gaussian noise; a few invalid pixels.

    with_depth: the I/Q are those of a depth map with a 1 m step (a darker far side) at the
    frequencies TINY_FREQS, and the sequences carry that depth and the frequencies."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] / size
    seqs = []
    for s in range(n_seq):
        gt = np.empty((frames, n_freq, 2, size, size), np.float32)
        depth = np.empty((frames, size, size), np.float32)
        for t in range(frames):
            depth[t] = 1.0 + 0.5 * xx + 0.02 * t + 1.0 * (xx > 0.6 + 0.01 * s)
            for f in range(n_freq):
                if with_depth:
                    phase = depth[t] / metres_per_radian(TINY_FREQS[f])
                    amp = np.where(xx > 0.6 + 0.01 * s, 0.1, 0.4)
                else:
                    phase = 2.0 + 1.5 * xx + 0.8 * yy + 0.05 * t + 0.3 * f + 0.2 * s
                    amp = 0.3 + 0.1 * yy
                gt[t, f, 0], gt[t, f, 1] = amp * np.cos(phase), amp * np.sin(phase)
        noisy = gt + rng.normal(0, 0.03, gt.shape).astype(np.float32)
        mask = np.ones((frames, size, size), np.float32)
        mask[:, :2, :3] = 0
        if with_depth:
            seqs.append(Sequence(f"seq{s}", noisy, gt, mask, np.where(mask > 0, depth, 0),
                                 TINY_FREQS[:n_freq]))
        else:
            seqs.append(Sequence(f"seq{s}", noisy, gt, mask))
    return seqs


def tiny_config(**kw):
    base = {"arch": "glrun", "loss": "l1", "epochs": 2, "steps_per_epoch": 6, "crop": 16, "batch": 4,
                "val_frames": 1, "val_crop": 16, "val_samples": 4, "log_every": 1, "checkpoint_every_s": 1e9,
                "seed": 3}
    base.update(kw)
    return TrainConfig(**base)


def train_losses(records):
    return np.array([r["loss"] for r in records if r["type"] == "train"])


# ----------------------------------------------------------------------------- losses
def test_l1_loss_is_eq17_sum_over_iq_mean_over_valid_pixels():
    out = torch.zeros(1, 2, 2, 2)
    gt = torch.tensor([[[[1.0, 2.0], [3.0, 4.0]], [[0.5, 0.0], [0.0, -1.0]]]])
    mask = torch.tensor([[[[1.0, 0.0], [1.0, 1.0]]]])
    # valid pixels (0,0), (1,0), (1,1): (1 + 0.5) + (3 + 0) + (4 + 1) = 9.5 over 3 pixels
    assert l1_loss(out, gt, mask).item() == pytest.approx(9.5 / 3)


def test_release_loss_clips_errors_and_adds_phase_term():
    gt = torch.zeros(1, 2, 1, 2)
    gt[0, 1] = 1.0                          # phi(gt) = atan2(0, 1) = 0
    out = gt.clone()
    out[0, 0, 0, 0] = 1.0                   # error 1 -> clipped at 0.15; phase moves to 1/8
    mask = torch.ones(1, 1, 1, 2)
    data = 0.15 / 4                         # mean over 2 pixels x 2 channels
    phase = 0.1 * (phase_fraction(out)[0, 0, 0, 0].item() - 0.0) / 2
    assert phase_fraction(out)[0, 0, 0, 0].item() == pytest.approx(0.125)
    assert release_loss(out, gt, mask).item() == pytest.approx(data + phase, rel=1e-6)


def test_release_loss_does_not_backpropagate_through_conf_weighting():
    out = torch.full((1, 2, 8, 8), 0.1, requires_grad=True)
    conf = torch.full((1, 1, 8, 8), 0.5, requires_grad=True)
    conf_h8 = torch.full((1, 1, 1, 1), 0.5, requires_grad=True)
    loss = release_loss(out, torch.zeros(1, 2, 8, 8), torch.ones(1, 1, 8, 8),
                        {"conf": conf, "conf_h8": conf_h8})
    loss.sum().backward()
    assert conf.grad is None                # the upsampled conf only weights the error
    assert conf_h8.grad is not None         # the (mean(conf) - 0.5)^2 term does train it


def phasors(amplitude, phase):
    """(1, 2, H, W) network-space I/Q of amplitude and phase maps (H, W)."""
    a, p = torch.as_tensor(amplitude, dtype=torch.float32), torch.as_tensor(phase, dtype=torch.float32)
    return torch.stack([a * torch.cos(p), a * torch.sin(p)])[None]


def edge_scene(size=16, near=1.0, far=2.5, bright=0.3, dark=0.05, freq=40e6):
    """A near bright surface (left half) beside a far dark one (right half), at one frequency:
    (gt I/Q, gt depth (1, 1, H, W), mask, freq (1,), phase map)."""
    xx = np.tile(np.arange(size), (size, 1))
    depth = np.where(xx < size // 2, near, far).astype(np.float32)
    amp = np.where(xx < size // 2, bright, dark)
    phase = depth / metres_per_radian(freq)
    return (phasors(amp, phase), torch.from_numpy(depth)[None, None], torch.ones(1, 1, size, size),
            torch.tensor([freq], dtype=torch.float64), phase)


def test_metres_per_radian_is_c_over_4_pi_f():
    assert metres_per_radian(40e6) == pytest.approx(299_792_458.0 / (4 * math.pi * 40e6))
    assert metres_per_radian(40e6) * 2 * math.pi == pytest.approx(3.7474, abs=1e-4)   # c / 2f


def test_phase_chord_is_wrapped_and_independent_of_amplitude():
    phase_gt = torch.tensor([[3.1, 0.0, 1.0]])
    phase_out = torch.tensor([[-3.1, 0.5, 1.0 + math.pi]])
    want = 2 * torch.sin(torch.tensor([2 * math.pi - 6.2, 0.5, math.pi]) / 2)
    for amp_out, amp_gt in ((1.0, 1.0), (0.05, 1.0), (0.05, 0.02)):
        chord = phase_chord(phasors(torch.full((1, 3), amp_out), phase_out),
                            phasors(torch.full((1, 3), amp_gt), phase_gt))
        # 3.1 against -3.1 is a 0.083 rad error across the wrap, not 6.2 rad
        np.testing.assert_allclose(chord[0, 0, 0].numpy(), want.numpy(), atol=2e-3)


def test_flying_pixel_counts_in_the_phase_term_not_in_l1():
    """A dark pixel at a depth edge that took the phase of the bright surface beside it (a
    flying pixel: depth 1 m instead of 2.5 m) against the same depth error on a bright pixel,
    and against read noise on every pixel: eq. (17) hardly sees it, the phase term does."""
    gt, depth, mask, freq, phase = edge_scene()
    rng = np.random.default_rng(0)
    noise = torch.from_numpy(rng.normal(0, 0.004, gt.shape).astype(np.float32))
    base = gt + noise
    amp = gt.square().sum(dim=1).sqrt()[0]
    flying, bright = base.clone(), base.clone()
    pixel = lambda a, p: torch.tensor([a * math.cos(p), a * math.sin(p)])
    flying[0, :, 5, 8] = pixel(amp[5, 8], phase[5, 7])       # the dark pixel takes the near phase
    bright[0, :, 5, 7] = pixel(amp[5, 7], phase[5, 8])       # a bright one the far phase

    def terms(out):
        return (l1_loss(out, gt, mask).item(),
                phase_depth_loss(out, gt, mask, depth, freq, beta=0.0).item(),
                phase_depth_loss(out, gt, mask, depth, freq).item())

    l1_0, ph_0, edge_0 = terms(base)
    l1_f, ph_f, edge_f = (a - b for a, b in zip(terms(flying), (l1_0, ph_0, edge_0)))
    l1_b, ph_b, _ = (a - b for a, b in zip(terms(bright), (l1_0, ph_0, edge_0)))
    # eq. (17) scales the error by the amplitude: the flying pixel costs 1/6 of the bright one
    assert l1_f == pytest.approx(l1_b * 0.05 / 0.3, rel=0.1)
    # the phase term does not: both are the same 1.5 m depth error (chord 2 sin(1.26) = 1.90)
    assert ph_f == pytest.approx(ph_b, rel=0.05)
    assert ph_f * 256 == pytest.approx(metres_per_radian(40e6) * 2 * math.sin(1.257), rel=0.05)
    # Against the noise on all 256 pixels the flying pixel is 7 % of eq. (17), 19 % of the
    # phase term and, with the edge weight (ratio 6: excess capped at 4, beta 2), 61 %.
    assert ph_f > l1_f
    assert ph_f / ph_0 > 2.5 * (l1_f / l1_0)
    assert edge_f == pytest.approx(ph_f * (1 + 2.0 * 4.0), rel=1e-4)
    assert edge_f / edge_0 > 8 * (l1_f / l1_0)


def test_edge_weight_only_for_dark_pixels_near_gt_depth_edges():
    gt, depth, mask, _freq, _phase = edge_scene(size=16)
    w = edge_pixel_weight(gt, depth, mask, beta=2.0)[0, 0]
    # columns 0-7 near and bright, 8-15 far and dark: only the dark pixels within 2 px of a
    # near pixel gain weight, 1 + beta * min(0.3 / 0.05 - 1, 4) = 9
    assert torch.all(w[:, :8] == 1) and torch.all(w[:, 10:] == 1)
    np.testing.assert_allclose(w[:, 8:10].numpy(), 1 + 2.0 * 4.0, rtol=1e-6)
    flat = edge_pixel_weight(gt, torch.full_like(depth, 2.0), mask, beta=2.0)
    assert torch.all(flat == 1)
    # invalid pixels neither make an edge nor lend their amplitude
    mask_right = mask.clone()
    mask_right[..., :8] = 0
    assert torch.all(edge_pixel_weight(gt, depth, mask_right, beta=2.0) == 1)


def test_phase_losses_have_finite_gradients_at_zero_amplitude_and_zero_error():
    gt, depth, mask, freq, _phase = edge_scene(size=8)
    gt[..., 0, 0] = 0.0                                       # a gt pixel without signal
    for out0 in (torch.zeros_like(gt), gt.clone()):           # no signal out / exact output
        out = out0.clone().requires_grad_(True)
        for name in ("l1+phase", "release+phase"):
            loss = compute_loss(name, out, gt, mask, depth=depth, freq_hz=freq)
            (grad,) = torch.autograd.grad(loss.sum(), out)
            assert torch.isfinite(loss).all() and torch.isfinite(grad).all(), name
    with pytest.raises(ValueError, match="depth and frequency"):
        compute_loss("l1+phase", gt, gt, mask)


# ----------------------------------------------------------------------------- schedule, sampling
def test_learning_rate_decays_at_quarter_points_like_paper_15_30_45_of_60():
    cfg = TrainConfig(arch="glrun", epochs=60)
    assert cfg.milestones() == [15, 30, 45]
    assert cfg.lr_at(14) == pytest.approx(1e-3)
    assert cfg.lr_at(15) == pytest.approx(7e-4)
    assert cfg.lr_at(59) == pytest.approx(1e-3 * 0.7 ** 3)


def test_sampler_holds_out_last_frames_and_pairs_reference_time_step_earlier():
    seqs = tiny_sequences(frames=8)
    cfg = tiny_config(time_step=2, val_frames=2, val_samples=100)
    sampler = PairSampler(seqs, cfg)
    assert sampler.train[:, 1].min() == 2 and sampler.train[:, 1].max() == 5
    assert set(sampler.val[:, 1]) == {6, 7}
    x_t, x_ref, gt, _mask, depth, freq, _motion = sampler._gather(np.array([[1, 5, 1]]), [3], [4], 16)
    assert depth is None and freq is None          # the tiny sequences carry neither
    np.testing.assert_array_equal(x_t[0].numpy(), seqs[1].noisy[5, 1, :, 3:19, 4:20])
    np.testing.assert_array_equal(x_ref[0].numpy(), seqs[1].noisy[3, 1, :, 3:19, 4:20])
    np.testing.assert_array_equal(gt[0].numpy(), seqs[1].gt[5, 1, :, 3:19, 4:20])


def test_config_rejects_crop_not_multiple_of_8():
    from giga_tof_cl.errors import InputError

    with pytest.raises(InputError, match="multiples of 8"):
        tiny_config(crop=20).check()


# ----------------------------------------------------------------------------- training
def test_training_reduces_loss_and_resume_reproduces_the_curve(tmp_path):
    torch.set_num_threads(1)
    seqs = tiny_sequences()
    full = Trainer(tiny_config(), seqs, tmp_path / "full")
    before = full.validate()["val_l1"]
    records = full.fit(progress=False)
    after = [r for r in records if r["type"] == "val"][-1]["val_l1"]
    assert after < 0.8 * before
    assert (tmp_path / "full" / "best.safetensors").is_file()

    # Stop mid-way through epoch 2 (as a kill after a checkpoint would), then resume.
    part = Trainer(tiny_config(), seqs, tmp_path / "part")
    part.fit(stop_after_steps=8, progress=False)
    with pytest.raises(Exception, match="--resume"):
        Trainer(tiny_config(), seqs, tmp_path / "part")
    with pytest.raises(Exception, match="crop"):
        Trainer(tiny_config(crop=8), seqs, tmp_path / "part", resume=True)
    resumed = Trainer(tiny_config(), seqs, tmp_path / "part", resume=True)
    records_resumed = resumed.fit(progress=False)
    np.testing.assert_allclose(train_losses(records_resumed), train_losses(records), rtol=1e-6)
    for name, value in full.model.state_dict().items():
        np.testing.assert_allclose(resumed.model.state_dict()[name].numpy(), value.numpy(),
                                   rtol=1e-6, atol=1e-8, err_msg=name)


def test_phase_loss_fine_tune_from_init_resumes_exactly(tmp_path):
    """--init start, the +phase loss, its validation figures, and exact resume."""
    torch.set_num_threads(1)
    seqs = tiny_sequences(with_depth=True)
    Trainer(tiny_config(epochs=1), seqs, tmp_path / "base").fit(progress=False)
    init = tmp_path / "base" / "last.safetensors"
    cfg = lambda **kw: tiny_config(loss="l1+phase", init=str(init), select="val_loss", lr=3e-4, **kw)
    full = Trainer(cfg(), seqs, tmp_path / "full")
    records = full.fit(progress=False)
    init_val = next(r for r in records if r["type"] == "init_val")
    vals = [r for r in records if r["type"] == "val"]
    assert {"val_depth", "val_outliers"} <= set(init_val) and len(vals) == 2
    assert vals[-1]["val_loss"] < init_val["val_loss"]
    from giga_tof_train import load_model
    prov = load_model(tmp_path / "full" / "best.safetensors").metadata["provenance"]
    assert prov["source"] == "fine-tuned" and prov["config"]["loss"] == "l1+phase"
    assert prov["init"]["path"] == str(init.resolve()) and len(prov["init"]["sha256"]) == 64
    best = min(vals, key=lambda r: r["val_loss"])
    assert prov["validation"]["val_loss"] == best["val_loss"]

    part = Trainer(cfg(), seqs, tmp_path / "part")
    part.fit(stop_after_steps=9, progress=False)
    with pytest.raises(Exception, match="edge_weight"):
        Trainer(cfg(edge_weight=1.0), seqs, tmp_path / "part", resume=True)
    resumed = Trainer(cfg(), seqs, tmp_path / "part", resume=True).fit(progress=False)
    np.testing.assert_allclose(train_losses(resumed), train_losses(records), rtol=1e-6)
    np.testing.assert_allclose([r["val_loss"] for r in resumed if r["type"] == "val"],
                               [r["val_loss"] for r in vals], rtol=1e-6)


def test_init_and_phase_loss_refuse_what_does_not_fit(tmp_path):
    from giga_tof_cl.errors import InputError

    seqs = tiny_sequences(with_depth=True)
    Trainer(tiny_config(epochs=1, steps_per_epoch=1), seqs, tmp_path / "glrun").fit(progress=False)
    with pytest.raises(InputError, match="holds a glrun model, not --arch giga-tof"):
        Trainer(tiny_config(arch="giga-tof", init=str(tmp_path / "glrun" / "last.safetensors")),
                seqs, tmp_path / "x")
    with pytest.raises(InputError, match="no such model file"):
        Trainer(tiny_config(init=str(tmp_path / "none.safetensors")), seqs, tmp_path / "y")
    with pytest.raises(InputError, match="needs gt depth"):
        Trainer(tiny_config(loss="release+phase"), tiny_sequences(), tmp_path / "z")
    with pytest.raises(InputError, match="--edge-weight"):
        tiny_config(edge_weight=-1.0).check()


def test_ablated_run_starts_from_the_whole_model_but_not_from_another_ablation(tmp_path):
    """Table 2's fine-tunes: an ablated run takes the whole model's tensors as its start."""
    from giga_tof_cl.errors import InputError

    torch.set_num_threads(1)
    seqs = tiny_sequences(n_seq=1, frames=4, n_freq=1)
    small = {"arch": "giga-tof-paper", "epochs": 1, "steps_per_epoch": 1, "batch": 2}
    Trainer(tiny_config(**small), seqs, tmp_path / "whole").fit(progress=False)
    whole = tmp_path / "whole" / "last.safetensors"
    from giga_tof_cl.modelfile import load_model
    tensors = load_model(whole)[0]
    ablated = Trainer(tiny_config(**small, ablation="no-fusion", init=str(whole)), seqs,
                      tmp_path / "no-fusion")
    for name, value in ablated.model.state_dict().items():
        np.testing.assert_array_equal(value.numpy(), tensors[name], err_msg=name)
    ablated.fit(progress=False)
    with pytest.raises(InputError, match="has ablation \\['no-fusion'\\]"):
        Trainer(tiny_config(**small, ablation="feature-fusion",
                            init=str(tmp_path / "no-fusion" / "last.safetensors")),
                seqs, tmp_path / "x")


def test_giga_forms_train_with_both_losses(tmp_path):
    torch.set_num_threads(1)
    plain = tiny_sequences(n_seq=1, frames=4, n_freq=1)
    with_depth = tiny_sequences(n_seq=1, frames=4, n_freq=1, with_depth=True)
    from giga_tof_train import load_model
    for arch, loss, seqs in (("giga-tof", "release", plain), ("giga-tof-paper", "l1", plain),
                             ("giga-tof", "release+phase", with_depth)):
        cfg = tiny_config(arch=arch, loss=loss, epochs=1, steps_per_epoch=2, batch=2)
        out = tmp_path / f"{arch}-{loss}"
        records = Trainer(cfg, seqs, out).fit(progress=False)
        assert np.all(np.isfinite(train_losses(records)))
        assert load_model(out / "last.safetensors").architecture == arch


# ----------------------------------------------------------------------------- data parallel
DDP_CONFIG = {"epochs": 1, "steps_per_epoch": 5, "batch": 4}


@pytest.mark.slow
def test_ddp_two_processes_match_one_process(tmp_path):
    torch.set_num_threads(1)
    single = Trainer(tiny_config(**DDP_CONFIG), tiny_sequences(), tmp_path / "one").fit(progress=False)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    run = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone",
                          "--nproc_per_node", "2", __file__, str(tmp_path / "two")],
                         check=False, env=env, timeout=300, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-3000:]
    lines = (tmp_path / "two" / "log.jsonl").read_text().splitlines()
    records = [json.loads(line) for line in lines]
    assert records[0]["world_size"] == 2
    np.testing.assert_allclose(train_losses(records), train_losses(single), rtol=1e-5)
    val_one = [r["val_l1"] for r in single if r["type"] == "val"]
    val_two = [r["val_l1"] for r in records if r["type"] == "val"]
    np.testing.assert_allclose(val_two, val_one, rtol=1e-5)
    assert not math.isnan(val_two[0])


# ----------------------------------------------------------------------------- command line
def test_train_command_on_generated_sequences(tmp_path):
    """`giga-tof train` end to end on a tiny generated split (synth files -> model file)."""
    pytest.importorskip("moderngl")
    from click.testing import CliRunner
    from giga_tof_train import load_model
    from giga_tof_train.synth.dataset import SequenceSpec, write_sequence

    from giga_tof_cl.cli import cli

    for i in range(2):
        write_sequence(tmp_path / "data" / "train" / f"seq{i}",
                       SequenceSpec(width=32, height=24, frames=4, seed=10 + i))
    args = ["train", str(tmp_path / "data"), "--arch", "giga-tof", "--loss", "release",
            "--out", str(tmp_path / "run"), "--epochs", "1", "--steps-per-epoch", "2",
            "--crop", "16", "--batch", "2", "--val-frames", "1", "--threads", "1", "--no-progress"]
    result = CliRunner().invoke(cli, args, catch_exceptions=False)
    assert result.exit_code == 0, result.output
    assert "best val L1" in result.output
    model = load_model(tmp_path / "run" / "best.safetensors")
    prov = model.metadata["provenance"]
    assert prov["data"]["sequences"] == 2 and prov["data"]["preset"] == "dvtof"
    assert prov["command"].startswith("giga-tof") and prov["validation"]["val_l1"] > 0
    # The first load cached the network-space arrays; the cached load gives the same arrays.
    from giga_tof_train.trainer import load_sequence
    seq_dir = tmp_path / "data" / "train" / "seq0"
    assert (seq_dir / ".train-cache" / "key.json").is_file()
    cached, fresh = load_sequence(seq_dir), load_sequence(seq_dir, cache=False)
    assert isinstance(cached.noisy, np.memmap)
    for name in ("noisy", "gt", "mask", "motion"):
        np.testing.assert_array_equal(getattr(cached, name), getattr(fresh, name))
    # the motion: the generator's backward flow, weighted on valid unoccluded pixels of t >= 1
    assert cached.motion.shape == (4, 3, 24, 32) and not cached.motion[0, 2].any()
    assert cached.motion[1:, 2].any() and np.abs(cached.motion[1:, :2]).max() > 0
    assert set(np.unique(cached.motion[:, 2])) <= {0.0, 1.0}
    # An existing run is not overwritten without --resume.
    from giga_tof_cl.errors import InputError
    with pytest.raises(InputError, match="--resume"):
        CliRunner().invoke(cli, args, catch_exceptions=False)


if __name__ == "__main__":      # torchrun worker for the DDP test
    torch.set_num_threads(1)
    trainer = Trainer(tiny_config(**DDP_CONFIG), tiny_sequences(), Path(sys.argv[1]))
    trainer.fit(progress=False)
    torch.distributed.destroy_process_group()
