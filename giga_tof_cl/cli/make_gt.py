"""`giga-tof make-gt CAPTURE -o GT`: average the frames of a static capture into one
ground-truth frame (giga_tof_cl.groundtruth), for a pairs folder that `train` and `eval`
read (docs/DATA.md, "Your own data")."""
from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from giga_tof_cl import groundtruth, io
from giga_tof_cl.cli import is_quiet
from giga_tof_cl.cli.options import format_option, frames_of_folder, resolve_sensor, sensor_options
from giga_tof_cl.errors import InputError

OUTPUT_SUFFIXES = (".exr", ".npz")


@click.command("make-gt")
@click.argument("capture", type=click.Path(path_type=Path))
@click.option("-o", "--output", "out", required=True, type=click.Path(path_type=Path),
              help="Ground-truth frame to write (.exr or .npz).")
@sensor_options("for frames that store none")
@format_option("Read every file of CAPTURE in this format (giga9: the authors' (9, H, W) "
               ".npy) [by suffix].")
@click.option("--clip", type=click.FloatRange(min=1.0), default=groundtruth.CLIP_SIGMAS,
              show_default=True,
              help="Outlier rejection: a frame's I/Q at a pixel is left out beyond this many "
                   "robust standard deviations from the median.")
@click.option("--overwrite", is_flag=True, help="Replace the output if it exists.")
def make_gt(capture, out, sensor, frequencies, fmt, clip, overwrite):
    """Average the frames of a static capture (CAPTURE: a folder of frames, camera and
    scene still) into a ground-truth frame: I/Q, gt.depth, gt.valid.

    Example: giga-tof make-gt captures/desk -o pairs/gt/desk.exr --sensor kinect-v2
    """
    if out.suffix.lower() not in OUTPUT_SUFFIXES:
        raise InputError(f"-o {out}: a ground-truth frame is written as .exr or .npz")
    if out.exists() and not overwrite:
        raise InputError(f"{out} exists; pass --overwrite to replace it")
    if not capture.is_dir():
        raise InputError(f"{capture}: not a folder of frames (a static capture)")
    if out.parent.resolve() == capture.resolve():
        # a later make-gt of the capture would average it in as one more frame
        raise InputError(f"-o {out} is inside the capture {capture}; write the ground truth "
                         f"elsewhere (e.g. a pairs folder's gt/)")
    profile = resolve_sensor(sensor, frequencies)
    files = frames_of_folder(capture, fmt)
    freqs = None if profile is None else profile.frequencies_hz
    frames = [io.read_frame(f, freqs, fmt=fmt) for f in files]
    gt = groundtruth.make_ground_truth(frames, None if profile is None else profile.max_range_m,
                                       clip, where=str(capture))
    if not out.parent.is_dir():
        out.parent.mkdir(parents=True)
    from giga_tof_cl.writers import provenance

    io.write_frame(out, gt, provenance=provenance(
        profile, made_by="giga-tof make-gt", capture=str(capture), frames=len(frames),
        clip_sigmas=clip))
    if not is_quiet():
        valid = float(np.mean(gt.channels["gt.valid"]))
        click.echo(f"wrote {out}: ground truth of {len(frames)} frames {gt.width}x{gt.height}, "
                   f"{100 * valid:.1f} % of the pixels valid")
