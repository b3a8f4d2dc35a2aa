"""Data commands: `synth` (one synthetic sequence), `synth-dataset` (train/test splits) and
`eval` (Table 1-style metrics of baselines and models on synthetic data).

The generator and the metrics live in giga_tof_train (torch-free); they are imported inside
the commands so that the engine's CLI starts without moderngl or matplotlib.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import click
import numpy as np

from giga_tof_cl.cli import torch_backend
from giga_tof_cl.errors import InputError

BASELINES = ("noisy", "bilateral")
MODEL_METHODS = ("glrun", "giga-tof", "giga-tof-paper")
METHODS = BASELINES + MODEL_METHODS
JSON_KEYS = ("method", "model", "frames", "MAE", "RMSE", "AbsRel", "delta1", "TEPE", "ms_per_frame")


def _progress(total, desc, unit="frame"):
    from tqdm import tqdm

    from giga_tof_cl.cli import is_quiet

    return tqdm(total=total, desc=desc, unit=unit, disable=is_quiet(), leave=False)


def _report(line):
    from giga_tof_cl.cli import is_quiet

    if not is_quiet():
        click.echo(line)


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
    _report(f"wrote {frames} frames {spec.width}x{spec.height} ({preset}) to {out} "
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
@click.option("--jobs", "-j", type=int, default=1, show_default=True,
              help="Sequences written at once, in worker processes (same files for any value).")
@click.option("--overwrite", is_flag=True, help="Replace OUT if it exists and is not empty.")
def synth_dataset(out, scenes, paths, frames, test_scenes, size, preset, seed, jobs, overwrite):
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
                              overwrite=overwrite, progress=bar.update, jobs=jobs)
    elapsed = time.perf_counter() - start
    _report(f"wrote {total} frames to {out} in {elapsed:.1f} s ({total / elapsed:.1f} frames/s)")


# ---------------------------------------------------------------- eval

DEFAULT_MODELS = {"glrun": "glrun-dvtof", "giga-tof": "giga-tof-dvtof",
                  "giga-tof-paper": "giga-tof-paper-dvtof"}


def _predictor(method, model, device, backend):
    """-> (predict(frame) -> depth, reset(), close(), model name or None)."""
    from giga_tof_train import baselines

    if method in baselines.BASELINES:
        fn = baselines.BASELINES[method]
        return (lambda fr: fn(fr.iq, fr.frequencies_hz)), (lambda: None), (lambda: None), None
    model = model or DEFAULT_MODELS[method]
    if backend == "torch":  # the torch reference behind the Engine's interface (CPU)
        torch_backend(device)
        from giga_tof_train.torch_engine import TorchEngine

        engine = TorchEngine(model)
    else:
        from giga_tof_cl import Engine

        engine = Engine(model, device)
    arch = engine.architecture
    if arch != method:
        raise InputError(f"model {model} is a {arch} model, not {method}")
    return (lambda fr: engine.denoise(fr)["depth"]), engine.reset, engine.close, str(model)


@click.command("eval")
@click.argument("data", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--method", "-m", "methods", multiple=True, type=click.Choice(METHODS),
              help="Repeatable [noisy and bilateral].")
@click.option("--model", default=None, help="Model name or file for the model methods "
              "[glrun-dvtof / giga-tof-dvtof / giga-tof-paper-dvtof].")
@click.option("--device", default=None, help="OpenCL device (see `giga-tof devices`); not "
              "with --backend torch (the CPU).")
@click.option("--backend", type=click.Choice(["opencl", "torch"]), default="opencl", show_default=True)
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the rows as a JSON list.")
@click.option("--figures", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Write depth/error maps and x-t slices (PNG) of the first sequence here.")
@click.option("--max-frames", type=int, default=None, help="Evaluate at most this many frames per sequence.")
def evaluate(data, methods, model, device, backend, json_path, figures, max_frames):
    """Table 1 metrics (MAE, RMSE, AbsRel, delta1, TEPE; DATA.md) of baselines and models on
    synthetic data. DATA: a sequence folder or a split folder (e.g. DATA/test).
    ms_per_frame is the median time per frame of the method alone (no file reading).

    Example: giga-tof eval data/dvtof/test -m noisy -m bilateral -m giga-tof --json t1.json
    """
    from giga_tof_train import metrics
    from giga_tof_train.synth.dataset import DATASET_MANIFEST, find_sequences, load_sequence

    if (data / DATASET_MANIFEST).is_file():
        raise InputError(f"{data} is a dataset root: pass one split, e.g. {data / 'test'} or "
                         f"{data / 'test-edge'}")
    if max_frames is not None and max_frames < 2:
        raise InputError(f"--max-frames must be at least 2 (TEPE needs a predecessor), got {max_frames}")
    methods = tuple(dict.fromkeys(methods or BASELINES))
    model_methods = [m for m in methods if m in MODEL_METHODS]
    if model and len(model_methods) != 1:
        raise InputError("--model needs exactly one model method (--method glrun|giga-tof|giga-tof-paper)")
    seqs = find_sequences(data)
    predictors = {m: _predictor(m, model, device, backend) for m in methods}
    rows = {m: [] for m in methods}
    times = {m: [] for m in methods}
    first = None  # the first sequence's depths, for the figures
    try:
        with _progress(len(seqs), "eval", unit="sequence") as bar:
            for s_idx, seq in enumerate(seqs):
                if max_frames:
                    frames, _ = _load_prefix(load_sequence, seq, max_frames)
                else:
                    frames, _ = load_sequence(seq)
                gts = [f.channels["gt.depth"] for f in frames]
                flows = [np.stack([f.channels["gt.flow.u"], f.channels["gt.flow.v"]]) for f in frames]
                occluded = [f.channels["gt.occluded"] > 0.5 for f in frames]
                keep = {}
                for m in methods:
                    predict, reset, _, _ = predictors[m]
                    reset()
                    preds = []
                    for fr in frames:
                        t0 = time.perf_counter()
                        preds.append(predict(fr))
                        times[m].append(time.perf_counter() - t0)
                    rows[m] += metrics.sequence_frame_metrics(preds, gts, flows, occluded)
                    if s_idx == 0:
                        keep[m] = np.stack(preds)
                if s_idx == 0:
                    first = (seq, np.stack(gts), keep)
                bar.update(1)
    finally:
        for _, _, close, _ in predictors.values():
            close()
    table = []
    for m in methods:
        avg = metrics.average(rows[m])
        row = {"method": m, "model": predictors[m][3], "frames": len(rows[m]),
               **{k: avg[k] for k in ("MAE", "RMSE", "AbsRel", "delta1", "TEPE")},
               "ms_per_frame": float(np.median(times[m]) * 1000)}
        table.append((row, avg["TEPE_nocc"]))
    _print_table(table)
    if json_path:
        from giga_tof_cl.io import atomic_write

        json_path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(json_path) as tmp:
            tmp.write_text(json.dumps([r for r, _ in table], indent=1) + "\n")
    if figures:
        _write_figures(figures, *first)


def _load_prefix(load_sequence, seq, n):
    from giga_tof_train.synth.dataset import read_manifest

    count = len(read_manifest(seq)["frames"])
    return load_sequence(seq, range(min(n, count)))


def _print_table(table):
    head = f"{'method':<16}{'frames':>7}{'MAE':>9}{'RMSE':>9}{'AbsRel':>9}{'delta1':>9}{'TEPE':>9}" \
           f"{'TEPE_nocc':>11}{'ms/frame':>10}  model"
    click.echo(head)
    for r, nocc in table:
        click.echo(f"{r['method']:<16}{r['frames']:>7}{r['MAE']:>9.4f}{r['RMSE']:>9.4f}"
                   f"{r['AbsRel']:>9.4f}{r['delta1']:>9.4f}{r['TEPE']:>9.4f}{nocc:>11.4f}"
                   f"{r['ms_per_frame']:>10.1f}  {r['model'] or '-'}")


def _write_figures(folder, seq, gt, preds):
    from giga_tof_train import figures

    t = len(gt) // 2
    row = gt.shape[1] // 2
    figures.depth_error_figure(gt[t], {m: p[t] for m, p in preds.items()},
                               folder / f"{seq.name}_frame{t:05d}.png", title=f"{seq.name} frame {t}")
    figures.xt_slice_figure(gt, preds, row, folder / f"{seq.name}_xt_row{row}.png",
                            title=f"{seq.name}: x-t slice at row {row}")
    click.echo(f"figures in {folder}")
