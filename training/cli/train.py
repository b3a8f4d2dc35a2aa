"""`giga-tof train`: train glrun / giga-tof / giga-tof-paper / giga-tof-st on generated data
(torch side).

torch is imported only when the command runs, so the engine's CLI stays torch-free.
Data-parallel: `torchrun --nproc_per_node N -m giga_tof_cl train ...` (gloo on CPU, nccl on GPU).
"""
from __future__ import annotations

import shlex
import sys

import click

from giga_tof_cl.cli import require_torch
from giga_tof_cl.cli.options import pairs_format_option, resolve_sensor, sensor_options
from giga_tof_cl.layers import ARCHITECTURES


@click.command("train")
@click.argument("data", type=click.Path(file_okay=False))
@click.option("--arch", required=True, type=click.Choice(ARCHITECTURES),
              help="Architecture to train (MODEL.md); giga-tof-st may start (--init) from a "
                   "giga-tof model file.")
@click.option("--ablation", default=None,
              help="Table 2 switch of the GIGA forms: no-glr, no-fusion, feature-fusion, "
                   "no-attention (combine with '+').")
@click.option("--loss", default="l1", show_default=True,
              type=click.Choice(["l1", "release", "l1+phase", "release+phase"]),
              help="l1 = paper eq. (17); release = the authors' composite loss (MODEL.md §4); "
                   "+phase adds the amplitude-independent depth-space phase term (docs/TRAINING.md).")
@click.option("--phase-weight", default=0.5, show_default=True, type=float,
              help="Weight of the +phase term (metres of depth error per unit of loss).")
@click.option("--edge-weight", default=2.0, show_default=True, type=float,
              help="Extra weight of dark pixels at gt depth edges in the +phase term (0: none).")
@click.option("--init", "init", default=None, type=click.Path(dir_okay=False),
              help="Model file to start from (fine-tuning) instead of a fresh initialisation.")
@click.option("--select", default="val_l1", show_default=True,
              type=click.Choice(["val_l1", "val_loss", "val_depth"]),
              help="Validation figure whose lowest value picks best.safetensors.")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Run folder: log.jsonl, best/last .safetensors, state.pt.")
@click.option("--epochs", default=60, show_default=True, type=int)
@click.option("--steps-per-epoch", default=None, type=int,
              help="Global batches per epoch [default: one pass over the training samples].")
@click.option("--resume", is_flag=True, help="Continue the run in --out exactly where it stopped.")
@click.option("--crop", default=64, show_default=True, type=int, help="Random crop side (multiple of 8).")
@click.option("--batch", default=8, show_default=True, type=int,
              help="Global batch: (reference, current) pairs at one frequency each.")
@click.option("--time-step", default=1, show_default=True, type=int,
              help="Frames between reference and current frame (paper: 1).")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--lr", default=1e-3, show_default=True, type=float, help="Initial Adam learning rate.")
@click.option("--val-frames", default=4, show_default=True, type=int,
              help="Frames held out for validation at the end of each sequence.")
@click.option("--threads", default=None, type=int, help="torch CPU threads per process.")
@click.option("--checkpoint-every", default=120.0, show_default=True, type=float,
              help="Seconds between mid-epoch checkpoints (also at every epoch end).")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
@click.option("--no-cache", is_flag=True,
              help="Do not keep network-space arrays in SEQ/.train-cache/ (decode EXRs each time).")
@sensor_options("for pairs-folder frames that store none")
@pairs_format_option
def train(data, arch, ablation, loss, phase_weight, edge_weight, init, select, out_dir, epochs,
          steps_per_epoch, resume, crop, batch, time_step, seed, lr, val_frames, threads,
          checkpoint_every, no_progress, no_cache, sensor, frequencies, fmt):
    """Train a model on DATA: a split folder of `giga-tof synth-dataset` (or its root), or
    your own captures as pairs folders (noisy/ and gt/, docs/DATA.md; `giga-tof make-gt`
    makes ground truth), e.g. to fine-tune with --init.

    Example: giga-tof train data/dvtof --arch giga-tof --out runs/giga-tof-dvtof --epochs 20
    """
    require_torch("training")
    profile = resolve_sensor(sensor, frequencies)
    from giga_tof_train.trainer import TrainConfig
    from giga_tof_train.trainer import train as run_training

    from giga_tof_cl.cli import is_quiet

    cfg = TrainConfig(arch=arch, loss=loss, phase_weight=phase_weight, edge_weight=edge_weight,
                      init=init, select=select, ablation=ablation, epochs=epochs,
                      steps_per_epoch=steps_per_epoch, crop=crop, batch=batch,
                      time_step=time_step, seed=seed, lr=lr, val_frames=val_frames,
                      checkpoint_every_s=checkpoint_every, threads=threads)
    command = "giga-tof " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    records = run_training(data, out_dir, cfg, resume=resume, command=command,
                           progress=not (no_progress or is_quiet()), cache=not no_cache,
                           frequencies_hz=None if profile is None else profile.frequencies_hz,
                           max_range=None if profile is None else profile.max_range_m, fmt=fmt)
    vals = [r for r in records if r["type"] == "val"]
    if vals:
        best = min(vals, key=lambda r: r[select])
        click.echo(f"done: {len(vals)} epochs, best {select.replace('_', ' ').replace('l1', 'L1')} "
                   f"{best[select]:.5f} (epoch {best['epoch'] + 1}) -> {out_dir}/best.safetensors")
