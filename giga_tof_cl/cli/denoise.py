"""`giga-tof denoise INPUT -o OUTDIR`: run the engine (or the torch reference) on a frame
file or a folder sequence.

Inputs and outputs:
- `.npy` of shape (2, H, W) or (F, 2, H, W): network-space I/Q; the network-space result
  goes to OUTDIR/<same name>.npy (for exact comparisons between backends).
- `.exr`, `.npz`, FLAT raw (no suffix, .raw, .bin): a sensor-space frame; the result is
  OUTDIR/<stem>.exr with channels depth (radial m), amplitude, valid (0/1), confidence and
  den.f{k}.I / den.f{k}.Q (denoised sensor-space I/Q), header attribute frequencies_hz
  (giga_tof_cl.io.write_result_exr), and the model and settings that made it.
- a folder: one stream of frames in natural order (all .npy, or all sensor-space frames).

Outputs are written atomically (temp file + rename). An existing output is an error unless
--overwrite (write again) or --resume (keep it and skip the frame; the stream is primed
with the frame before the first one processed, so the results equal an uninterrupted run).

The output folder holds two files of its own: `.giga-tof-denoise.lock`, while a run writes
there (a second run into the same folder refuses; a lock left by a killed run is taken
over), and `.giga-tof-denoise.jsonl`, one line per output written: its name, size,
SHA-256, the model's SHA-256 and the settings. --resume skips only an output that matches
its line and this run's model and settings, and writes the others again. SIGTERM and
SIGHUP end a run like Ctrl-C (exit 143 and 129; 130 for SIGINT): finished outputs stay,
no temporary file does. Temporary files that a killed run left are removed at the start,
and a run that fails before writing anything removes the output folder it created.
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import click
import numpy as np

from giga_tof_cl import io, sensors, writers
from giga_tof_cl.cli import is_quiet, torch_backend
from giga_tof_cl.cli.options import format_option, frames_of_folder, resolve_sensor, sensor_options
from giga_tof_cl.errors import InputError, OutputError, signals_as_exceptions

NETWORK_SUFFIX = ".npy"
LOCK_NAME = ".giga-tof-denoise.lock"
RECORD_NAME = ".giga-tof-denoise.jsonl"
RECORD_ATTR = "giga_tof_denoise"       # result EXR header: the model and settings


def make_engine(backend: str, model, device, unwrap: str = "kde", min_confidence=None):
    if backend == "torch":
        torch_backend(device)
        from giga_tof_train.torch_engine import TorchEngine

        return TorchEngine(model, unwrap=unwrap, min_confidence=min_confidence)
    from giga_tof_cl.engine import Engine
    return Engine(model, device=device, unwrap=unwrap, min_confidence=min_confidence)


def is_network(path: Path, fmt=None) -> bool:
    """A .npy file is network-space I/Q unless a frame format is named (--format)."""
    return fmt is None and path.suffix.lower() == NETWORK_SUFFIX


def input_files(path: Path, fmt=None) -> list[Path]:
    """The frames of INPUT: the file, or a folder's frame files in natural order. Without
    --format, files of a folder without a frame suffix (a README) are skipped, with a note."""
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    if path.is_dir():
        files = frames_of_folder(path, fmt)
    else:
        files = [path]
    kinds = {is_network(f, fmt) for f in files}
    if len(kinds) > 1:
        raise InputError(f"{path}: mixes network-space .npy frames with sensor-space frames; "
                         f"one stream must be one kind")
    return files


def output_path(outdir: Path, src: Path, fmt=None, formats=("exr",)) -> Path:
    """The output the run record trusts: network space .npy, else the frame's last output
    in writers.WRITE_ORDER (the EXR where one is written)."""
    if is_network(src, fmt):
        return outdir / src.name
    return outdir / f"{src.stem if src.suffix else src.name}{writers.SUFFIXES[formats[-1]]}"


def frame_output_paths(dst: Path, formats) -> dict:
    """{format: path} of a frame's outputs, from its recorded output `dst`."""
    stem = dst.name[:-len(writers.SUFFIXES[formats[-1]])]
    return {f: dst.with_name(stem + writers.SUFFIXES[f]) for f in formats}


def read_input(path: Path, settings: dict):
    """-> network-space array (F, 2, H, W) / (2, H, W), or a sensor-space Frame (with the
    frequencies of --sensor/--frequencies where the file stores none)."""
    fmt = settings.get("format")
    if is_network(path, fmt):
        return io.read_npy(path)
    return io.read_frame(path, settings.get("frequencies_hz"), flat_dtype=settings["flat_dtype"],
                         fmt=fmt)


def frame_shape(data) -> tuple | None:
    """(frequencies, H, W) of a network-space array or a sensor-space Frame; None for an
    array of another rank (the engine says what is wrong with it)."""
    if isinstance(data, np.ndarray):
        if data.ndim not in (3, 4):
            return None
        return (1 if data.ndim == 3 else data.shape[0],) + tuple(data.shape[-2:])
    return (data.iq.shape[0],) + tuple(data.iq.shape[2:])


def describe_shape(shape: tuple) -> str:
    f, h, w = shape
    return f"{w}x{h} with {f} frequenc{'y' if f == 1 else 'ies'}"


def run_engine(engine, data, max_range=None):
    """A network-space array -> its denoised array; a sensor-space Frame -> Engine.denoise's
    result dict, decoded within `max_range` metres (the sensor's; None: the frame's
    frequencies' default, sensors.default_max_range: c / (2 f) for one frequency). A frame
    without one usable pixel is an error: the engine would give an all-invalid frame, and a
    file of that kind is a wrong or broken one (a sensor's noise alone leaves pixels)."""
    if isinstance(data, np.ndarray):
        return engine.denoise_iq(data)
    from giga_tof_cl.engine import MAX_SENSOR_IQ, unusable_pixels

    if unusable_pixels(data.iq).all():
        raise InputError(f"no usable pixel: every pixel's I/Q is NaN/Inf, beyond "
                         f"{MAX_SENSOR_IQ:.0f} counts or 0 at every frequency")
    return sensors.denoise_within_range(engine, data, max_range)


def check_finite(result) -> None:
    """Never write silent garbage: a non-finite value in a result is an error."""
    arrays = [result] if isinstance(result, np.ndarray) else list(result.values())
    bad = sum(int(np.count_nonzero(~np.isfinite(a))) for a in arrays
              if np.asarray(a).dtype.kind == "f")
    if bad:
        raise InputError(f"the result has {bad} non-finite values (NaN/Inf), nothing written; "
                         f"the model's weights or constants are out of range for this input")


def write_result(result, data, dst: Path, identity: dict, sensor=None,
                 provenance: dict | None = None) -> None:
    """A network-space result as .npy; a frame's outputs (--write) with the provenance."""
    if isinstance(data, np.ndarray):
        io.write_npy(dst, result)
        return
    formats = tuple(identity["settings"].get("write", ("exr",)))
    provenance = {**(provenance or {}), "frequencies_hz": list(data.frequencies_hz)}
    attrs = {RECORD_ATTR: json.dumps(identity, sort_keys=True),
             io.PROVENANCE_KEY: json.dumps(provenance, sort_keys=True)}
    writers.write_outputs(frame_output_paths(dst, formats), result, data, sensor, provenance,
                          attrs)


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


# --- the output folder: lock, record, leftovers ------------------------------------------

def _reason(e: OSError) -> str:
    if e.errno == errno.ELOOP:        # O_NOFOLLOW met a link
        return "it is a symbolic link, not this command's file (remove it)"
    return (e.strerror or str(e)).lower()


def make_output_folder(outdir: Path) -> list[Path]:
    """Create OUTDIR (and missing parents) -> the folders created, outermost first."""
    if outdir.exists() and not outdir.is_dir():
        raise OutputError(f"-o {outdir} is a file; the output must be a folder")
    missing = []
    for folder in (outdir, *outdir.parents):
        if folder.is_dir():
            break
        if os.path.lexists(folder):
            what = "a broken symbolic link" if folder.is_symlink() else "a file"
            raise OutputError(f"cannot create the output folder {outdir}: {folder} is {what}")
        missing.append(folder)
    created = []
    try:
        for folder in reversed(missing):
            folder.mkdir()
            created.append(folder)
    except OSError as e:
        remove_if_empty(created)
        raise OutputError(f"cannot create the output folder {outdir}: {_reason(e)}") from None
    return created


def remove_if_empty(folders: list[Path]) -> None:
    """Remove the folders this run created (innermost first) where nothing is in them but
    this command's own files."""
    for folder in reversed(folders):
        with contextlib.suppress(OSError):
            for name in (RECORD_NAME, LOCK_NAME):
                (folder / name).unlink(missing_ok=True)
            folder.rmdir()


class OutputLock:
    """An exclusive lock on an output folder (flock on LOCK_NAME, which holds the owner's
    pid). The kernel drops a flock when its process dies, so the file a killed run left
    behind is simply locked again: a stale lock is taken over."""

    def __init__(self, folder: Path):
        self.folder, self.path, self.fd = folder, folder / LOCK_NAME, None

    def __enter__(self):
        while True:
            try:
                # never through a link: it would truncate whatever file it points at
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
            except OSError as e:
                where = self.folder if e.errno in (errno.EROFS, errno.EACCES) else self.path
                raise OutputError(f"cannot write in {where}: {_reason(e)}") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
                os.close(fd)
                if e.errno in (errno.EAGAIN, errno.EACCES):
                    raise OutputError(f"{self.folder} is being written by another giga-tof "
                                      f"denoise (pid {holder}); wait for it to finish or "
                                      f"choose another -o") from None
                raise OutputError(f"cannot lock {self.path}: {_reason(e)}") from None
            try:   # the holder before us may have removed the file between open and flock
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self.fd = fd
        return self

    def __exit__(self, *exc):
        with contextlib.suppress(OSError):
            self.path.unlink()
        os.close(self.fd)


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def run_identity(model, backend: str, flat_dtype: str, unwrap: str = "kde",
                 min_confidence=None) -> dict:
    """What makes an output this run's: the model file's SHA-256 and the settings."""
    from giga_tof_cl.modelfile import DEFAULT_MODEL, resolve_model

    path = resolve_model(DEFAULT_MODEL if model is None else model)
    return {"model_sha256": file_sha256(path),
            "settings": {"backend": backend, "flat_dtype": flat_dtype, "unwrap": unwrap,
                         "min_confidence": min_confidence}}


class Record:
    """OUTDIR/RECORD_NAME: one JSON line per output written (name, bytes, SHA-256 and the
    run identity). Appended after each output is in place, so an output without its line
    (a run killed between the two) is written again, never trusted."""

    def __init__(self, outdir: Path):
        self.path = outdir / RECORD_NAME
        self.entries: dict[str, dict] = {}
        if self.path.is_symlink():      # not ours: nothing in it is trusted
            return
        with contextlib.suppress(FileNotFoundError):
            for line in self.path.read_text(errors="replace").splitlines():
                try:
                    entry = json.loads(line)
                    self.entries[str(entry["output"])] = entry
                except (ValueError, KeyError, TypeError):  # a line cut by a killed run
                    continue

    def matches(self, dst: Path, identity: dict) -> bool:
        """True when dst is whole (size and SHA-256 as recorded) and made like this run."""
        entry = self.entries.get(dst.name)
        if entry is None or {k: entry.get(k) for k in identity} != identity:
            return False
        try:
            return dst.stat().st_size == entry.get("bytes") and \
                file_sha256(dst) == entry.get("sha256")
        except OSError:
            return False

    def add(self, dst: Path, identity: dict) -> None:
        entry = {"output": dst.name, "bytes": dst.stat().st_size, "sha256": file_sha256(dst),
                 **identity}
        line = (json.dumps(entry, sort_keys=True) + "\n").encode()
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW,
                         0o644)
            try:
                os.write(fd, line)
            finally:
                os.close(fd)
        except OSError as e:
            raise OutputError(f"cannot write {self.path}: {_reason(e)}") from None
        self.entries[dst.name] = entry


# --- the command ---------------------------------------------------------------------------

@click.command()
@click.argument("input_path", metavar="INPUT", type=click.Path(path_type=Path))
@click.option("-o", "--output", "outdir", required=True, type=click.Path(path_type=Path),
              help="Output folder (created if missing).")
@click.option("--model", "-m", default=None, help="Model file or shipped name (default: giga-tof-st-dvtof).")
@click.option("--device", "-d", default=None, help="OpenCL device: 'P:D' or a name substring.")
@click.option("--backend", type=click.Choice(["opencl", "torch"]), default="opencl",
              show_default=True, help="The engine, or the torch reference on the same model.")
@click.option("--resume", is_flag=True,
              help="Skip frames whose output exists, is whole and was made with this model "
                   "and these settings.")
@click.option("--overwrite", is_flag=True, help="Replace existing outputs.")
@click.option("--flat-dtype", type=click.Choice(["float32", "int32"]), default="float32",
              show_default=True, help="Sample type of FLAT raw files.")
@click.option("--unwrap", type=click.Choice(["kde", "pixel"]), default="kde", show_default=True,
              help="Phase unwrapping: the neighbourhood vote with a calibrated confidence, or "
                   "per pixel (the earlier method; docs/DEPTH.md).")
@click.option("--min-confidence", type=click.FloatRange(0, 1), default=None,
              help="Pixels below this confidence are invalid (depth 0) [the model's "
                   "calibrated threshold].")
@sensor_options("for frames that store none")
@format_option("Read every input file in this format (giga9: the authors' (9, H, W) .npy; "
               "npy: sensor-space I/Q) [by suffix; .npy is network space].")
@click.option("--write", "write", default="exr", show_default=True,
              help=f"Outputs per frame, comma-separated: {', '.join(writers.FORMATS)}.")
def denoise(input_path, outdir, model, device, backend, resume, overwrite, flat_dtype, unwrap,
            min_confidence, sensor, frequencies, fmt, write):
    """Denoise a ToF frame or a folder sequence (one stream, natural order).

    Example: giga-tof denoise scans/ -o denoised/ --sensor kinect-v2 --write exr,png16,ply
    """
    if resume and overwrite:
        raise InputError("--resume and --overwrite exclude each other")
    profile = resolve_sensor(sensor, frequencies)
    formats = writers.parse_formats(write)
    files = input_files(input_path, fmt)
    if is_network(files[0], fmt) and (profile is not None or formats != ("exr",)):
        raise InputError(f"{files[0].name}: a .npy input is network-space I/Q (written back "
                         f"as .npy): --sensor, --frequencies and --write apply to sensor-space "
                         f"frames (--format npy reads .npy as sensor-space I/Q)")
    if input_path.is_dir() and outdir.resolve() == input_path.resolve():
        # the results would join the frames: the next run reads them as frames
        raise InputError(f"-o {outdir} is the input folder; write the results to another "
                         f"folder (a subfolder of it is fine)")
    outputs = [output_path(outdir, f, fmt, formats) for f in files]
    seen = {}
    inputs = {f.resolve() for f in files}
    for src, dst in zip(files, outputs):   # a.exr and a.npz would both write a.exr
        if dst.resolve() in inputs:
            raise InputError(f"{dst} is an input; write the output to another folder")
        if dst in seen:
            raise InputError(f"{seen[dst].name} and {src.name} would both be written to "
                             f"{dst}; rename one")
        seen[dst] = src
    identity = run_identity(model, backend, flat_dtype, unwrap, min_confidence)
    identity["settings"].update(
        format=fmt, write=list(formats),
        sensor=None if profile is None else profile.record(),
        frequencies_hz=None if profile is None else list(profile.frequencies_hz),
        max_range_m=None if profile is None else profile.max_range_m)
    from giga_tof_cl.modelfile import DEFAULT_MODEL

    provenance = writers.provenance(profile, model=str(DEFAULT_MODEL if model is None else model),
                                    model_sha256=identity["model_sha256"])
    created = make_output_folder(outdir)
    wrote = []
    try:
        with signals_as_exceptions(), OutputLock(outdir):
            io.remove_stale_temp_files(outdir)
            _denoise_locked(files, outputs, outdir, model, device, backend, resume, overwrite,
                            flat_dtype, identity, wrote, profile, provenance)
    finally:
        if not wrote:
            remove_if_empty(created)


def _denoise_locked(files, outputs, outdir, model, device, backend, resume, overwrite,
                    flat_dtype, identity, wrote, profile=None, provenance=None):
    from giga_tof_cl.cli import progress_bar

    exists = [o.exists() for o in outputs]
    if any(exists) and not (resume or overwrite):
        first = outputs[exists.index(True)]
        raise InputError(f"{first} exists (and {sum(exists) - 1} more); pass --resume to skip "
                         f"done frames or --overwrite to replace them")
    record = Record(outdir)
    done = [e and resume and record.matches(o, identity) for e, o in zip(exists, outputs)]
    todo = [i for i, d in enumerate(done) if not d]
    redo = sum(e and not d for e, d in zip(exists, done))
    if resume and redo and not is_quiet():
        click.echo(f"writing again {redo} existing output(s) that are damaged or were made "
                   f"with another model or other settings")
    if not todo:
        if not is_quiet():
            click.echo(f"nothing to do: all {len(files)} outputs exist in {outdir}")
        wrote.append(None)             # the folder holds results: keep it
        return
    settings = identity["settings"]
    engine = make_engine(backend, model, device, settings["unwrap"], settings["min_confidence"])
    # One I/O thread reads frame n + 1 and writes frame n - 1's result while the device
    # denoises frame n (the main thread then waits in OpenCL, GIL released; a second I/O
    # thread measured no faster on 2 cores). Every result is written, in order, before an
    # error of a later frame is raised.
    io_thread = ThreadPoolExecutor(max_workers=1)
    stream = {"shape": None, "freqs": None, "file": None}

    def run(i, data):
        shape = frame_shape(data)
        freqs = None if isinstance(data, np.ndarray) else tuple(data.frequencies_hz)
        # a GIGA stream takes one size, and one sensor mode: each frequency continues its
        # own stream, which another mode's frame would continue
        for key, value, what, one, show in (
                ("shape", shape, "sizes", "size", describe_shape),
                ("freqs", freqs, "modulation frequencies", "sensor mode",
                 lambda f: f"{sensors.format_mhz(f)} MHz")):
            if engine.streaming and None not in (value, stream[key]) and value != stream[key]:
                raise InputError(f"frames of different {what} in one sequence: {show(value)} "
                                 f"here, {show(stream[key])} in {stream['file'].name} before "
                                 f"it; a {engine.architecture} stream takes one {one} (split "
                                 f"the folder)")
        if shape != stream["shape"] and not isinstance(data, np.ndarray):
            writers.check_writable(settings["write"], profile, *shape[1:])
        stream.update(shape=shape, freqs=freqs, file=files[i])
        result = run_engine(engine, data, settings.get("max_range_m"))
        check_finite(result)
        return result

    def write(result, data, i):
        write_result(result, data, outputs[i], identity, profile, provenance)
        wrote.append(i)
        record.add(outputs[i], identity)

    bars = contextlib.ExitStack()      # the progress bar, once it starts
    try:
        previous, writing, bar = None, None, None
        reading = io_thread.submit(read_input, files[todo[0]], settings)
        for n, i in enumerate(todo):
            if engine.streaming and i > 0 and previous != i - 1:
                # resuming mid-stream: the reference of frame i is frame i - 1's input
                engine.reset()
                stream.update(shape=None, freqs=None)
                with naming(files[i - 1]):
                    run(i - 1, read_input(files[i - 1], settings))
            if bar is not None:
                bar.set_postfix_str(files[i].name)
            with naming(files[i]):
                data = reading.result()
            if n + 1 < len(todo):
                reading = io_thread.submit(read_input, files[todo[n + 1]], settings)
            with naming(files[i]):
                result = run(i, data)
            if bar is None:   # the first frame has built the kernels: the bar starts now
                bar = bars.enter_context(progress_bar(len(todo), leave=True,
                                                      disable=len(todo) < 2))
                bar.set_postfix_str(files[i].name)
            if writing is not None:
                writing.result()
            writing = io_thread.submit(write, result, data, i)
            bar.update(1)
            previous = i
        writing.result()
    finally:
        io_thread.shutdown(wait=True)    # queued writes finish (a queued read is harmless)
        bars.close()
        engine.close()
    if not is_quiet():
        click.echo(f"wrote {len(todo)} frame(s) to {outdir}")

