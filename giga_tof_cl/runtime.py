"""OpenCL runtime: device discovery and selection, program build with an on-disk binary
cache, tracked buffers. Everything that touches pyopencl directly outside the kernel
wrappers lives here."""
from __future__ import annotations

import hashlib
import logging
import os
import threading
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from giga_tof_cl.errors import DeviceError

log = logging.getLogger(__name__)

INSTALL_HINT = ("no OpenCL platform found: install PoCL for the CPU with "
                "`pip install pocl-binary-distribution`, or your GPU vendor's OpenCL driver")
BUILD_OPTIONS = ("-cl-denorms-are-zero", "-cl-mad-enable")
COMMON_HEADER = "common.h"


def _cl():
    try:
        import pyopencl as cl
    except ImportError as e:  # pragma: no cover - a broken install
        raise DeviceError(f"pyopencl is not importable ({e}); reinstall giga-tof-cl") from e
    return cl


def kernel_source(filename: str) -> str:
    """The source of kernels/<filename> with the shared header prepended."""
    root = resources.files("giga_tof_cl.kernels")
    header = root.joinpath(COMMON_HEADER)
    path = root.joinpath(filename)
    if not path.is_file():
        raise DeviceError(f"kernel source {filename} not found in {root}")
    text = header.read_text() if header.is_file() else ""
    return f"{text}\n#line 1 \"{filename}\"\n{path.read_text()}"


def platforms():
    cl = _cl()
    try:
        found = cl.get_platforms()
    except cl.Error:
        found = []
    if not found:
        raise DeviceError(INSTALL_HINT)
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
        raise DeviceError(INSTALL_HINT.replace("no OpenCL platform", "no OpenCL device"))
    return out


def list_devices() -> list[DeviceInfo]:
    return [_describe(*entry) for entry in _all_devices()]


def select_device(spec: str | None = None):
    """`spec`: "P:D" indices or a case-insensitive substring of platform or device name;
    None falls back to $GIGA_TOF_DEVICE, then the first GPU, then the first CPU."""
    cl = _cl()
    spec = spec if spec is not None else os.environ.get("GIGA_TOF_DEVICE") or None
    entries = _all_devices()
    if spec is None:
        for wanted in (cl.device_type.GPU, cl.device_type.CPU):
            for _, _, _, d in entries:
                if d.type & wanted:
                    return d
        return entries[0][3]
    spec = spec.strip()
    if ":" in spec and all(part.isdigit() for part in spec.split(":", 1)):
        pi, di = (int(x) for x in spec.split(":", 1))
        for p_i, d_i, _, d in entries:
            if (p_i, d_i) == (pi, di):
                return d
    else:
        needle = spec.lower()
        for _, _, p, d in entries:
            if needle in d.name.lower() or needle in p.name.lower():
                return d
    known = ", ".join(f"{pi}:{di} {d.name.strip()}" for pi, di, _, d in entries)
    raise DeviceError(f"no OpenCL device matches '{spec}' (available: {known})")


def cache_dir() -> Path:
    root = os.environ.get("GIGA_TOF_CACHE_DIR")
    if root:
        return Path(root)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "giga-tof-cl"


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
            prog = self._build(filename, _options(defines))
            self._programs[key] = prog
        return prog

    def _build(self, filename: str, options: list[str]):
        cl = self.cl
        source = kernel_source(filename)
        path = cache_dir() / f"{self._cache_key(source, options)}.bin"
        if path.is_file():
            try:
                prog = cl.Program(self.ctx, [self.device], [path.read_bytes()])
                prog.build(options=options)
                self.cache_hits += 1
                return prog
            except cl.Error as e:  # stale or corrupt cache entry: rebuild from source
                log.debug("binary cache entry %s unusable (%s); rebuilding", path.name, e)
        try:
            prog = cl.Program(self.ctx, source).build(options=options, cache_dir=False)
        except cl.Error as e:  # pyopencl's message carries the compiler's build log
            raise DeviceError(f"kernel build failed for {filename} on {self.device.name.strip()} "
                              f"(options {' '.join(options)}):\n{str(e).strip()}") from None
        self.cache_misses += 1
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".tmp{os.getpid()}.{threading.get_ident()}")
            tmp.write_bytes(prog.binaries[0])
            os.replace(tmp, path)
        except OSError as e:  # a read-only cache only costs time
            log.debug("could not write binary cache %s: %s", path, e)
        return prog

    def kernel(self, filename: str, name: str, defines: dict | None = None) -> Kernel:
        key = (filename, name, tuple(sorted((defines or {}).items())))
        k = self._kernels.get(key)
        if k is None:
            k = Kernel(self, getattr(self.program(filename, defines), name), name)
            self._kernels[key] = k
        return k

    def new_kernel(self, filename: str, name: str, defines: dict | None = None):
        """A Kernel object of one's own (for callers that set arguments once and reuse)."""
        return Kernel(self, self.cl.Kernel(self.program(filename, defines), name), name)

    # -- buffers ---------------------------------------------------------------------
    def alloc(self, nbytes: int, zero: bool = False):
        nbytes = max(int(nbytes), 4)
        free = self.device.global_mem_size - self.allocated_bytes
        if nbytes > self.device.max_mem_alloc_size or nbytes > free:
            raise DeviceError(
                f"not enough device memory on {self.device.name.strip()}: need {nbytes / 2**20:.1f} "
                f"MiB more, {free / 2**20:.1f} MiB free, max single buffer "
                f"{self.device.max_mem_alloc_size / 2**20:.1f} MiB")
        buf = self.cl.Buffer(self.ctx, self.cl.mem_flags.READ_WRITE, nbytes)
        if zero:
            self.cl.enqueue_fill_buffer(self.queue, buf, np.float32(0), 0, nbytes)
        self._buffers[id(buf)] = buf
        self.allocated_bytes += nbytes
        return buf

    def upload(self, array: np.ndarray):
        array = np.ascontiguousarray(array)
        buf = self.alloc(array.nbytes)
        self.cl.enqueue_copy(self.queue, buf, array)
        return buf

    def download(self, buf, shape, dtype=np.float32) -> np.ndarray:
        out = np.empty(shape, dtype)
        self.cl.enqueue_copy(self.queue, out, buf)
        return out

    def free(self, buf) -> None:
        if self._buffers.pop(id(buf), None) is not None:
            self.allocated_bytes -= buf.size
            buf.release()

    def release(self) -> None:
        """Release every buffer this runtime allocated (programs and kernels stay)."""
        self.queue.finish()
        for buf in list(self._buffers.values()):
            buf.release()
        self._buffers.clear()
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


def get_runtime(device=None) -> Runtime:
    """One shared Runtime per device spec (engines share programs and kernels)."""
    key = device if device is None or isinstance(device, str) else id(device)
    rt = _RUNTIMES.get(key)
    if rt is None:
        rt = _RUNTIMES[key] = Runtime(device)
    return rt
