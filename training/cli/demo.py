"""`giga-tof demo`: the whole product on one short synthetic sequence, end to end.

Renders a held-out synthetic DVToF-like sequence in memory (giga_tof_train.synth; the scene
is the first test scene of the test set in docs/TRAINING.md, never seen in training),
denoises it with the two shipped models (glrun-dvtof and the default giga-tof-dvtof) on
the default OpenCL device, and writes to OUT:

    exr/frame_00000.exr ...      the default model's output per frame (docs/FORMATS.md:
                                 depth, amplitude, valid, confidence, den.f{k}.I/Q) plus
                                 the ground truth gt.depth, gt.valid
    previews/frame_00000.png ... noisy | denoised | ground truth | error, one colormap, one
                                 depth scale and one error scale for the whole sequence
    xt_slice.png                 x-t slices along the middle row (paper Fig. 6)
    metrics.json, metrics.md     MAE, RMSE, AbsRel, delta1, TEPE, ms/frame per method
                                 (DATA.md definitions; the same rows as `giga-tof eval`)

Only the demo's own file names are written, only inside OUT. OUT may be empty, missing,
or an earlier demo's output (rewritten); anything else needs --overwrite.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import click
import numpy as np

from giga_tof_cl.errors import InputError, ModelFileError
from giga_tof_cl.modelfile import DEFAULT_MODEL, MODELS_DIR

# (method, shipped model) in table order; None: the unfiltered input
DEMO_METHODS = (("noisy", None), ("glrun", "glrun-dvtof"), ("giga-tof", DEFAULT_MODEL))
# The held-out test set of docs/TRAINING.md (synth-dataset --scenes 3 --test-scenes 2
# --paths 2 --seed 1); the demo shows its first test sequence's scene and camera path.
TEST_SET = {"scenes_n": 3, "paths": 2, "seed": 1, "test_scenes": 2}
MARKER = "metrics.json"  # an OUT holding this is an earlier demo's output


def demo_spec(frames: int, width: int, height: int, seed: int | None):
    """The SequenceSpec of the demo: the first test sequence of TEST_SET with `frames`
    frames at width x height; `seed` (if given) replaces its noise and camera-path seeds
    (the scene stays the held-out one)."""
    from dataclasses import replace

    from giga_tof_train.synth import dataset

    plan = dataset.dataset_plan(frames=frames, preset="dvtof", width=width, height=height,
                                **TEST_SET)
    spec = next(s for split, _, s in plan if split == "test")
    if seed is not None:
        spec = replace(spec, seed=seed, path_seed=seed)
    return spec.resolved()


def demo_models(model_dir: Path | None) -> dict:
    """method -> model file of the shipped models (or of `model_dir`, for tests); one clear
    error naming the first missing file."""
    folder = model_dir or MODELS_DIR
    paths = {}
    for method, name in DEMO_METHODS:
        if name is None:
            continue
        path = Path(folder) / f"{name}.safetensors"
        if not path.is_file():
            raise ModelFileError(f"the demo needs the model {name}, and {path} is missing "
                                 f"(reinstall giga-tof-cl, or train it: docs/TRAINING.md)")
        paths[method] = path
    return paths


def check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise InputError(f"{out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / MARKER).is_file() and not overwrite:
        raise InputError(f"{out} exists, is not empty and is not an earlier demo's output "
                         f"(pass --overwrite to write the demo's files into it anyway)")


def remove_earlier_frames(out: Path) -> None:
    """An earlier demo's per-frame files (it may have had more frames): only in a folder
    holding the demo's marker, only the demo's own file names."""
    import re

    if not (out / MARKER).is_file():
        return
    for sub, suffix in (("exr", "exr"), ("previews", "png")):
        folder = out / sub
        if folder.is_dir():
            for p in folder.iterdir():
                if p.is_file() and re.fullmatch(rf"frame_\d{{5}}\.{suffix}", p.name):
                    p.unlink()


def parse_size(text: str) -> tuple[int, int]:
    from giga_tof_train.synth.dataset import parse_size as parse

    return parse(text)


@click.command("demo")
@click.option("--out", "-o", "out", default="demo-out", show_default=True,
              type=click.Path(file_okay=False, path_type=Path), help="Output folder.")
@click.option("--frames", "-n", default=30, show_default=True, type=click.IntRange(2, 300),
              help="Frames in the sequence.")
@click.option("--device", "-d", default=None, help="OpenCL device: 'P:D' or a name substring.")
@click.option("--size", default="320x240", show_default=True, help="Frame size WxH.")
@click.option("--seed", type=int, default=None,
              help="Noise and camera-path seed [the test sequence's own].")
@click.option("--json", "as_json", is_flag=True, help="Print the metrics as JSON instead of a table.")
@click.option("--overwrite", is_flag=True, help="Write into an OUT that holds other files.")
@click.option("--model-dir", hidden=True, type=click.Path(file_okay=False, path_type=Path),
              envvar="GIGA_TOF_DEMO_MODEL_DIR",
              help="Folder with glrun-dvtof / giga-tof-dvtof .safetensors (tests).")
def demo(out, frames, device, size, seed, as_json, overwrite, model_dir):
    """Render a short held-out synthetic sequence, denoise it with the shipped models, and
    write depth EXRs, PNG previews, an x-t slice and a metrics table.

    Example: giga-tof demo --out demo-out --frames 30
    """
    from giga_tof_train import baselines, figures, metrics
    from giga_tof_train.synth import dataset
    from tqdm import tqdm

    from giga_tof_cl import io
    from giga_tof_cl.cli import is_quiet
    from giga_tof_train.cli.data import JSON_KEYS, _print_table
    from giga_tof_cl.cli.denoise import result_channels
    from giga_tof_cl.engine import Engine

    start = time.perf_counter()
    width, height = parse_size(size)
    models = demo_models(model_dir)
    check_out(out, overwrite)
    spec = demo_spec(frames, width, height, seed)
    engines = {}
    try:
        for method, path in models.items():
            engines[method] = Engine(path, device=device)
            if engines[method].architecture != method:
                raise ModelFileError(f"{path} is a {engines[method].architecture} model, "
                                     f"the demo expects {method} there")
        remove_earlier_frames(out)
        (out / "exr").mkdir(parents=True, exist_ok=True)
        (out / "previews").mkdir(exist_ok=True)
        methods = [m for m, _ in DEMO_METHODS]
        preds = {m: [] for m in methods}
        times = {m: [] for m in methods}
        gts, flows, occluded = [], [], []
        quiet = is_quiet() or as_json
        bar = tqdm(total=frames, unit="frame", desc="demo", disable=quiet, leave=False)
        for t, fr in enumerate(dataset.generate_frames(spec)):
            gts.append(fr.channels["gt.depth"])
            flows.append(np.stack([fr.channels["gt.flow.u"], fr.channels["gt.flow.v"]]))
            occluded.append(fr.channels["gt.occluded"] > 0.5)
            t0 = time.perf_counter()
            preds["noisy"].append(baselines.noisy_depth(fr.iq, fr.frequencies_hz))
            times["noisy"].append(time.perf_counter() - t0)
            for method, engine in engines.items():
                t0 = time.perf_counter()
                result = engine.denoise(fr)
                times[method].append(time.perf_counter() - t0)
                preds[method].append(result["depth"])
            channels = result_channels(result)  # the default model's (last in DEMO_METHODS)
            channels.update({"gt.depth": fr.channels["gt.depth"], "gt.valid": fr.channels["gt.valid"]})
            io.write_exr(out / "exr" / dataset.frame_name(t), channels,
                         attrs={io.FREQUENCIES_ATTR: io._format_frequencies(fr.frequencies_hz)})
            bar.update(1)
        bar.close()
    finally:
        for engine in engines.values():
            engine.close()
    device_name = next(iter(engines.values())).rt.device.name.strip()

    names = {m: (name or m) for m, name in DEMO_METHODS}
    rows = []
    for method in methods:
        avg = metrics.average(metrics.sequence_frame_metrics(preds[method], gts, flows, occluded))
        row = {"method": names[method], "model": names[method] if method in models else None,
               "frames": frames, **{k: avg[k] for k in ("MAE", "RMSE", "AbsRel", "delta1", "TEPE")},
               "ms_per_frame": float(np.median(times[method]) * 1000)}
        assert tuple(row) == JSON_KEYS
        rows.append((row, avg["TEPE_nocc"]))

    # previews: one depth scale (the sequence's ground truth) and one error scale for all frames
    best = methods[-1]
    gt_all = np.stack(gts)
    depth_range = figures._depth_range(gt_all)
    errors = np.where((gt_all > 0.01) & (np.stack(preds["noisy"]) > 0),
                      np.abs(np.stack(preds["noisy"]) - gt_all), np.nan)
    max_error = max(float(np.nanpercentile(errors, 95)) if np.isfinite(errors).any() else 0.1, 0.01)
    for t in range(frames):
        valid = gts[t] > 0.01
        err = np.where(valid & (preds[best][t] > 0), np.abs(preds[best][t] - gts[t]), np.nan)
        figures.preview_strip([("noisy", preds["noisy"][t], "depth"),
                               (names[best], preds[best][t], "depth"),
                               ("ground truth", gts[t], "depth"),
                               (f"|error| {names[best]}", err, "error")],
                              out / "previews" / f"frame_{t:05d}.png", depth_range, max_error)
    row_y = height // 2
    figures.xt_slice_figure(gt_all, {names[m]: np.stack(preds[m]) for m in methods}, row_y,
                            out / "xt_slice.png", title=f"x-t slice at row {row_y}")

    summary = {
        "sequence": {"preset": spec.preset, "width": spec.width, "height": spec.height,
                     "frames": frames, "scene": spec.scene, "scene_seed": spec.scene_seed,
                     "path_seed": spec.path_seed, "seed": spec.seed},
        "device": device_name,
        "methods": [r for r, _ in rows],
        "outputs": {"exr": str(out / "exr"), "previews": str(out / "previews"),
                    "xt_slice": str(out / "xt_slice.png"), "metrics_json": str(out / MARKER),
                    "metrics_md": str(out / "metrics.md")},
        "wall_s": round(time.perf_counter() - start, 2),
    }
    with io.atomic_write(out / "metrics.md") as tmp:
        tmp.write_text(metrics_markdown(summary))
    with io.atomic_write(out / MARKER) as tmp:
        tmp.write_text(json.dumps(summary, indent=1) + "\n")
    if as_json:
        click.echo(json.dumps(summary, indent=1))
        return
    if is_quiet():
        return
    click.echo(f"{frames} frames {spec.width}x{spec.height} (dvtof, held-out scene "
               f"{spec.scene_seed}) on {device_name}:")
    _print_table(rows)
    click.echo(f"\ndepth EXRs      {out / 'exr'}/frame_*.exr\n"
               f"previews        {out / 'previews'}/frame_*.png (noisy | {names[best]} | "
               f"ground truth | error)\n"
               f"x-t slice       {out / 'xt_slice.png'}\n"
               f"metrics         {out / 'metrics.md'}, {out / MARKER}\n"
               f"done in {summary['wall_s']:.1f} s")


def metrics_markdown(summary: dict) -> str:
    seq = summary["sequence"]
    title = (f"# giga-tof demo: {seq['frames']} frames {seq['width']}x{seq['height']} "
             f"({seq['preset']}, held-out scene {seq['scene_seed']}) on {summary['device']}")
    lines = [title, "",
             "| method | MAE (m) | RMSE (m) | AbsRel | delta1 | TEPE (m) | ms/frame |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for r in summary["methods"]:
        lines.append(f"| {r['method']} | {r['MAE']:.4f} | {r['RMSE']:.4f} | {r['AbsRel']:.4f} | "
                     f"{r['delta1']:.4f} | {r['TEPE']:.4f} | {r['ms_per_frame']:.1f} |")
    lines += ["", ("Metrics as defined in DATA.md (the GIGA-ToF release's); ms/frame is the "
                   "median time of the method alone (sensor I/Q in, depth out).")]
    return "\n".join(lines) + "\n"
