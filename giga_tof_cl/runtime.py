"""OpenCL runtime: device discovery and selection, program build with an on-disk binary
cache, tracked buffers. Everything that touches pyopencl directly outside the kernel
wrappers lives here."""
from __future__ import annotations

import atexit
import contextlib
import functools
import hashlib
import importlib.metadata
import logging
import os
import resource
import secrets
import shutil
import stat
import struct
import sys
import tempfile
import warnings
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from giga_tof_cl.errors import DeviceError, InputError, signals_deferred

log = logging.getLogger(__name__)

INSTALL_HINT = ("no OpenCL platform found: install PoCL for the CPU with "
                "`pip install pocl-binary-distribution`, or your GPU vendor's OpenCL driver")
BUILD_OPTIONS = ("-cl-denorms-are-zero", "-cl-mad-enable")
COMMON_HEADER = "common.h"


def _cl():
    _give_caches_a_folder()
    try:
        import pyopencl as cl
    except ImportError as e:  # pragma: no cover - a broken install
        raise DeviceError(f"pyopencl is not importable ({e}); reinstall giga-tof-cl") from e
    _demote_pyopencl_log()
    _register_pip_cpu_runtime(cl)
    return cl


class _DebugOnly(logging.Filter):
    """pyopencl logs at INFO what is compiler chatter to a user ("build program: kernel
    ... was part of a lengthy uncached source build"): those records become DEBUG
    records of ours, shown with --verbose only (never spliced into a progress bar)."""

    def filter(self, record):
        record.levelno, record.levelname = logging.DEBUG, "DEBUG"
        return log.isEnabledFor(logging.DEBUG)


def _demote_pyopencl_log() -> None:
    pyopencl_log = logging.getLogger("pyopencl")
    if not any(isinstance(f, _DebugOnly) for f in pyopencl_log.filters):
        pyopencl_log.addFilter(_DebugOnly())


def kernel_source(filename: str) -> str:
    """The source of kernels/<filename> with the shared header prepended."""
    root = resources.files("giga_tof_cl.kernels")
    header = root.joinpath(COMMON_HEADER)
    path = root.joinpath(filename)
    if not path.is_file():
        raise DeviceError(f"kernel source {filename} not found in {root}")
    text = header.read_text() if header.is_file() else ""
    return f"{text}\n#line 1 \"{filename}\"\n{path.read_text()}"


def _writable_folder(path: Path) -> bool:
    """True when `path` exists or can be created, and a file can be created in it."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".probe-"):
            pass
        return True
    except OSError:
        return False


def pocl_cache_dir() -> Path:
    """Where PoCL keeps its compiled kernels (its own rule: POCL_CACHE_DIR, else
    $XDG_CACHE_HOME/pocl, else ~/.cache/pocl)."""
    if os.environ.get("POCL_CACHE_DIR"):
        return Path(os.environ["POCL_CACHE_DIR"])
    return _user_cache_base() / "pocl"


def _user_cache_base() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME") or Path(os.environ.get("HOME", "/")) / ".cache")


_caches_checked = False


def _give_caches_a_folder() -> None:
    """With a read-only HOME (a container, a service account), PoCL offers no device at
    all, because it cannot create its cache folder (which reads as "no OpenCL device"),
    and pyopencl fails at its first kernel call, because it cannot create its own. Where
    the user did not choose, before either starts: PoCL gets a fresh temporary folder and
    pyopencl runs without its cache (PYOPENCL_NO_CACHE), with one note. A POCL_CACHE_DIR
    the user chose is left alone (and named in the error, see _no_device_message)."""
    global _caches_checked
    if _caches_checked:
        return
    _caches_checked = True
    if "PYOPENCL_NO_CACHE" not in os.environ and "pyopencl" not in sys.modules:
        pytools = _user_cache_base() / "pytools"     # platformdirs' rule on Linux
        if not _writable_folder(pytools):
            os.environ["PYOPENCL_NO_CACHE"] = "1"
            _note_no_cache(f"{_unwritable(pytools)} is not writable")
    if os.environ.get("POCL_CACHE_DIR") or _writable_folder(pocl_cache_dir()):
        return
    unwritable = pocl_cache_dir()
    tmp = tempfile.mkdtemp(prefix="giga-tof-pocl-")
    atexit.register(shutil.rmtree, tmp, ignore_errors=True)
    os.environ["POCL_CACHE_DIR"] = tmp
    _note_no_cache(f"{_unwritable(unwritable)} is not writable")


def _unwritable(path: Path) -> Path:
    """The user cache folder itself where that is what cannot be written (the usual
    cause: a read-only HOME), else `path`."""
    base = _user_cache_base()
    return base if path.is_relative_to(base) and not _writable_folder(base) else path


_cache_noted = False


def _note_no_cache(why: str) -> None:
    """One note a process, whichever cache (PoCL's, ours) turns out unwritable first."""
    global _cache_noted
    if not _cache_noted:
        _cache_noted = True
        log.warning("note: kernel cache off (%s): compiled kernels are not kept for the next "
                    "run; set XDG_CACHE_HOME (or GIGA_TOF_CACHE_DIR and POCL_CACHE_DIR) to a "
                    "writable folder", why)


def _no_device_message(what: str) -> str:
    """INSTALL_HINT, unless the cause is PoCL's unwritable cache folder."""
    chosen = os.environ.get("POCL_CACHE_DIR")
    if chosen and not _writable_folder(Path(chosen)):
        return (f"no OpenCL device: PoCL cannot create its kernel cache in {chosen} "
                f"(POCL_CACHE_DIR): set POCL_CACHE_DIR to a writable folder")
    return INSTALL_HINT.replace("no OpenCL platform", what)


# -- Intel's CPU runtime from pip, beside the system's drivers ------------------------------------
# The pip PoCL (3.0, LLVM 14) compiles for the CPUs LLVM 14 knows; on a newer one (AMD Zen 5,
# CPU family 26, among them) LLVM names it "generic" and every build fails with "unknown
# target CPU 'generic'". Intel's CPU runtime (pip: intel-opencl-rt, the `intel-cpu` extra)
# runs on any x86-64 CPU with AVX2. pip puts its library in the environment's lib/ folder,
# where no ICD loader looks: it is added to the loader's list here, after every driver the
# system registers, before the loader first reads that list (at the first platform query).
PIP_CPU_RUNTIME_PACKAGE = "intel-opencl-rt"
SYSTEM_VENDORS = Path("/etc/OpenCL/vendors")
_registered_cpu_runtime: str | None = None
_registration_checked = False


def pip_cpu_runtime() -> Path | None:
    """The library of Intel's CPU runtime where pip installed it (any environment on the
    path: its package's file list says where), else None."""
    try:
        dist = importlib.metadata.distribution(PIP_CPU_RUNTIME_PACKAGE)
    except importlib.metadata.PackageNotFoundError:
        return None
    for f in dist.files or ():
        if f.name == "libintelocl.so":
            path = Path(dist.locate_file(f)).resolve()
            if path.is_file():
                return path
    return None


def _icd_libraries(folder: Path) -> list[str]:
    """The libraries the .icd files of a vendors folder name (their first line)."""
    libs = []
    for icd in sorted(folder.glob("*.icd")) if folder.is_dir() else []:
        with contextlib.suppress(OSError, UnicodeDecodeError):
            lines = icd.read_text().split("\n")
            if lines[0].strip():
                libs.append(lines[0].strip())
    return libs


def _register_pip_cpu_runtime(cl) -> None:
    """Add pip_cpu_runtime() to the ICD loader's libraries (OCL_ICD_FILENAMES, which replaces
    the vendors folder: so that folder's libraries are listed first), once, where it is
    installed and the user chose no list of their own (OCL_ICD_VENDORS, OCL_ICD_FILENAMES).
    The loader reads the variable once, at its first query, which is made here; then the
    variable goes again, so that no child process inherits a list that overrides its own."""
    global _registered_cpu_runtime, _registration_checked
    if (_registration_checked or os.environ.get("OCL_ICD_VENDORS")
            or os.environ.get("OCL_ICD_FILENAMES")):
        return
    _registration_checked = True
    library = pip_cpu_runtime()
    if library is None:
        return
    vendors = Path(os.environ.get("OPENCL_VENDOR_PATH") or SYSTEM_VENDORS)
    system = _icd_libraries(vendors)
    if any(Path(lib).name.startswith("libintelocl") for lib in system):
        return      # the system has Intel's CPU runtime itself
    os.environ["OCL_ICD_FILENAMES"] = ":".join([*system, str(library)])
    try:
        with contextlib.suppress(cl.Error):
            cl.get_platforms()
    finally:
        del os.environ["OCL_ICD_FILENAMES"]
    _registered_cpu_runtime = "Intel(R) OpenCL"


def registered_cpu_runtime(platform) -> bool:
    """Whether `platform` is the pip CPU runtime _register_pip_cpu_runtime added."""
    return _registered_cpu_runtime is not None and platform.name.strip() == _registered_cpu_runtime


def platforms():
    cl = _cl()
    try:
        found = cl.get_platforms()
    except cl.Error:
        found = []
    if not found:
        raise DeviceError(_no_device_message("no OpenCL platform"))
    return found


@dataclass(frozen=True)
class DeviceInfo:
    index: str  # "P:D"
    platform: str
    device: str
    type: str
    compute_units: int
    global_mem_mb: int
    max_alloc_mb: int
    max_work_group_size: int
    fp16: bool
    fp64: bool
    opencl_c_version: str
    driver_version: str
    vendor: str = ""
    kind: str = ""      # device_kind: GPU, CPU, accelerator, other or software

    def as_dict(self):
        return asdict(self)


def _device_type(bits: int) -> str:
    cl = _cl()
    names = [n for n, flag in (("GPU", cl.device_type.GPU), ("CPU", cl.device_type.CPU),
                               ("ACCELERATOR", cl.device_type.ACCELERATOR)) if bits & flag]
    return "|".join(names) or "OTHER"


def _describe(pi: int, di: int, platform, device) -> DeviceInfo:
    ext = device.extensions.split()
    return DeviceInfo(
        index=f"{pi}:{di}",
        platform=platform.name.strip(),
        device=device.name.strip(),
        type=_device_type(device.type),
        compute_units=device.max_compute_units,
        global_mem_mb=device.global_mem_size // 2**20,
        max_alloc_mb=device.max_mem_alloc_size // 2**20,
        max_work_group_size=device.max_work_group_size,
        fp16="cl_khr_fp16" in ext,
        fp64="cl_khr_fp64" in ext,
        opencl_c_version=device.opencl_c_version.strip(),
        driver_version=device.driver_version.strip(),
        vendor=device.vendor.strip(),
        kind=device_kind(platform, device),
    )


def _all_devices():
    out = []
    for pi, p in enumerate(platforms()):
        try:
            devices = p.get_devices()
        except _cl().Error:
            devices = []
        out.extend((pi, di, p, d) for di, d in enumerate(devices))
    if not out:
        raise DeviceError(_no_device_message("no OpenCL device"))
    return out


def list_devices() -> list[DeviceInfo]:
    return [_describe(*entry) for entry in _all_devices()]


# -- the default device -----------------------------------------------------------------------
# Simulators, emulators and software renderers present themselves as ordinary devices
# (Oclgrind as a GPU, CPU and accelerator at once, Mesa's llvmpipe through rusticl as a CPU,
# Intel's FPGA emulator as an accelerator) and run the engine 100-1000x slower than the
# hardware beside them: they are the default only where nothing else exists, or by name.
SOFTWARE_NAMES = ("oclgrind", "llvmpipe", "softpipe", "lavapipe", "swiftshader", "emulat",
                  "simulat")
KIND_ORDER = ("GPU", "CPU", "accelerator", "other", "software")
_DEFAULT_REASONS = {
    "GPU": "the first hardware GPU",
    "CPU": "no hardware GPU: the first CPU",
    "accelerator": "no GPU or CPU: the first accelerator",
    "other": "no GPU, CPU or accelerator: the first device",
    "software": "only simulators or software renderers are installed: the first of them",
}


def device_kind(platform, device) -> str:
    """GPU, CPU, accelerator or other (CL_DEVICE_TYPE) for hardware; software for a simulator,
    emulator or software renderer (by platform, device or vendor name, or a device that
    claims more than one of the GPU, CPU and accelerator types, as no hardware does)."""
    cl = _cl()
    names = f"{platform.name} {platform.vendor} {device.name} {device.vendor}".lower()
    bits = device.type
    types = [flag for flag in (cl.device_type.GPU, cl.device_type.CPU,
                               cl.device_type.ACCELERATOR) if bits & flag]
    if any(word in names for word in SOFTWARE_NAMES) or len(types) > 1:
        return "software"
    if bits & cl.device_type.GPU:
        return "GPU"
    if bits & cl.device_type.CPU:
        return "CPU"
    return "accelerator" if bits & cl.device_type.ACCELERATOR else "other"


# A device can be listed and still compile nothing (the pip PoCL on a CPU its LLVM does not
# know): the default is the best one that builds this, tried once a process per device.
PROBE_SOURCE = "__kernel void probe(__global float *a) { a[get_global_id(0)] = 1.0f; }"
UNKNOWN_CPU_HINT = ("its compiler does not know this CPU: install Intel's CPU runtime "
                    "(pip install 'giga-tof-cl[intel-cpu]') or a newer PoCL")
_build_problems: dict = {}


def _build_error_line(text: str) -> str:
    """The first compiler error of a build log, else its last non-empty line."""
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    errors = [line for line in lines if "error:" in line]
    return (errors or lines or ["build failed"])[0]


def _unknown_cpu(text: str) -> bool:
    return "unknown target cpu" in text.lower()


def build_problem(device) -> str | None:
    """None where `device` compiles a trivial kernel, else why not, in one line."""
    key = (device.platform.name, device.name, device.driver_version)
    if key not in _build_problems:
        cl = _cl()
        try:
            with _compiler_output("probe"):
                cl.Program(cl.Context([device]), PROBE_SOURCE).build(
                    options=list(BUILD_OPTIONS), cache_dir=False)
            _build_problems[key] = None
        except cl.Error as e:
            _build_problems[key] = (f"{device.name.strip()} ({device.platform.name.strip()} "
                                    f"{device.driver_version.strip()}) compiles no kernel: "
                                    f"{_build_error_line(str(e))}")
    return _build_problems[key]


def choose_device(spec: str | None = None):
    """((platform index, device index, platform, device), why) for `spec`: "P:D" indices or
    a case-insensitive substring of platform or device name (the first match); None falls
    back to $GIGA_TOF_DEVICE, then the first device of the best kind in KIND_ORDER (hardware
    GPUs, then CPUs, accelerators, others; simulators and software renderers last)."""
    source = ""
    if spec is None and os.environ.get("GIGA_TOF_DEVICE"):
        spec, source = os.environ["GIGA_TOF_DEVICE"], " (from GIGA_TOF_DEVICE)"
    entries = _all_devices()
    if spec is None:
        kinds = [device_kind(p, d) for _, _, p, d in entries]
        order = sorted(range(len(entries)), key=lambda i: (
            KIND_ORDER.index(kinds[i]), registered_cpu_runtime(entries[i][2]), i))
        skipped = []
        for i in order:
            problem = build_problem(entries[i][3])
            if problem is None:
                why = _DEFAULT_REASONS[kinds[i]]
                if skipped:
                    why += f" that compiles kernels (skipped: {'; '.join(skipped)})"
                return entries[i], why
            skipped.append(problem)
        hint = f"; {UNKNOWN_CPU_HINT}" if any(_unknown_cpu(p) for p in skipped) else ""
        raise DeviceError(f"no OpenCL device here compiles kernels: {'; '.join(skipped)}{hint}")
    spec = spec.strip()
    why = f"named by GIGA_TOF_DEVICE={spec}" if source else f"named by '{spec}'"
    if ":" in spec and all(part.isdigit() for part in spec.split(":", 1)):
        pi, di = (int(x) for x in spec.split(":", 1))
        for entry in entries:
            if entry[:2] == (pi, di):
                return entry, why
    else:
        needle = spec.lower()
        for entry in entries:
            if needle in entry[3].name.lower() or needle in entry[2].name.lower():
                return entry, why
    known = ", ".join(f"{pi}:{di} {d.name.strip()}" for pi, di, _, d in entries)
    raise DeviceError(f"no OpenCL device matches '{spec}'{source} (available: {known})")


def select_device(spec: str | None = None):
    """The device choose_device picks for `spec`."""
    return choose_device(spec)[0][3]


def cache_dir() -> Path:
    root = os.environ.get("GIGA_TOF_CACHE_DIR")
    if root:
        return Path(root)
    return _user_cache_base() / "giga-tof-cl"


# -- the binary cache -----------------------------------------------------------------------
# A driver handed a damaged binary may crash the process (PoCL segfaults on a truncated
# one; rusticl panics on any bad one), and one compiled from another source fails only at
# kernel creation. So an entry is only ever handed over after its own header proves it
# whole and ours: magic, format version, the cache key it was written under (an entry
# copied over another name does not match), the payload length and its SHA-256.
CACHE_MAGIC = b"GTCLBIN\0"
MAX_CACHE_ENTRY = 1 << 30      # program binaries are a few MB
CACHE_VERSION = 1
_HEADER = struct.Struct("<8sI32sQ32s")    # magic, version, key, payload length, sha256


def pack_cache_entry(key: str, binary: bytes) -> bytes:
    return _HEADER.pack(CACHE_MAGIC, CACHE_VERSION, bytes.fromhex(key), len(binary),
                        hashlib.sha256(binary).digest()) + binary


def unpack_cache_entry(key: str, raw: bytes) -> bytes | None:
    """The binary of a whole entry written under `key`, else None (why: debug log)."""
    if len(raw) < _HEADER.size:
        problem = f"{len(raw)} bytes, shorter than its header"
    else:
        magic, version, entry_key, length, digest = _HEADER.unpack_from(raw)
        binary = raw[_HEADER.size:]
        if magic != CACHE_MAGIC or version != CACHE_VERSION:
            problem = "not an entry of this cache format"
        elif entry_key != bytes.fromhex(key):
            problem = "written under another key"
        elif length != len(binary):
            problem = f"payload of {len(binary)} bytes, header says {length}"
        elif hashlib.sha256(binary).digest() != digest:
            problem = "checksum mismatch"
        else:
            return binary
    log.debug("kernel cache entry %s unusable (%s); rebuilding", key[:12], problem)
    return None


@contextlib.contextmanager
def _compiler_output(filename: str):
    """pyopencl warns (on stderr) whenever a build log is not empty, which compilers fill
    with remarks on a successful build too: those go to the debug log, not the user."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield
    for w in caught:
        if type(w.message).__name__ == "CompilerWarning":
            log.debug("compiler output for %s: %s", filename, w.message)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)


class BinaryCache:
    """The on-disk program binary cache of one folder. Entries are written atomically (a
    temporary file in the folder, then os.replace) and validated on read. A folder that
    cannot be created or written turns the cache off with one note; a write that fails
    (a full disk) removes its temporary file, and the program goes on without the entry."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.enabled = True
        self._swept = False

    def _disable(self, why: str) -> None:
        self.enabled = False
        _note_no_cache(f"{self.folder}: {why}")

    def path(self, key: str) -> Path:
        return self.folder / f"{key}.bin"

    def read(self, key: str) -> bytes | None:
        if not self.enabled:
            return None
        self._sweep()
        try:
            with open(self.path(key), "rb") as fh:
                info = os.fstat(fh.fileno())
                # a regular file of a plausible size only (a link to /dev/zero never ends)
                if not stat.S_ISREG(info.st_mode) or info.st_size > MAX_CACHE_ENTRY:
                    log.debug("kernel cache entry %s is not a plausible file", key[:12])
                    return None
                raw = fh.read(info.st_size)
        except OSError:        # missing (the usual miss) or unreadable: rebuild
            return None
        return unpack_cache_entry(key, raw)

    def write(self, key: str, binary: bytes) -> None:
        if not self.enabled:
            return
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            self._disable(f"cannot create the folder ({e.strerror or e})")
            return
        self._sweep()
        tmp = self.folder / f".{key}.tmp-{os.getpid()}-{secrets.token_hex(4)}"
        try:
            with open(tmp, "wb") as fh:
                fh.write(pack_cache_entry(key, binary))
            os.replace(tmp, self.path(key))
        except BaseException as e:
            with contextlib.suppress(OSError):
                tmp.unlink()
            if not isinstance(e, OSError):
                raise
            self._disable(f"cannot write ({e.strerror or e})")

    def _sweep(self) -> None:
        """Remove temporary files that processes killed mid-write left (once a process)."""
        from giga_tof_cl.io import remove_stale_temp_files

        if self._swept:
            return
        self._swept = True
        with contextlib.suppress(OSError):     # no folder yet: nothing to sweep
            remove_stale_temp_files(self.folder, keep_own=True)


def _options(defines: dict | None) -> list[str]:
    opts = list(BUILD_OPTIONS)
    for key in sorted(defines or {}):
        value = defines[key]
        if isinstance(value, bool):
            value = int(value)
        if isinstance(value, float):
            value = f"{value!r}f"
        opts.append(f"-D{key}={value}")
    return opts


# -- host memory ----------------------------------------------------------------------------

def _meminfo_available() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _vm_size() -> int:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return 0


def _cgroup_available() -> int | None:
    """memory.max - memory.current of this process's cgroup (v2), where a limit is set."""
    try:
        rel = Path("/proc/self/cgroup").read_text().splitlines()[0].split(":", 2)[2]
        folder = Path("/sys/fs/cgroup") / rel.lstrip("/")
        limit = (folder / "memory.max").read_text().strip()
        if limit == "max":
            return None
        return int(limit) - int((folder / "memory.current").read_text())
    except (OSError, ValueError, IndexError):
        return None


# Under an address-space limit, what the driver maps beside the buffers: its compiler and
# worker threads. Intel's CPU runtime grew a process by about 150 MB beyond the buffers at
# its first 320x240 frame, and its compiler aborts the process (std::bad_alloc) where the
# limit leaves it less, between two buffer checks that both passed.
ADDRESS_SPACE_RESERVE = 256 << 20


def available_host_memory() -> tuple[int, str] | None:
    """(bytes this process can still allocate, where that figure comes from): the least of
    MemAvailable, the room under the address-space limit (RLIMIT_AS, `ulimit -v`) and the
    cgroup's memory limit; None where none of them can be read."""
    figures = []
    available = _meminfo_available()
    if available is not None:
        figures.append((available, "MemAvailable in /proc/meminfo"))
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY:
        figures.append((max(soft - _vm_size() - ADDRESS_SPACE_RESERVE, 0),
                        "the address-space limit (ulimit -v)"))
    cgroup = _cgroup_available()
    if cgroup is not None:
        figures.append((max(cgroup, 0), "the cgroup memory limit"))
    return min(figures) if figures else None


def check_host_memory(nbytes: int, what: str, error=InputError) -> None:
    """Raise `error` naming `what` when `nbytes` more host memory is not available."""
    room = available_host_memory()
    if room is not None and nbytes > room[0]:
        raise error(f"{what}: {_gib(nbytes)} more memory needed, {_gib(room[0])} available "
                    f"({room[1]})")


def _gib(nbytes: int) -> str:
    return f"{nbytes / 2**30:.2f} GiB" if nbytes >= 2**28 else f"{nbytes / 2**20:.1f} MiB"


class Runtime:
    """One device, one context, one in-order profiling queue, cached programs and kernels,
    tracked buffers."""

    def __init__(self, device=None):
        cl = _cl()
        self.cl = cl
        self.device = device if device is not None and not isinstance(device, str) \
            else select_device(device)
        self.ctx = cl.Context([self.device])
        self.queue = cl.CommandQueue(
            self.ctx, properties=cl.command_queue_properties.PROFILING_ENABLE)
        self._programs: dict = {}
        self._kernels: dict = {}
        self._buffers: dict[int, object] = {}
        # Buffers created but never written: drivers (PoCL among them) back a buffer with
        # memory only at its first use, so a too-large set of them fails only then, as a
        # crash. check_memory weighs these before anything touches them.
        self._untouched: dict[int, int] = {}
        self.allocated_bytes = 0
        self.cache_hits = 0
        self.cache_misses = 0
        # When a list, every launch through Kernel appends (name, event, work) here.
        self.trace: list | None = None

    # -- programs --------------------------------------------------------------------
    def _cache_key(self, source: str, options: list[str]) -> str:
        h = hashlib.sha256()
        for part in (source, self.device.name, self.device.platform.name,
                     self.device.driver_version, self.device.version, " ".join(options)):
            h.update(part.encode())
            h.update(b"\0")
        return h.hexdigest()

    def program(self, filename: str, defines: dict | None = None):
        key = (filename, tuple(sorted((defines or {}).items())))
        prog = self._programs.get(key)
        if prog is None:
            with signals_deferred():    # a signal waits for the build (and cache write)
                prog = self._build(filename, _options(defines))
            self._programs[key] = prog
        return prog

    def _build(self, filename: str, options: list[str]):
        cl = self.cl
        source = kernel_source(filename)
        key = self._cache_key(source, options)
        cache = self._binary_cache()
        binary = cache.read(key)
        if binary is not None:
            try:
                prog = cl.Program(self.ctx, [self.device], [binary])
                with _compiler_output(filename):
                    prog.build(options=options)
                self.cache_hits += 1
                return prog
            except cl.Error as e:  # a whole entry this driver no longer takes: rebuild
                log.debug("kernel cache entry %s refused by the driver (%s); rebuilding",
                          key[:12], e)
        if not self.cache_misses and cache.enabled and not _cache_noted:
            # the first cold build of this runtime: say why it waits (with the cache off,
            # its note has said it already)
            log.info("compiling kernels for %s (first run only: they are cached afterwards)",
                     self.device.name.strip())
        try:
            with _compiler_output(filename):
                prog = cl.Program(self.ctx, source).build(options=options, cache_dir=False)
        except cl.Error as e:  # pyopencl's message carries the compiler's build log
            if _unknown_cpu(str(e)):
                raise DeviceError(f"kernel build failed for {filename} on "
                                  f"{self.device.name.strip()} ({_build_error_line(str(e))}): "
                                  f"{UNKNOWN_CPU_HINT}") from None
            raise DeviceError(f"kernel build failed for {filename} on {self.device.name.strip()} "
                              f"(options {' '.join(options)}):\n{str(e).strip()}") from None
        self.cache_misses += 1
        cache.write(key, prog.binaries[0])
        return prog

    def _binary_cache(self) -> BinaryCache:
        folder = cache_dir()
        cache = _CACHES.get(folder)
        if cache is None:
            cache = _CACHES[folder] = BinaryCache(folder)
        return cache

    def kernel(self, filename: str, name: str, defines: dict | None = None) -> Kernel:
        key = (filename, name, tuple(sorted((defines or {}).items())))
        k = self._kernels.get(key)
        if k is None:
            k = self._kernels[key] = self.new_kernel(filename, name, defines)
        return k

    def new_kernel(self, filename: str, name: str, defines: dict | None = None):
        """A Kernel object of one's own (for callers that set arguments once and reuse). A
        program that built but holds no such kernel is one DeviceError: with PoCL, its own
        kernel cache damaged (truncated entries gave INVALID_KERNEL_NAME)."""
        with signals_deferred():    # pyopencl builds its own objects and caches here
            program = self.program(filename, defines)
            try:
                return Kernel(self, self.cl.Kernel(program, name), name)
            except self.cl.Error as e:
                hint = ""
                if "portable computing language" in self.device.platform.name.lower():
                    hint = (f"; PoCL's kernel cache may be damaged: remove {pocl_cache_dir()} "
                            f"and run again")
                raise DeviceError(f"cannot create kernel {name} of {filename} on "
                                  f"{self.device.name.strip()} ({str(e).strip()}){hint}") from None

    # -- buffers ---------------------------------------------------------------------
    def alloc(self, nbytes: int, zero: bool = False):
        nbytes = max(int(nbytes), 4)
        free = self.device.global_mem_size - self.allocated_bytes
        if nbytes > self.device.max_mem_alloc_size or nbytes > free:
            raise DeviceError(
                f"not enough device memory on {self.device.name.strip()}: need {nbytes / 2**20:.1f} "
                f"MiB more, {free / 2**20:.1f} MiB free, max single buffer "
                f"{self.device.max_mem_alloc_size / 2**20:.1f} MiB")
        if self.shares_host_memory:   # with the buffers made but not yet backed by memory
            check_host_memory(sum(self._untouched.values()) + nbytes,
                              f"not enough memory on {self.device.name.strip()} for its buffers",
                              DeviceError)
        buf = self.cl.Buffer(self.ctx, self.cl.mem_flags.READ_WRITE, nbytes)
        if zero:
            self.cl.enqueue_fill_buffer(self.queue, buf, np.float32(0), 0, nbytes)
        else:
            self._untouched[id(buf)] = nbytes
        self._buffers[id(buf)] = buf
        self.allocated_bytes += nbytes
        return buf

    def adopt(self, buf) -> None:
        """Track a buffer made outside alloc (a host-pointer buffer: ops.HostArray) as alloc
        tracks its own: free and release release it, allocated_bytes counts it."""
        self._buffers[id(buf)] = buf
        self.allocated_bytes += buf.size

    def upload(self, array: np.ndarray):
        array = np.ascontiguousarray(array)
        buf = self.alloc(array.nbytes)
        self._untouched.pop(id(buf), None)
        self.cl.enqueue_copy(self.queue, buf, array)
        return buf

    @functools.cached_property
    def shares_host_memory(self) -> bool:
        """True where device buffers live in host RAM (a CPU device, an integrated GPU)."""
        cl = self.cl
        if self.device.type & cl.device_type.CPU:
            return True
        try:
            return bool(self.device.host_unified_memory)
        except (cl.Error, AttributeError):   # OpenCL 3.0 devices may not report it
            return False

    def check_memory(self, what: str, host_bytes: int = 0) -> None:
        """Before the first use of freshly allocated buffers: raise DeviceError naming
        `what` when they (on a device that shares host memory) plus `host_bytes` of host
        arrays do not fit in the host memory actually available (available_host_memory).
        Device memory itself is checked by alloc, buffer by buffer."""
        fresh = sum(self._untouched.values())
        self._untouched.clear()     # from here on they are in use (or about to be)
        need = int(host_bytes) + (fresh if self.shares_host_memory else 0)
        check_host_memory(need, f"not enough memory on {self.device.name.strip()} for {what}",
                          DeviceError)

    def download(self, buf, shape, dtype=np.float32) -> np.ndarray:
        out = np.empty(shape, dtype)
        self.cl.enqueue_copy(self.queue, out, buf)
        return out

    def free(self, buf) -> None:
        self._untouched.pop(id(buf), None)
        if self._buffers.pop(id(buf), None) is not None:
            self.allocated_bytes -= buf.size
            buf.release()

    def release(self) -> None:
        """Release every buffer this runtime allocated (programs and kernels stay)."""
        self.queue.finish()
        for buf in list(self._buffers.values()):
            buf.release()
        self._buffers.clear()
        self._untouched.clear()
        self.allocated_bytes = 0

    def owns(self, buf) -> bool:
        """True while `buf` is a live buffer of this runtime (not freed or released)."""
        return buf is not None and self._buffers.get(id(buf)) is buf

    @property
    def live_buffers(self) -> int:
        return len(self._buffers)

    def info(self) -> DeviceInfo:
        p = self.device.platform
        for pi, di, plat, d in _all_devices():
            if d == self.device:
                return _describe(pi, di, plat, d)
        return _describe(-1, -1, p, self.device)


class Kernel:
    """A cl.Kernel that records its launches' events while `Runtime.trace` is a list.
    Called like a pyopencl kernel: `k(queue, global_size, local_size, *args)`; other
    attributes (set_args, set_scalar_arg_dtypes, ...) pass through."""

    def __init__(self, rt: Runtime, kernel, name: str):
        self._rt = rt
        self.kernel = kernel
        self.name = name

    def __call__(self, queue, global_size, local_size, *args, wait_for=None, work=None):
        event = self.kernel(queue, global_size, local_size, *args, wait_for=wait_for)
        if self._rt.trace is not None:
            self._rt.trace.append((self.name, event, work))
        return event

    def enqueue(self, queue, global_size, local_size, wait_for=None, work=None):
        """Launch with arguments already set (set_args once, enqueue every frame)."""
        event = self._rt.cl.enqueue_nd_range_kernel(queue, self.kernel, global_size, local_size,
                                                    wait_for=wait_for)
        if self._rt.trace is not None:
            self._rt.trace.append((self.name, event, work))
        return event

    def __getattr__(self, attr):
        return getattr(self.kernel, attr)


_RUNTIMES: dict = {}
_CACHES: dict = {}      # folder -> BinaryCache (the folder follows GIGA_TOF_CACHE_DIR)


def get_runtime(device=None) -> Runtime:
    """One shared Runtime per device spec (engines share programs and kernels)."""
    key = device if device is None or isinstance(device, str) else id(device)
    rt = _RUNTIMES.get(key)
    if rt is None:
        rt = _RUNTIMES[key] = Runtime(device)
    return rt
