"""Data commands: `synth` (one synthetic sequence), `synth-dataset` (train/test splits) and
`eval` (Table 1-style metrics of baselines and models on synthetic data).

The generator and the metrics live in giga_tof_train (torch-free); they are imported inside
the commands so that the engine's CLI starts without moderngl or matplotlib.
"""
from __future__ import annotations

import time
from pathlib import Path

import click

BASELINES = ("noisy", "bilateral")
MODEL_METHODS = ("glrun", "giga-tof", "giga-tof-paper")
METHODS = BASELINES + MODEL_METHODS
JSON_KEYS = ("method", "model", "frames", "MAE", "RMSE", "AbsRel", "delta1", "TEPE", "ms_per_frame")


def _progress(total, desc):
    from tqdm import tqdm

    from giga_tof_cl.cli import is_quiet

    return tqdm(total=total, desc=desc, unit="frame", disable=is_quiet(), leave=False)


@click.command("synth")
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option("--frames", "-n", type=int, default=250, show_default=True, help="Frames in the sequence.")
@click.option("--size", default=None, help="WxH (default: the preset's, dvtof 320x240).")
@click.option("--preset", type=click.Choice(["dvtof", "kinect-v2"]), default="dvtof", show_default=True)
@click.option("--seed", type=int, default=0, show_default=True, help="Scene, path and noise seed.")
@click.option("--scene", type=click.Choice(["room", "plane", "sphere"]), default="room", show_default=True)
@click.option("--edge-noise", is_flag=True, help="Add mixed and flying pixels at depth edges.")
@click.option("--overwrite", is_flag=True, help="Replace OUT if it exists and is not empty.")
def synth(out, frames, size, preset, seed, scene, edge_noise, overwrite):
    """Write one synthetic DVToF-like ToF sequence: OUT/frame_*.exr + OUT/manifest.json.

    Example: giga-tof synth out/seq --frames 100 --size 320x240 --seed 1
    """
    from giga_tof_train.synth import dataset

    width, height = dataset.parse_size(size) if size else (None, None)
    spec = dataset.SequenceSpec(preset=preset, width=width, height=height, frames=frames,
                                seed=seed, scene=scene, edge_noise=edge_noise).resolved()
    dataset.check_output_folder(out, overwrite)
    start = time.perf_counter()
    with _progress(frames, "synth") as bar:
        dataset.write_sequence(out, spec, overwrite=overwrite, progress=bar.update)
    elapsed = time.perf_counter() - start
    click.echo(f"wrote {frames} frames {spec.width}x{spec.height} ({preset}) to {out} "
               f"in {elapsed:.1f} s ({frames / elapsed:.1f} frames/s)")


@click.command("synth-dataset")
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option("--scenes", type=int, default=5, show_default=True, help="Scenes in all (train + test).")
@click.option("--paths", type=int, default=10, show_default=True, help="Camera paths per scene.")
@click.option("--frames", "-n", type=int, default=250, show_default=True, help="Frames per path.")
@click.option("--test-scenes", type=int, default=None, help="Scenes held out for test [a quarter, >= 1].")
@click.option("--size", default=None, help="WxH (default: the preset's).")
@click.option("--preset", type=click.Choice(["dvtof", "kinect-v2"]), default="dvtof", show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--overwrite", is_flag=True, help="Replace OUT if it exists and is not empty.")
def synth_dataset(out, scenes, paths, frames, test_scenes, size, preset, seed, overwrite):
    """Write a synthetic dataset: OUT/train, OUT/test (disjoint scene seeds) and OUT/test-edge
    (the test sequences with edge noise), one folder per camera path.

    Example: giga-tof synth-dataset data/dvtof --scenes 5 --paths 10 --frames 250
    """
    from giga_tof_train.synth import dataset

    width, height = dataset.parse_size(size) if size else (None, None)
    dataset.dataset_plan(scenes, paths, frames, seed, test_scenes, preset, width, height)  # validate
    dataset.check_output_folder(out, overwrite)
    total = dataset.dataset_frame_count(scenes, paths, frames, test_scenes)
    start = time.perf_counter()
    with _progress(total, "synth-dataset") as bar:
        dataset.write_dataset(out, scenes, paths, frames, seed, test_scenes, preset, width, height,
                              overwrite=overwrite, progress=bar.update)
    elapsed = time.perf_counter() - start
    click.echo(f"wrote {total} frames to {out} in {elapsed:.1f} s ({total / elapsed:.1f} frames/s)")
