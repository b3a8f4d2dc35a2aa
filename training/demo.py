"""The demo (`giga-tof demo`): the whole product on one short synthetic sequence, end to end.

Renders a held-out synthetic DVToF-like sequence in memory (giga_tof_train.synth; the scene
is the first test scene of the test set in docs/TRAINING.md, never seen in training),
denoises it with three shipped models (glrun-dvtof, giga-tof-dvtof and the default
giga-tof-st-dvtof) on an OpenCL device, scores them with giga_tof_train.evaluation, and writes to OUT:

    exr/frame_00000.exr ...      the default model's output per frame (docs/FORMATS.md:
                                 depth, amplitude, valid, confidence, den.f{k}.I/Q) plus
                                 the ground truth gt.depth, gt.valid
    previews/frame_00000.png ... noisy | denoised | ground truth | error, one colormap, one
                                 depth scale and one error scale for the whole sequence
    xt_slice.png                 x-t slices along the middle row (paper Fig. 6)
    metrics.json, metrics.md     the rows of `giga-tof eval` per method (release and
                                 equal-coverage metrics, ms/frame)

Only the demo's own file names are written, only inside OUT. OUT may be empty, missing,
or an earlier demo's output (rewritten); anything else needs `overwrite`.
"""
from __future__ import annotations

import json
import re
import shutil
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from giga_tof_cl.errors import InputError, ModelFileError
from giga_tof_cl.modelfile import DEFAULT_MODEL, MODELS_DIR

# (method, shipped model) in table order; None: the unfiltered input
DEMO_METHODS = (("noisy", None), ("glrun", "glrun-dvtof"), ("giga-tof", "giga-tof-dvtof"),
                ("giga-tof-st", DEFAULT_MODEL))
# The held-out test set of docs/TRAINING.md (synth-dataset --scenes 3 --test-scenes 2
# --paths 2 --seed 1); the demo shows its first test sequence's scene and camera path.
TEST_SET = {"scenes_n": 3, "paths": 2, "seed": 1, "test_scenes": 2}
MARKER = "metrics.json"  # an OUT holding this is an earlier demo's output


def demo_spec(frames: int, width: int, height: int, seed: int | None):
    """The SequenceSpec of the demo: the first test sequence of TEST_SET with `frames`
    frames at width x height; `seed` (if given) replaces its noise and camera-path seeds
    (the scene stays the held-out one)."""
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
    if not (out / MARKER).is_file():
        return
    for sub, suffix in (("exr", "exr"), ("previews", "png")):
        folder = out / sub
        if folder.is_dir():
            for p in folder.iterdir():
                if p.is_file() and re.fullmatch(rf"frame_\d{{5}}\.{suffix}", p.name):
                    p.unlink()


def run_demo(out: Path, frames: int, width: int, height: int, seed: int | None = None,
             device=None, model_dir: Path | None = None, overwrite: bool = False,
             engine_options=None, on_frame=None) -> dict:
    """Render, denoise, score and write everything (module docstring) -> the summary that
    metrics.json holds. `engine_options` go to both Engines; on_frame() is called after
    every frame (progress). A run that fails or is interrupted removes what it made: the
    folders it created, or what it wrote into an OUT that was empty (a half demo without
    its marker would make the next run refuse the folder)."""
    out = Path(out)
    created = next((f for f in reversed([out, *out.parents][:-1])
                    if not f.exists() and not f.is_symlink()), None)
    was_empty = out.is_dir() and not any(out.iterdir())
    try:
        return _run_demo(out, frames, width, height, seed, device, model_dir, overwrite,
                         engine_options, on_frame)
    except BaseException:
        if created is not None:
            shutil.rmtree(created, ignore_errors=True)
        elif was_empty:
            for entry in out.iterdir():
                if entry.is_dir() and not entry.is_symlink():
                    shutil.rmtree(entry, ignore_errors=True)
                else:
                    entry.unlink(missing_ok=True)
        raise


def _run_demo(out: Path, frames, width, height, seed, device, model_dir, overwrite,
              engine_options, on_frame) -> dict:
    from giga_tof_train import evaluation, figures
    from giga_tof_train.synth import dataset

    from giga_tof_cl import io

    start = time.perf_counter()
    models = demo_models(model_dir)
    check_out(out, overwrite)
    spec = demo_spec(frames, width, height, seed)
    names = {m: (name or m) for m, name in DEMO_METHODS}
    best = names[DEMO_METHODS[-1][0]]           # the default model: its EXRs and previews
    methods = [evaluation.baseline_method("noisy")]
    try:
        for method, path in models.items():
            engine = evaluation.open_engine(path, device, engine_options=engine_options)
            methods.append(evaluation.engine_method(names[method], engine, names[method]))
            if engine.architecture != method:
                raise ModelFileError(f"{path} is a {engine.architecture} model, the demo "
                                     f"expects {method} there")
        device_name = engine.rt.device.name.strip()
        remove_earlier_frames(out)
        (out / "exr").mkdir(parents=True, exist_ok=True)
        (out / "previews").mkdir(exist_ok=True)

        def write_frame(_, t, frame, outputs):
            io.write_result_exr(out / "exr" / dataset.frame_name(t), outputs[best],
                                frame.frequencies_hz,
                                extra={k: frame.channels[k] for k in ("gt.depth", "gt.valid")})
            if on_frame is not None:
                on_frame()

        sequence = evaluation.Sequence(f"scene {spec.scene_seed}", dataset.generate_frames(spec))
        result = evaluation.evaluate([sequence], methods, keep_first=True, on_frame=write_frame)
    finally:
        for m in methods:
            m.close()

    # previews: one depth scale (the sequence's ground truth) and one error scale for all frames
    gt, depth = result.first.gt, result.first.depth
    depth_range = figures.depth_range(gt)
    errors = np.where((gt > 0.01) & (depth["noisy"] > 0), np.abs(depth["noisy"] - gt), np.nan)
    max_error = max(float(np.nanpercentile(errors, 95)) if np.isfinite(errors).any() else 0.1, 0.01)
    for t in range(len(gt)):
        err = np.where((gt[t] > 0.01) & (depth[best][t] > 0), np.abs(depth[best][t] - gt[t]), np.nan)
        figures.preview_strip([("noisy", depth["noisy"][t], "depth"), (best, depth[best][t], "depth"),
                               ("ground truth", gt[t], "depth"), (f"|error| {best}", err, "error")],
                              out / "previews" / f"frame_{t:05d}.png", depth_range, max_error)
    row = height // 2
    figures.xt_slice_figure(gt, depth, row, out / "xt_slice.png", title=f"x-t slice at row {row}")

    summary = {
        "sequence": {"preset": spec.preset, "width": spec.width, "height": spec.height,
                     "frames": frames, "scene": spec.scene, "scene_seed": spec.scene_seed,
                     "path_seed": spec.path_seed, "seed": spec.seed},
        "device": device_name,
        "methods": result.rows,
        "outputs": {"exr": str(out / "exr"), "previews": str(out / "previews"),
                    "xt_slice": str(out / "xt_slice.png"), "metrics_json": str(out / MARKER),
                    "metrics_md": str(out / "metrics.md")},
        "wall_s": round(time.perf_counter() - start, 2),
    }
    with io.atomic_write(out / "metrics.md") as tmp:
        tmp.write_text(metrics_markdown(summary))
    with io.atomic_write(out / MARKER) as tmp:
        tmp.write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def metrics_markdown(summary: dict) -> str:
    from giga_tof_train.evaluation import markdown_table

    seq = summary["sequence"]
    title = (f"# giga-tof demo: {seq['frames']} frames {seq['width']}x{seq['height']} "
             f"({seq['preset']}, held-out scene {seq['scene_seed']}) on {summary['device']}")
    return "\n".join([
        title, "", markdown_table(summary["methods"]), "",
        ("Release metrics (MAE ... TEPE) as defined in DATA.md, over the pixels each method "
         "keeps; coverage, outliers (|error| > 0.3 m), MAE@95 (the 95 % of ground-truth-valid "
         "pixels each method trusts most) and the valid-pixel MAE/RMSE pool every pixel of the "
         "sequence (giga_tof_train.metrics). ms/frame is the median time of the method alone "
         "(sensor I/Q in, depth out)."), ""])
