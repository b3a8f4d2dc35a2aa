"""`giga-tof denoise INPUT -o OUTDIR`: run the engine (or the torch reference) on a frame
file or a folder sequence.

Inputs and outputs:
- `.npy` of shape (2, H, W) or (F, 2, H, W): network-space I/Q; the network-space result
  goes to OUTDIR/<same name>.npy (for exact comparisons between backends).
- `.exr`, `.npz`, FLAT raw (no suffix, .raw, .bin): a sensor-space frame; the result is
  OUTDIR/<stem>.exr with channels depth (radial m), amplitude, valid (0/1), confidence and
  den.f{k}.I / den.f{k}.Q (denoised sensor-space I/Q), header attribute frequencies_hz.
- a folder: one stream of frames in natural order (all .npy, or all sensor-space frames).

Outputs are written atomically (temp file + rename). An existing output is an error unless
--overwrite (write again) or --resume (keep it and skip the frame; the stream is primed
with the frame before the first one processed, so the results equal an uninterrupted run).
"""
from __future__ import annotations

import contextlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import click
import numpy as np

from giga_tof_cl.cli import torch_backend
from giga_tof_cl.errors import InputError

NETWORK_SUFFIX = ".npy"


def make_engine(backend: str, model, device):
    if backend == "torch":
        torch_backend(device)
        from giga_tof_train.torch_engine import TorchEngine

        return TorchEngine(model)
    from giga_tof_cl.engine import Engine
    return Engine(model, device=device)


def input_files(path: Path) -> list[Path]:
    from giga_tof_cl.io import FLAT_EXTENSIONS, FRAME_EXTENSIONS, list_sequence

    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    if path.is_dir():
        files = list_sequence(path, tuple(FRAME_EXTENSIONS) + tuple(FLAT_EXTENSIONS))
    else:
        files = [path]
    kinds = {f.suffix.lower() == NETWORK_SUFFIX for f in files}
    if len(kinds) > 1:
        raise InputError(f"{path}: mixes network-space .npy frames with sensor-space frames; "
                         f"one stream must be one kind")
    return files


def output_path(outdir: Path, src: Path) -> Path:
    if src.suffix.lower() == NETWORK_SUFFIX:
        return outdir / src.name
    return outdir / f"{src.stem if src.suffix else src.name}.exr"


def read_input(path: Path, flat_dtype: str):
    """-> network-space array (F, 2, H, W) / (2, H, W), or a sensor-space Frame."""
    from giga_tof_cl import io

    if path.suffix.lower() == NETWORK_SUFFIX:
        return io.read_npy(path)
    return io.read_frame(path, flat_dtype=flat_dtype)


def run_engine(engine, data):
    """A network-space array -> its denoised array; a sensor-space Frame -> Engine.denoise's
    result dict."""
    return engine.denoise_iq(data) if isinstance(data, np.ndarray) else engine.denoise(data)


def write_result(result, data, dst: Path) -> None:
    from giga_tof_cl import io

    if isinstance(data, np.ndarray):
        io.write_npy(dst, result)
        return
    io.write_exr(dst, result_channels(result), attrs={io.FREQUENCIES_ATTR: ",".join(
        repr(float(f)) for f in data.frequencies_hz)})


@contextlib.contextmanager
def naming(path: Path):
    """Prefix an InputError's message with the frame file it is about."""
    try:
        yield
    except InputError as e:
        message = str(e)
        if not message.startswith(str(path)):
            message = f"{path}: {message}"
        raise InputError(message) from None


def result_channels(result: dict) -> dict:
    """Engine.denoise's result -> the output EXR's channels (docs/FORMATS.md): depth,
    amplitude, valid (0/1), confidence, den.f{k}.I / den.f{k}.Q."""
    channels = {"depth": result["depth"], "amplitude": result["amplitude"],
                "valid": result["valid"].astype(np.float32), "confidence": result["confidence"]}
    for k in range(result["iq"].shape[0]):
        channels[f"den.f{k}.I"] = result["iq"][k, 0]
        channels[f"den.f{k}.Q"] = result["iq"][k, 1]
    return channels


@click.command()
@click.argument("input_path", metavar="INPUT", type=click.Path(path_type=Path))
@click.option("-o", "--output", "outdir", required=True, type=click.Path(path_type=Path),
              help="Output folder (created if missing).")
@click.option("--model", "-m", default=None, help="Model file or shipped name (default: giga-tof-dvtof).")
@click.option("--device", "-d", default=None, help="OpenCL device: 'P:D' or a name substring.")
@click.option("--backend", type=click.Choice(["opencl", "torch"]), default="opencl",
              show_default=True, help="The engine, or the torch reference on the same model.")
@click.option("--resume", is_flag=True, help="Skip frames whose output exists.")
@click.option("--overwrite", is_flag=True, help="Replace existing outputs.")
@click.option("--flat-dtype", type=click.Choice(["float32", "int32"]), default="float32",
              show_default=True, help="Sample type of FLAT raw files.")
def denoise(input_path, outdir, model, device, backend, resume, overwrite, flat_dtype):
    """Denoise a ToF frame or a folder sequence (one stream, natural order).

    Example: giga-tof denoise scans/ -o denoised/ --model giga-tof-dvtof
    """
    from tqdm import tqdm

    from giga_tof_cl.cli import is_quiet

    if resume and overwrite:
        raise InputError("--resume and --overwrite exclude each other")
    files = input_files(input_path)
    outputs = [output_path(outdir, f) for f in files]
    seen = {}
    inputs = {f.resolve() for f in files}
    for src, dst in zip(files, outputs):   # a.exr and a.npz would both write a.exr
        if dst.resolve() in inputs:
            raise InputError(f"{dst} is an input; write the output to another folder")
        if dst in seen:
            raise InputError(f"{seen[dst].name} and {src.name} would both be written to "
                             f"{dst}; rename one")
        seen[dst] = src
    exists = [o.exists() for o in outputs]
    if any(exists) and not (resume or overwrite):
        first = outputs[exists.index(True)]
        raise InputError(f"{first} exists (and {sum(exists) - 1} more); pass --resume to skip "
                         f"done frames or --overwrite to replace them")
    todo = [i for i, e in enumerate(exists) if overwrite or not e]
    if not todo:
        if not is_quiet():
            click.echo(f"nothing to do: all {len(files)} outputs exist in {outdir}")
        return
    outdir.mkdir(parents=True, exist_ok=True)
    engine = make_engine(backend, model, device)
    # One I/O thread reads frame n + 1 and writes frame n - 1's result while the device
    # denoises frame n (the main thread then waits in OpenCL, GIL released; a second I/O
    # thread measured no faster on 2 cores). Every result is written, in order, before an
    # error of a later frame is raised.
    io_thread = ThreadPoolExecutor(max_workers=1)
    try:
        previous, writing = None, None
        reading = io_thread.submit(read_input, files[todo[0]], flat_dtype)
        bar = tqdm(todo, unit="frame", disable=is_quiet() or len(todo) < 2)
        for n, i in enumerate(bar):
            if engine.streaming and i > 0 and previous != i - 1:
                # resuming mid-stream: the reference of frame i is frame i - 1's input
                engine.reset()
                with naming(files[i - 1]):
                    run_engine(engine, read_input(files[i - 1], flat_dtype))
            bar.set_postfix_str(files[i].name)
            with naming(files[i]):
                data = reading.result()
            if n + 1 < len(todo):
                reading = io_thread.submit(read_input, files[todo[n + 1]], flat_dtype)
            with naming(files[i]):
                result = run_engine(engine, data)
            if writing is not None:
                writing.result()
            writing = io_thread.submit(write_result, result, data, outputs[i])
            previous = i
        writing.result()
    finally:
        io_thread.shutdown(wait=True)    # queued writes finish (a queued read is harmless)
        engine.close()
    if not is_quiet():
        click.echo(f"wrote {len(todo)} frame(s) to {outdir}")
