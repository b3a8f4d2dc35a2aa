"""File formats: OpenEXR, .npy/.npz, FLAT raw, giga9; sequences; atomic writes; result EXRs.

Layouts and channel names are listed in docs/FORMATS.md. Every reader turns a missing,
truncated, corrupt, wrong-typed or oversized file into one InputError naming the file and
the problem, checking the sizes a file declares before allocating them; readers pass
NaN/Inf through (value checks belong to the engine). Every writer writes a temporary file
in the destination folder and renames it into place (`atomic_write`); a write that fails
(a full or read-only file system) is one OutputError naming the file, and leaves nothing.
What OpenEXR prints itself is collected and folded into that one error.
"""
from __future__ import annotations

import contextlib
import errno
import functools
import json
import os
import re
import secrets
import shutil
import sys
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from giga_tof_cl.errors import GigaTofError, InputError, OutputError
from giga_tof_cl.sensors import frame_frequencies

FRAME_EXTENSIONS = (".exr", ".npz", ".npy")
FLAT_EXTENSIONS = ("", ".raw", ".bin")  # FLAT files are named by timestamp, no suffix
FREQUENCIES_ATTR = "frequencies_hz"
PROVENANCE_KEY = "provenance"      # JSON: what made a written frame (model, sensor, version)
# Header attributes OpenEXR writes itself; everything else is a custom attribute.
_EXR_STANDARD_ATTRS = {"channels", "compression", "dataWindow", "displayWindow", "lineOrder",
                       "pixelAspectRatio", "screenWindowCenter", "screenWindowWidth", "type"}
_IQ_NAME = re.compile(r"^f(\d+)\.([IQ])$")
# The largest frame (H x W) a reader accepts. The largest ToF sensors have about 1 MP; at
# 2^26 pixels (8192 x 8192) the engine's buffers alone take about 50 GiB. A file declaring
# more is refused from its header, before anything is allocated or decompressed (a 1.5 MB
# .npz of zeros can declare gigabytes).
MAX_FRAME_PIXELS = 2 ** 26


@dataclass
class Frame:
    """One ToF frame. iq: float32 (F, 2, H, W) sensor-space I/Q (I at [:, 0]);
    frequencies_hz: F modulation frequencies; channels: other named (H, W) float arrays
    ('depth', 'valid', 'gt.depth', 'den.f0.I', ...)."""
    iq: np.ndarray
    frequencies_hz: tuple
    channels: dict = field(default_factory=dict)

    def __post_init__(self):
        self.iq = iq = np.ascontiguousarray(_frame_iq(self.iq, "frame"), dtype=np.float32)
        self.frequencies_hz = tuple(float(f) for f in self.frequencies_hz)
        if not all(np.isfinite(f) and f > 0 for f in self.frequencies_hz):
            raise InputError(f"frame frequencies_hz {self.frequencies_hz} must be positive "
                             f"and finite")
        if len(self.frequencies_hz) != iq.shape[0]:
            raise InputError(f"frame has {iq.shape[0]} frequencies of I/Q but "
                             f"{len(self.frequencies_hz)} frequencies_hz")
        hw = iq.shape[2:]
        checked = {}
        for name, a in self.channels.items():
            a = np.asarray(a)
            if a.shape != hw:
                raise InputError(f"frame channel '{name}' has shape {a.shape}; expected {hw}")
            if a.dtype.kind not in "fiub":
                raise InputError(f"frame channel '{name}' must be numeric, got dtype {a.dtype}")
            checked[name] = a
        self.channels = checked

    @property
    def height(self) -> int:
        return self.iq.shape[2]

    @property
    def width(self) -> int:
        return self.iq.shape[3]


# --- atomic writes -------------------------------------------------------------------------

_UMASK = os.umask(0)  # read the process umask (there is no getter) and restore it
os.umask(_UMASK)


@contextlib.contextmanager
def atomic_write(path):
    """Yield a temporary path in the destination folder; on success rename it to `path`,
    on any exception delete it. The temporary name keeps the suffix (some writers look at it).
    A file-system failure (full, read-only, no permission) becomes one OutputError naming
    `path`."""
    path = Path(path)
    if not path.parent.is_dir():
        raise OutputError(f"cannot write {path}: folder {path.parent} does not exist")
    tmp = temp_path(path)
    try:
        yield tmp
        # Some writers (safetensors) create 0600 files: give the result the usual mode.
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(e, OSError) or (isinstance(e, RuntimeError) and str(tmp) in str(e)
                                      and not isinstance(e, GigaTofError)):
            raise OutputError(f"cannot write {path}: {_write_failure(e, tmp, path)}") from None
        raise


#: Our temporary files: `.{stem}.tmp-{pid}-{8 hex}{suffix}` (atomic_write).
TEMP_NAME = re.compile(r"^\..*\.tmp-(\d+)-[0-9a-f]{8}(\.[^.]*)?$")


def temp_path(path: Path) -> Path:
    return path.with_name(f".{path.stem}.tmp-{os.getpid()}-{secrets.token_hex(4)}{path.suffix}")


def pid_alive(pid: int) -> bool:
    """Whether process `pid` exists (the writer of a temporary file may still be at work)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):   # someone else's process; a nonsense pid
        return True
    return True


def remove_stale_temp_files(folder, keep_own: bool = False) -> None:
    """Remove the temporary files (TEMP_NAME; regular files only, a link is none of ours) in
    `folder` whose writing process is gone, left by a run killed mid-write. This process's
    own count as stale too (call it before writing there), unless `keep_own`: a folder that
    other parts of this process may be writing at the time (the kernel cache)."""
    for entry in os.scandir(folder):
        m = TEMP_NAME.match(entry.name)
        if m and entry.is_file(follow_symlinks=False):
            pid = int(m.group(1))
            if (pid == os.getpid() and not keep_own) or not pid_alive(pid):
                with contextlib.suppress(OSError):
                    os.unlink(entry.path)


def _write_failure(e: BaseException, tmp: Path, path: Path) -> str:
    """The cause of a failed write in words, with the temporary name replaced by the real one
    (numpy's short write says only 'N requested and M written')."""
    code = getattr(e, "errno", None)
    text = str(e)
    if code == errno.ENOSPC or "No space left" in text or (
            "requested and" in text and _free_bytes(path.parent) < 2**20):
        return "no space left on device"
    if code == errno.EROFS or "Read-only file system" in text:
        return "read-only file system"
    if code in (errno.EACCES, errno.EPERM) or "Permission denied" in text:
        return "permission denied"
    if isinstance(e, OSError) and e.strerror:
        return e.strerror.lower()
    return text.replace(str(tmp), str(path))


def _free_bytes(folder: Path) -> int:
    try:
        return shutil.disk_usage(folder).free
    except OSError:
        return 0


# What C libraries (OpenEXR's core and its Python binding) print on the process's stdout
# and stderr while a file is read or written: collected, so a bad file gives one line.
_LIBRARY_MESSAGE = re.compile(r"EXR_ERR_|Exception raised|has \d+ parts?\b|^Warning: ")
# Reentrant: a log line written through the bar while this thread collects is collected too.
_FD_LOCK = threading.RLock()


class UncollectedStream:
    """A text stream (a progress bar's) that never writes while another thread collects a
    library's output: its text would land in the collected lines (a bar redrawn with '\r'
    and no newline prefixes the library's message)."""

    def __init__(self, stream):
        self.stream = stream

    def write(self, text):
        with _FD_LOCK:
            return self.stream.write(text)

    def flush(self):
        with _FD_LOCK:
            self.stream.flush()

    def __getattr__(self, name):
        return getattr(self.stream, name)


def _flush_c_stdio() -> None:
    """Flush the C library's stdout buffer (std::cout writes through it), so what a
    library printed lands while its output is still collected."""
    import ctypes

    with contextlib.suppress(Exception):
        ctypes.CDLL(None).fflush(None)


@contextlib.contextmanager
def library_output():
    """Collect what is printed on file descriptors 1 and 2 while the block runs; yields a
    list that afterwards holds the lines that look like a library's messages. Other lines
    (another thread's progress bar) are passed on to where they were going."""
    messages: list[str] = []
    with _FD_LOCK, tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        try:
            saved = [os.dup(1), os.dup(2)]
        except OSError:          # no such descriptors (a daemon): nothing to collect
            yield messages
            return
        try:
            os.dup2(out.fileno(), 1)
            os.dup2(err.fileno(), 2)
            yield messages
        finally:
            for stream in (sys.stdout, sys.stderr):
                with contextlib.suppress(Exception):
                    stream.flush()
            _flush_c_stdio()
            for fd, sink in zip(saved, (out, err)):
                os.dup2(fd, 1 if sink is out else 2)
                os.close(fd)
                _sort_lines(sink, 1 if sink is out else 2, messages)


def _sort_lines(sink, fd: int, messages: list[str]) -> None:
    """Library messages from `sink` into `messages`; the rest written on to `fd`."""
    sink.seek(0)
    other = []
    for line in sink.read().decode(errors="replace").splitlines(keepends=True):
        if _LIBRARY_MESSAGE.search(line):
            messages.append(line.strip())
        else:
            other.append(line)
    if other:
        with contextlib.suppress(OSError):
            os.write(fd, "".join(other).encode())


def _library_detail(messages: list[str], path) -> str:
    """The most specific library message (OpenEXR core's own error code first), without
    the file name it starts with."""
    first = next((m for m in messages if "EXR_ERR_" in m), messages[0])
    for prefix in (f"{path}: ", f"{Path(path).name}: ", "Warning: "):
        first = first.removeprefix(prefix)
    return re.sub(r"^\(EXR_ERR_\w+\)\s*", "", first)


def check_frame_size(path, shape, itemsize: int, what: str = "array") -> None:
    """InputError when a declared array (shape, itemsize) is larger than a frame may be
    (MAX_FRAME_PIXELS over its last two dimensions) or than the memory available."""
    from giga_tof_cl.runtime import check_host_memory

    shape = tuple(int(n) for n in shape)
    pixels = int(np.prod(shape[-2:], dtype=np.int64)) if len(shape) >= 2 else 0
    if pixels > MAX_FRAME_PIXELS:
        raise InputError(f"{path}: {what} of shape {shape} declares {pixels:,} pixels a frame, "
                         f"more than the {MAX_FRAME_PIXELS:,} a frame may have")
    nbytes = int(np.prod(shape, dtype=np.float64)) * max(itemsize, 4)
    check_host_memory(nbytes, f"{path}: {what} of shape {shape}")


def _check_readable(path) -> Path:
    path = Path(path)
    if not path.is_file():
        # a FIFO or device would block or never end: only regular files are frames
        what = "not a regular file" if path.exists() else "no such file"
        raise InputError(f"{path}: {what}")
    return path


# --- OpenEXR ---------------------------------------------------------------------------------

#: write_exr's compressions. All are lossless except pxr24 on float32 channels, which it
#: rounds to 16 significant bits (lossless on float32 data already rounded so, and on half).
EXR_COMPRESSIONS = ("zip", "zips", "pxr24", "piz", "zstd", "none")


def set_zip_compression_level(level: int) -> bool:
    """Set the deflate level (1 fastest .. 9 smallest; OpenEXR's default is 4) that OpenEXR
    uses from now on, in this process, for ZIP, ZIPS and PXR24 -- all still lossless. The
    Python binding has no per-file setting, so this calls OpenEXRCore's C function
    exr_set_default_zip_compression_level in the binding's own library. Returns False, and
    changes nothing, where that function is not found."""
    if not isinstance(level, int) or not 1 <= level <= 9:
        raise InputError(f"zip compression level must be an integer in [1, 9], got {level!r}")
    setter = _zip_level_setter()
    if setter is None:
        return False
    setter(level)
    return True


@functools.lru_cache(maxsize=1)
def _zip_level_setter():
    import ctypes

    import OpenEXR

    try:
        setter = ctypes.CDLL(OpenEXR.__file__).exr_set_default_zip_compression_level
    except (OSError, AttributeError):
        return None
    setter.argtypes, setter.restype = [ctypes.c_int], None
    return setter


def write_exr(path, channels: dict, half=(), attrs: dict | None = None,
              compression: str = "zip") -> None:
    """Write named (H, W) channels as one scanline EXR, `compression` (EXR_COMPRESSIONS;
    default ZIP): float32, or half for the names in `half`. attrs: custom header attributes
    (str, int or float values)."""
    import OpenEXR

    if compression not in EXR_COMPRESSIONS:
        raise InputError(f"{path}: unknown EXR compression {compression!r} "
                         f"(known: {', '.join(EXR_COMPRESSIONS)})")
    if not channels:
        raise InputError(f"{path}: no channels to write")
    unknown_half = set(half) - set(channels)
    if unknown_half:
        raise InputError(f"{path}: half channels {sorted(unknown_half)} are not being written")
    pixels = {}
    shape = None
    for name, a in channels.items():
        a = np.asarray(a)
        if a.ndim != 2:
            raise InputError(f"{path}: channel '{name}' has shape {a.shape}; expected (H, W)")
        if a.dtype.kind not in "fiub":
            raise InputError(f"{path}: channel '{name}' must be numeric, got dtype {a.dtype}")
        if shape is None:
            shape = a.shape
        elif a.shape != shape:
            raise InputError(f"{path}: channel '{name}' has shape {a.shape}, others {shape}")
        pixels[name] = np.ascontiguousarray(a, dtype=np.float16 if name in half else np.float32)
    method = "NO" if compression == "none" else compression.upper()
    header = {"compression": getattr(OpenEXR, f"{method}_COMPRESSION"), "type": OpenEXR.scanlineimage}
    for key, value in (attrs or {}).items():
        if key in _EXR_STANDARD_ATTRS:
            raise InputError(f"{path}: '{key}' is a reserved EXR header attribute")
        if not isinstance(value, (str, int, float)):
            raise InputError(f"{path}: header attribute '{key}' must be str, int or float, "
                             f"got {type(value).__name__}")
        if isinstance(value, int) and not -2**31 <= value < 2**31:  # EXR ints are 32-bit
            raise InputError(f"{path}: header attribute '{key}' = {value} does not fit in "
                             f"a 32-bit integer")
        header[key] = value
    with atomic_write(path) as tmp, library_output():
        OpenEXR.File(header, pixels).write(str(tmp))


def read_exr(path):
    """-> (channels: name -> float32 (H, W), attrs: custom header attributes). The header is
    read first: a size beyond MAX_FRAME_PIXELS or the memory available is refused before
    any pixel is."""
    import OpenEXR

    path = _check_readable(path)
    chatter: list[str] = []
    try:
        with library_output() as chatter:
            header = OpenEXR.File(str(path), header_only=True).header()
        (x0, y0), (x1, y1) = (np.asarray(corner).tolist() for corner in header["dataWindow"])
        shape = (len(header["channels"]), int(y1) - int(y0) + 1, int(x1) - int(x0) + 1)
    except Exception as e:  # noqa: BLE001 -- the binding raises RuntimeError, others vary
        detail = _library_detail(chatter, path) if chatter else e
        raise InputError(f"{path}: not a readable OpenEXR file ({detail})") from None
    if min(shape) < 1:
        raise InputError(f"{path}: OpenEXR file with an empty data window or no channels")
    check_frame_size(path, shape, 4, "image")
    try:
        with library_output() as chatter:
            exr = OpenEXR.File(str(path), separate_channels=True)
            raw = {name: ch.pixels for name, ch in exr.channels().items()}
    except Exception as e:  # noqa: BLE001
        detail = _library_detail(chatter, path) if chatter else e
        raise InputError(f"{path}: not a readable OpenEXR file ({detail})") from None
    if chatter:       # the binding reports damaged pixel data and returns what it has
        raise InputError(f"{path}: not a readable OpenEXR file "
                         f"({_library_detail(chatter, path)})")
    channels = {}
    for name, a in raw.items():
        a = np.asarray(a)
        if a.ndim != 2:
            raise InputError(f"{path}: channel '{name}' has shape {a.shape}; expected (H, W)")
        channels[name] = np.ascontiguousarray(a, dtype=np.float32)
    attrs = {k: v for k, v in header.items() if k not in _EXR_STANDARD_ATTRS}
    return channels, attrs


def format_frequencies(freqs) -> str:
    return ",".join(repr(float(f)) for f in freqs)  # repr round-trips float64 exactly


def _parse_frequencies(text, path) -> tuple:
    if isinstance(text, (int, float)):
        text = repr(text)
    if not isinstance(text, str):  # e.g. an attribute of a corrupt type: an opaque object
        raise InputError(f"{path}: header attribute {FREQUENCIES_ATTR} is not a string "
                         f"(type {type(text).__name__}; a corrupt header?)")
    try:
        freqs = tuple(float(s) for s in text.split(","))
    except ValueError:
        raise InputError(f"{path}: header attribute {FREQUENCIES_ATTR}='{text}' is not a "
                         f"comma-separated list of numbers") from None
    if not all(np.isfinite(f) and f > 0 for f in freqs):
        raise InputError(f"{path}: {FREQUENCIES_ATTR}={text} must be positive frequencies")
    return freqs


def _frame_from_channels(channels, freqs, path, given_freqs) -> Frame:
    found = {}
    for name in channels:
        m = _IQ_NAME.match(name)
        if m:
            found.setdefault(int(m.group(1)), set()).add(m.group(2))
    if not found:
        raise InputError(f"{path}: no I/Q channels (expected f0.I, f0.Q, ...); "
                         f"found {sorted(channels)}")
    count = max(found) + 1
    for k in range(count):
        if found.get(k) != {"I", "Q"}:
            raise InputError(f"{path}: missing channel f{k}.I or f{k}.Q of {count} frequencies")
    iq = np.stack([np.stack([channels[f"f{k}.I"], channels[f"f{k}.Q"]]) for k in range(count)])
    others = {n: a for n, a in channels.items() if not _IQ_NAME.match(n)}
    return Frame(iq, frame_frequencies(freqs, count, given_freqs, path), others)


# --- FLAT raw --------------------------------------------------------------------------------

FLAT_CHANNELS = 9


def read_flat(path, dtype="float32", width=512, height=424, frequencies_hz=None) -> Frame:
    """A FLAT raw frame: a headerless little-endian array of shape (height, width, 9) in C
    order (channel fastest), float32 (what the public GLRUN loader reads) or int32 (the
    original FLAT release). Group g = channels 3g..3g+2 is frequency g (dvtof order
    40, 30.3, 58.8 MHz); (I, Q) = (ch[3g+1], ch[3g]) and ch[3g+2] is the amplitude, kept as
    channel 'f{g}.amplitude'. The file size must be exactly height * width * 9 * 4 bytes."""
    if dtype not in ("float32", "int32"):
        raise InputError(f"FLAT dtype must be 'float32' or 'int32', got '{dtype}'")
    path = _check_readable(path)
    expected = height * width * FLAT_CHANNELS * 4
    found = path.stat().st_size
    if found != expected:
        raise InputError(f"{path}: FLAT raw frame of {height}x{width}x{FLAT_CHANNELS} {dtype} "
                         f"needs {expected} bytes, found {found}")
    raw = np.fromfile(path, dtype=np.dtype(dtype).newbyteorder("<"))
    raw = raw.reshape(height, width, FLAT_CHANNELS).astype(np.float32)
    groups = FLAT_CHANNELS // 3
    iq = np.stack([np.stack([raw[:, :, 3 * g + 1], raw[:, :, 3 * g]]) for g in range(groups)])
    amplitude = {f"f{g}.amplitude": np.ascontiguousarray(raw[:, :, 3 * g + 2])
                 for g in range(groups)}
    return Frame(iq, frame_frequencies(None, groups, frequencies_hz, path), amplitude)


def write_flat(path, frame: Frame, dtype="float32") -> None:
    """The inverse of read_flat for 3-frequency frames (amplitude channels if present, else
    |I + jQ|); int32 rounds to the nearest count. For test files and tools."""
    if frame.iq.shape[0] != 3:
        raise InputError(f"FLAT raw holds 3 frequencies, frame has {frame.iq.shape[0]}")
    if dtype not in ("float32", "int32"):
        raise InputError(f"FLAT dtype must be 'float32' or 'int32', got '{dtype}'")
    raw = np.empty((frame.height, frame.width, FLAT_CHANNELS), np.float64)
    for g in range(3):
        i, q = frame.iq[g, 0], frame.iq[g, 1]
        raw[:, :, 3 * g] = q
        raw[:, :, 3 * g + 1] = i
        raw[:, :, 3 * g + 2] = frame.channels.get(f"f{g}.amplitude", np.hypot(i, q))
    out = np.rint(raw).astype("<i4") if dtype == "int32" else raw.astype("<f4")
    with atomic_write(path) as tmp:
        out.tofile(tmp)


# --- numpy -----------------------------------------------------------------------------------

def _npy_header(fh):
    """(shape, dtype) from the header of a .npy stream, which is left at the data."""
    version = np.lib.format.read_magic(fh)
    if version == (1, 0):
        shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
    else:
        shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
    return shape, dtype


def _declared_npy(path, fh, what, size=None) -> None:
    """Check the array a .npy stream declares (frame size, memory, and, where the stream's
    size is known, that it holds all of the data)."""
    try:
        shape, dtype = _npy_header(fh)
    except Exception as e:  # noqa: BLE001 -- ValueError/EOFError/... by damage
        raise InputError(f"{path}: not a readable {what} ({e or 'no data'})") from None
    if dtype.hasobject:
        raise InputError(f"{path}: not a readable {what} (object arrays are not read)")
    check_frame_size(path, shape, dtype.itemsize)
    if size is not None:
        need = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        have = size - fh.tell()
        if have < need:
            raise InputError(f"{path}: truncated {what}: its {tuple(shape)} {dtype} array "
                             f"needs {need} bytes of data, the file has {have}")


def read_npy(path) -> np.ndarray:
    path = _check_readable(path)
    with open(path, "rb") as fh:
        if fh.read(2) != b"PK":      # an .npz archive is told apart below
            fh.seek(0)
            _declared_npy(path, fh, ".npy file", path.stat().st_size)
    try:
        array = np.load(path, allow_pickle=False)
    except Exception as e:  # noqa: BLE001 -- ValueError/EOFError/OSError/... by damage
        raise InputError(f"{path}: not a readable .npy file ({e})") from None
    if not isinstance(array, np.ndarray):  # np.load opens an .npz archive by its content
        array.close()
        raise InputError(f"{path}: is an .npz archive, not a .npy array")
    return array


def write_npy(path, array) -> None:
    with atomic_write(path) as tmp, open(tmp, "wb") as fh:
        np.save(fh, np.asarray(array), allow_pickle=False)


def read_npz(path) -> dict:
    """Every array of an .npz archive; what each member declares is checked from its
    header before any member is decompressed in full."""
    import zipfile

    path = _check_readable(path)
    try:
        with zipfile.ZipFile(path) as z:
            members = [m for m in z.infolist() if m.filename.endswith(".npy")]
            total = 0
            for member in members:
                with z.open(member) as fh:
                    _declared_npy(path, fh, f".npz member {member.filename}")
                total += member.file_size
    except GigaTofError:
        raise
    except Exception as e:  # noqa: BLE001 -- BadZipFile, ValueError, EOFError, zlib.error
        raise InputError(f"{path}: not a readable .npz file ({e or 'not a zip archive'})") \
            from None
    from giga_tof_cl.runtime import check_host_memory
    check_host_memory(total, f"{path}: the arrays of the .npz file", InputError)
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 -- BadZipFile, ValueError, EOFError, zlib.error
        raise InputError(f"{path}: not a readable .npz file ({e})") from None


def write_npz(path, arrays: dict) -> None:
    with atomic_write(path) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)


# --- frames and sequences --------------------------------------------------------------------

#: read_frame's named formats (`fmt`); None reads by suffix.
FRAME_FORMATS = ("exr", "npz", "npy", "flat", "giga9")
GIGA9_CHANNELS = 9


def frame_format(path, fmt=None) -> str | None:
    """The format read_frame reads `path` in: `fmt`, else by suffix (None: not a frame
    suffix; suffix-less files are FLAT raw only when the format is named)."""
    if fmt is not None:
        if fmt not in FRAME_FORMATS:
            raise InputError(f"unknown frame format '{fmt}' (known: {', '.join(FRAME_FORMATS)})")
        return fmt
    suffix = Path(path).suffix.lower()
    if suffix in (".raw", ".bin"):
        return "flat"
    return suffix[1:] if suffix in FRAME_EXTENSIONS else None


def read_giga9(path, frequencies_hz=None) -> Frame:
    """The GIGA-ToF authors' frame layout: a .npy array (9, H, W) holding, for each of three
    frequencies g, channels 3g, 3g + 1, 3g + 2 = Q, I, amplitude (the channel order of their
    DVToF loader, and of FLAT raw). The amplitude is kept as channel 'f{g}.amplitude'. The
    file stores no frequencies: `frequencies_hz` gives them."""
    raw = read_npy(path)
    if raw.ndim != 3 or raw.shape[0] != GIGA9_CHANNELS:
        raise InputError(f"{path}: a giga9 frame is a (9, H, W) array (Q, I, amplitude of "
                         f"3 frequencies); found shape {raw.shape}")
    if raw.dtype.kind not in "fiu":
        raise InputError(f"{path}: a giga9 frame must be numeric, got dtype {raw.dtype}")
    if 0 in raw.shape:
        raise InputError(f"{path}: a giga9 frame has an empty dimension: shape {raw.shape}")
    raw = raw.astype(np.float32, copy=False)
    groups = GIGA9_CHANNELS // 3
    iq = np.stack([np.stack([raw[3 * g + 1], raw[3 * g]]) for g in range(groups)])
    amplitude = {f"f{g}.amplitude": np.ascontiguousarray(raw[3 * g + 2]) for g in range(groups)}
    return _checked_frame(iq, frame_frequencies(None, groups, frequencies_hz, path), amplitude,
                          path)


def write_giga9(path, frame: Frame) -> None:
    """The inverse of read_giga9 for 3-frequency frames (amplitude channels if present, else
    |I + jQ|), float32. For test files and tools."""
    if frame.iq.shape[0] != 3:
        raise InputError(f"a giga9 frame holds 3 frequencies, frame has {frame.iq.shape[0]}")
    raw = np.empty((GIGA9_CHANNELS, frame.height, frame.width), np.float32)
    for g in range(3):
        i, q = frame.iq[g, 0], frame.iq[g, 1]
        raw[3 * g], raw[3 * g + 1] = q, i
        raw[3 * g + 2] = frame.channels.get(f"f{g}.amplitude", np.hypot(i, q))
    write_npy(path, raw)


def read_frame(path, frequencies_hz=None, flat_dtype="float32", fmt=None) -> Frame:
    """Read one frame: by suffix (.exr, .npz, .npy I/Q, .raw/.bin FLAT raw, and FLAT raw for
    a file without a suffix), or in the named format `fmt` (FRAME_FORMATS).

    Files that carry no frequencies (.npy, FLAT, giga9, an .npz or EXR without them) take
    `frequencies_hz`; without it they are an InputError naming the options. A file that
    stores frequencies other than the given ones is an InputError too."""
    path = Path(path)
    suffix = path.suffix.lower()
    kind = frame_format(path, fmt)
    if kind is None and suffix == "":
        kind = "flat"                  # FLAT files are named by timestamp, no suffix
    if kind == "giga9":
        return read_giga9(path, frequencies_hz)
    if kind == "flat":
        return read_flat(path, dtype=flat_dtype, frequencies_hz=frequencies_hz)
    if kind == "exr":
        channels, attrs = read_exr(path)
        freqs = attrs.get(FREQUENCIES_ATTR)
        freqs = _parse_frequencies(freqs, path) if freqs is not None else None
        return _frame_from_channels(channels, freqs, path, frequencies_hz)
    if kind == "npz":
        arrays = read_npz(path)
        if "iq" not in arrays:
            raise InputError(f"{path}: no 'iq' array (keys: {sorted(arrays)})")
        iq = arrays.pop("iq")
        freqs = arrays.pop(FREQUENCIES_ATTR, None)
        arrays.pop(PROVENANCE_KEY, None)
        iq = _frame_iq(iq, path)
        if freqs is not None:
            freqs = np.asarray(freqs).reshape(-1)
            if freqs.dtype.kind not in "fiu":
                raise InputError(f"{path}: '{FREQUENCIES_ATTR}' must be numeric")
            if not np.all(np.isfinite(freqs) & (freqs > 0)):
                raise InputError(f"{path}: {FREQUENCIES_ATTR} {freqs.tolist()} must be "
                                 f"positive and finite")
        return _checked_frame(iq, frame_frequencies(freqs, iq.shape[0], frequencies_hz, path),
                              arrays, path)
    if kind == "npy":
        iq = _frame_iq(read_npy(path), path)
        return _checked_frame(iq, frame_frequencies(None, iq.shape[0], frequencies_hz, path), {},
                              path)
    raise InputError(f"{path}: unsupported frame format '{suffix}' "
                     f"(supported: {', '.join(FRAME_EXTENSIONS)}, FLAT raw)")


def _frame_iq(iq, where) -> np.ndarray:
    """(2, H, W) or (F, 2, H, W) numeric -> (F, 2, H, W); `where` names the source in errors."""
    iq = np.asarray(iq)
    if iq.ndim == 3 and iq.shape[0] == 2:
        iq = iq[None]
    if iq.ndim != 4 or iq.shape[1] != 2:
        raise InputError(f"{where}: I/Q array has shape {iq.shape}; expected (F, 2, H, W)")
    if iq.dtype.kind not in "fiu":
        raise InputError(f"{where}: I/Q array must be numeric, got dtype {iq.dtype}")
    if 0 in iq.shape:
        raise InputError(f"{where}: I/Q array has an empty dimension: shape {iq.shape}")
    return iq


def _checked_frame(iq, freqs, channels, path) -> Frame:
    try:
        return Frame(iq, tuple(freqs), channels)
    except InputError as e:
        raise InputError(f"{path}: {e}") from None


def write_frame(path, frame: Frame, half=(), compression: str = "zip",
                provenance: dict | None = None) -> None:
    """Write a frame as .exr (channels f{k}.I/Q + frame.channels; frequencies in the header
    attribute 'frequencies_hz'; `half` and `compression` as in write_exr) or .npz (keys
    'iq', 'frequencies_hz', channel names). `provenance` (what made the frame) is stored as
    JSON: the EXR header attribute / .npz key PROVENANCE_KEY (read_frame ignores it)."""
    path = Path(path)
    recorded = {} if provenance is None else {PROVENANCE_KEY: json.dumps(provenance,
                                                                          sort_keys=True)}
    suffix = path.suffix.lower()
    if suffix == ".exr":
        channels = {}
        for k in range(frame.iq.shape[0]):
            channels[f"f{k}.I"] = frame.iq[k, 0]
            channels[f"f{k}.Q"] = frame.iq[k, 1]
        for name, a in frame.channels.items():
            if _IQ_NAME.match(name):
                raise InputError(f"frame channel '{name}' clashes with the I/Q channel names")
            channels[name] = a
        write_exr(path, channels, half=half, compression=compression,
                  attrs={FREQUENCIES_ATTR: format_frequencies(frame.frequencies_hz),
                         **recorded})
    elif suffix == ".npz":
        reserved = {"iq", FREQUENCIES_ATTR, PROVENANCE_KEY} & set(frame.channels)
        if reserved:
            raise InputError(f"frame channel names {sorted(reserved)} are reserved in .npz")
        write_npz(path, {"iq": frame.iq,
                         FREQUENCIES_ATTR: np.asarray(frame.frequencies_hz, np.float64),
                         **{k: np.asarray(v) for k, v in recorded.items()},
                         **frame.channels})
    else:
        raise InputError(f"{path}: frames are written as .exr or .npz, not '{suffix}'")


# --- result EXRs -----------------------------------------------------------------------------

def result_channels(result: dict) -> dict:
    """Engine.denoise's result -> the result EXR's channels (docs/FORMATS.md): depth,
    amplitude, valid (0/1), confidence, den.f{k}.I / den.f{k}.Q."""
    channels = {"depth": result["depth"], "amplitude": result["amplitude"],
                "valid": np.asarray(result["valid"]).astype(np.float32),
                "confidence": result["confidence"]}
    for k in range(result["iq"].shape[0]):
        channels[f"den.f{k}.I"] = result["iq"][k, 0]
        channels[f"den.f{k}.Q"] = result["iq"][k, 1]
    return channels


def write_result_exr(path, result: dict, frequencies_hz, extra: dict | None = None,
                     attrs: dict | None = None) -> None:
    """Write Engine.denoise's result as a result EXR (result_channels, plus `extra`
    channels) with the frequencies and `attrs` in its header."""
    channels = {**result_channels(result), **(extra or {})}
    write_exr(path, channels, attrs={**(attrs or {}),
                                     FREQUENCIES_ATTR: format_frequencies(frequencies_hz)})


def _natural_key(path: Path):
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", path.name)]


def list_frames(directory, fmt=None) -> tuple[list, list]:
    """(frame files, skipped files) of a frames folder, each in natural order. With a named
    format `fmt` every file that is not hidden is a frame of that format; without one, files
    without a frame suffix (FRAME_EXTENSIONS, .raw, .bin: a README, a LICENSE) are skipped.
    Hidden files (our temporary files among them) are never frames."""
    directory = Path(directory)
    if not directory.is_dir():
        raise InputError(f"{directory}: not a folder")
    files, skipped = [], []
    for p in directory.iterdir():
        if p.name.startswith(".") or not p.is_file():
            continue
        (files if fmt is not None or frame_format(p) is not None else skipped).append(p)
    if not files:
        named = f"{fmt} frames" if fmt else f"frames ({', '.join(FRAME_EXTENSIONS)}, .raw, .bin)"
        raise InputError(f"{directory}: no {named}")
    return sorted(files, key=_natural_key), sorted(skipped, key=_natural_key)


