"""Data commands: `synth` (one synthetic sequence), `synth-dataset` (train/test splits) and
`eval` (Table 1 metrics of baselines and models on synthetic data). They parse and print;
the work is giga_tof_train.synth.dataset's and giga_tof_train.evaluation's. The generator
and the figures are imported inside the commands, after checking that the `train` extra
(moderngl, matplotlib) is installed.
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import click
from giga_tof_train.evaluation import (
    BACKENDS,
    BASELINE_METHODS,
    DEFAULT_MODELS,
    DEFAULT_REFERENCE,
    GIGA_METHODS,
    METHODS,
    REFERENCES,
)

from giga_tof_cl.cli import is_quiet, progress_bar, require_training_extra, torch_backend
from giga_tof_cl.cli.options import pairs_format_option, resolve_sensor, sensor_options
from giga_tof_cl.depth import UNWRAP_METHODS
from giga_tof_cl.errors import InputError


def _report(line):
    if not is_quiet():
        click.echo(line)


@click.command("synth")
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option("--frames", "-n", type=int, default=250, show_default=True, help="Frames in the sequence.")
@click.option("--size", default=None,
              help="WxH (default: the sensor's or preset's, dvtof 320x240).")
@click.option("--preset", type=click.Choice(["dvtof", "kinect-v2"]), default=None,
              help="Frequencies, phase steps and size of a preset [dvtof]; not with --sensor.")
@sensor_options("to render with (the preset's phase steps, size and noise)")
@click.option("--seed", type=int, default=0, show_default=True, help="Scene, path and noise seed.")
@click.option("--scene", type=click.Choice(["room", "plane", "sphere"]), default="room", show_default=True)
@click.option("--edge-noise", is_flag=True, help="Add mixed and flying pixels at depth edges.")
@click.option("--static", is_flag=True,
              help="Hold the camera still: every frame sees the first view with noise of its "
                   "own (a static capture, as `make-gt` averages).")
@click.option("--overwrite", is_flag=True, help="Replace OUT if it exists and is not empty.")
def synth(out, frames, size, preset, sensor, frequencies, seed, scene, edge_noise, static,
          overwrite):
    """Write one synthetic ToF sequence: OUT/frame_*.exr + OUT/manifest.json. With --sensor
    it renders that sensor: its frequencies, phase steps, size, intrinsics, noise and range
    (ground truth beyond the range is invalid).

    Example: giga-tof synth out/seq --frames 100 --size 320x240 --seed 1
    """
    require_training_extra("synth", "moderngl")
    from giga_tof_train.synth import dataset

    preset, profile, noise = _render_settings(preset, sensor, frequencies)
    width, height = dataset.parse_size(size) if size else (None, None)
    spec = dataset.SequenceSpec(preset=preset, width=width, height=height, frames=frames,
                                seed=seed, scene=scene, edge_noise=edge_noise, noise=noise,
                                sensor=profile, static=static).resolved()
    dataset.check_output_folder(out, overwrite)
    start = time.perf_counter()
    with progress_bar(frames, "synth") as bar:
        dataset.write_sequence(out, spec, overwrite=overwrite, progress=bar.update)
    elapsed = time.perf_counter() - start
    _report(f"wrote {frames} frames {spec.width}x{spec.height} "
            f"({preset if profile is None else profile.name}) to {out} "
            f"in {elapsed:.1f} s ({frames / elapsed:.1f} frames/s)")


def _render_settings(preset, sensor, frequencies):
    """(preset, SensorProfile or None, NoiseModel) of synth's --preset, --sensor and
    --frequencies: a sensor brings its frequencies, phase steps, size, intrinsics, noise
    and range; the frequencies alone replace the preset's and nothing else."""
    from giga_tof_train.synth import dataset

    from giga_tof_cl import tof

    if sensor and preset:
        raise InputError("--sensor and --preset exclude each other (a sensor profile holds "
                         "what a preset gives)")
    preset = preset or "dvtof"
    profile = resolve_sensor(sensor, frequencies)
    noise = dataset.NoiseModel()
    if frequencies:
        profile = dataclasses.replace(profile, phase_steps=tof.get_preset(preset).phase_steps)
    elif profile is not None:
        noise = dataset.noise_for_sensor(profile)
    return preset, profile, noise


@click.command("synth-dataset")
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option("--scenes", type=int, default=5, show_default=True, help="Scenes in all (train + test).")
@click.option("--paths", type=int, default=10, show_default=True, help="Camera paths per scene.")
@click.option("--frames", "-n", type=int, default=250, show_default=True, help="Frames per path.")
@click.option("--test-scenes", type=int, default=None, help="Scenes held out for test [a quarter, >= 1].")
@click.option("--size", default=None, help="WxH (default: the sensor's or preset's).")
@click.option("--preset", type=click.Choice(["dvtof", "kinect-v2"]), default=None,
              help="Frequencies, phase steps and size of a preset [dvtof]; not with --sensor.")
@sensor_options("to render with (the preset's phase steps, size and noise)")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--jobs", "-j", type=int, default=1, show_default=True,
              help="Sequences written at once, in worker processes (same files for any value).")
@click.option("--overwrite", is_flag=True, help="Replace OUT if it exists and is not empty.")
def synth_dataset(out, scenes, paths, frames, test_scenes, size, preset, sensor, frequencies,
                  seed, jobs, overwrite):
    """Write a synthetic dataset: OUT/train, OUT/test (disjoint scene seeds) and OUT/test-edge
    (the test sequences with edge noise), one folder per camera path.

    Example: giga-tof synth-dataset data/dvtof --scenes 5 --paths 10 --frames 250
    """
    require_training_extra("synth-dataset", "moderngl")
    from giga_tof_train.synth import dataset

    preset, profile, noise = _render_settings(preset, sensor, frequencies)
    width, height = dataset.parse_size(size) if size else (None, None)
    dataset.dataset_plan(scenes, paths, frames, seed, test_scenes, preset, width, height, noise,
                         profile)[0][2].resolved()     # validate
    dataset.check_output_folder(out, overwrite)
    total = dataset.dataset_frame_count(scenes, paths, frames, test_scenes)
    start = time.perf_counter()
    with progress_bar(total, "synth-dataset") as bar:
        dataset.write_dataset(out, scenes, paths, frames, seed, test_scenes, preset, width, height,
                              overwrite=overwrite, progress=bar.update, jobs=jobs, noise=noise,
                              sensor=profile)
    elapsed = time.perf_counter() - start
    _report(f"wrote {total} frames to {out} in {elapsed:.1f} s ({total / elapsed:.1f} frames/s)")


# ---------------------------------------------------------------- eval

@click.command("eval")
@click.argument("data", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--method", "-m", "methods", multiple=True, type=click.Choice(METHODS),
              help=f"Repeatable [{' and '.join(BASELINE_METHODS)}].")
@click.option("--model", default=None, help="Model name or file for the model methods "
              f"[{' / '.join(DEFAULT_MODELS.values())}].")
@click.option("--device", default=None, help="OpenCL device (see `giga-tof devices`); not "
              "with --backend torch (the CPU).")
@click.option("--backend", type=click.Choice(BACKENDS), default="opencl", show_default=True)
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the rows as a JSON list.")
@click.option("--figures", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Write depth/error maps and x-t slices of the first sequence and the "
                   "sparsification curves (PNG) here.")
@click.option("--max-frames", type=click.IntRange(min=2), default=None,
              help="Evaluate at most this many frames per sequence (TEPE needs 2).")
@click.option("--unwrap", type=click.Choice(UNWRAP_METHODS), default=None,
              help="Phase unwrapping of the model methods [the engine's: kde].")
@click.option("--min-confidence", type=click.FloatRange(0, 1), default=None,
              help="Validity threshold of the models' depth confidence [the model's calibrated one].")
@click.option("--reference", type=click.Choice(REFERENCES), default=DEFAULT_REFERENCE,
              show_default=True,
              help=f"The reference frame of the GIGA methods ({', '.join(GIGA_METHODS)}): the "
                   "previous frame (streaming), or the frame itself (the stream restarted "
                   "before every frame; giga-tof-st then has no previous output). glrun and "
                   "the baselines use no reference and are unaffected.")
@sensor_options("for frames that store none (checked against those that do)")
@pairs_format_option
def evaluate(data, methods, model, device, backend, json_path, figures, max_frames, unwrap,
             min_confidence, reference, sensor, frequencies, fmt):
    """Table 1 metrics of baselines and models on synthetic data (DATA.md): the release
    columns (MAE, RMSE, AbsRel, delta1, TEPE) over the pixels each method keeps, and the
    equal-coverage columns over every ground-truth-valid pixel: coverage, outliers
    (|error| > 0.3 m), MAE@95 (the 95 % of pixels the method trusts most; '-' when it keeps
    fewer), MAE_valid / RMSE_valid (the pixels it keeps), pooled over all frames; the JSON
    rows add TEPE by ground-truth motion (thirds of the pixels by |flow|).
    DATA: a sequence folder or a split folder (e.g. DATA/test), or your own captures as
    pairs folders (noisy/ and gt/, docs/DATA.md: no flow, so no TEPE). ms/frame is the median
    time per frame of the method alone (no file reading). `--reference self` against the
    default `previous` measures what the previous frame contributes to the GIGA methods.

    Example: giga-tof eval data/dvtof/test -m noisy -m bilateral -m giga-tof --json t1.json
    """
    from giga_tof_train import evaluation

    if backend == "torch":
        torch_backend(device)
    if figures:
        require_training_extra("eval --figures", "matplotlib")
    profile = resolve_sensor(sensor, frequencies)
    sequences = evaluation.read_sequences(
        data, max_frames, None if profile is None else profile.frequencies_hz,
        None if profile is None else profile.max_range_m, fmt)
    options = evaluation.engine_options(unwrap=unwrap, min_confidence=min_confidence)
    chosen = evaluation.open_methods(methods, model, device, backend, options, reference,
                                     None if profile is None else profile.max_range_m)
    try:
        evaluation.warm_up(chosen, sequences)     # the kernels are built before the bar
        with progress_bar(len(sequences), "eval", unit="sequence") as bar:
            result = evaluation.evaluate(sequences, chosen, keep_first=figures is not None,
                                         progress=bar.update,
                                         sensor=None if profile is None else profile.name)
    finally:
        for method in chosen:
            method.close()
    click.echo(evaluation.format_table(result.rows))
    if json_path:
        from giga_tof_cl.io import atomic_write

        json_path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(json_path) as tmp:
            tmp.write_text(json.dumps(result.rows, indent=1) + "\n")
    if figures:
        evaluation.write_figures(figures, result)
        _report(f"figures in {figures}")
