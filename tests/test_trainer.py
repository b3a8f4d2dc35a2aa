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

from giga_tof_train.losses import l1_loss, phase_fraction, release_loss
from giga_tof_train.trainer import PairSampler, Sequence, TrainConfig, Trainer


def tiny_sequences(n_seq=2, frames=6, n_freq=2, size=24, seed=0):
    """Smooth network-space I/Q that drifts over time, plus Gaussian noise; a few invalid pixels."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] / size
    seqs = []
    for s in range(n_seq):
        gt = np.empty((frames, n_freq, 2, size, size), np.float32)
        for t in range(frames):
            for f in range(n_freq):
                phase = 2.0 + 1.5 * xx + 0.8 * yy + 0.05 * t + 0.3 * f + 0.2 * s
                amp = 0.3 + 0.1 * yy
                gt[t, f, 0], gt[t, f, 1] = amp * np.cos(phase), amp * np.sin(phase)
        noisy = gt + rng.normal(0, 0.03, gt.shape).astype(np.float32)
        mask = np.ones((frames, size, size), np.float32)
        mask[:, :2, :3] = 0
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
    x_t, x_ref, gt, _mask = sampler._gather(np.array([[1, 5, 1]]), [3], [4], 16)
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


def test_giga_forms_train_with_both_losses(tmp_path):
    torch.set_num_threads(1)
    seqs = tiny_sequences(n_seq=1, frames=4, n_freq=1)
    for arch, loss in (("giga-tof", "release"), ("giga-tof-paper", "l1")):
        cfg = tiny_config(arch=arch, loss=loss, epochs=1, steps_per_epoch=2, batch=2)
        records = Trainer(cfg, seqs, tmp_path / arch).fit(progress=False)
        assert np.all(np.isfinite(train_losses(records)))
        from giga_tof_train import load_model
        assert load_model(tmp_path / arch / "last.safetensors").architecture == arch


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
    for name in ("noisy", "gt", "mask"):
        np.testing.assert_array_equal(getattr(cached, name), getattr(fresh, name))
    # An existing run is not overwritten without --resume.
    from giga_tof_cl.errors import InputError
    with pytest.raises(InputError, match="--resume"):
        CliRunner().invoke(cli, args, catch_exceptions=False)


if __name__ == "__main__":      # torchrun worker for the DDP test
    torch.set_num_threads(1)
    trainer = Trainer(tiny_config(**DDP_CONFIG), tiny_sequences(), Path(sys.argv[1]))
    trainer.fit(progress=False)
    torch.distributed.destroy_process_group()
