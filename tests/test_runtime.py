import logging
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from giga_tof_cl import runtime
from giga_tof_cl.errors import DeviceError
from giga_tof_cl.runtime import Runtime, list_devices, select_device

PROBE = "probe_runtime_test.cl"


def test_list_devices_reports_the_pocl_cpu_device():
    infos = list_devices()
    assert infos, "at least one device"
    cpu = [i for i in infos if "CPU" in i.type]
    assert cpu and cpu[0].compute_units >= 1 and cpu[0].global_mem_mb > 0
    assert cpu[0].opencl_c_version.startswith("OpenCL C")


def test_selection_by_index_and_by_case_insensitive_name():
    first = list_devices()[0]
    assert select_device(first.index).name.strip() == first.device
    assert select_device(first.device.upper()[:6]).name.strip() == first.device
    assert select_device(first.platform.lower()).platform.name.strip() == first.platform


def test_selection_from_environment(monkeypatch):
    first = list_devices()[0]
    monkeypatch.setenv("GIGA_TOF_DEVICE", first.index)
    assert select_device(None).name.strip() == first.device


@pytest.mark.parametrize("spec", ["no-such-device", "7:3"])
def test_unknown_device_spec_is_one_clear_error(spec):
    with pytest.raises(DeviceError, match="no OpenCL device matches"):
        select_device(spec)


def test_no_platform_prints_install_hint_and_exits_1(tmp_path):
    none = str(tmp_path / "no-vendors")  # a vendors folder that does not exist: no ICD loads
    env = dict(os.environ, OCL_ICD_VENDORS=none, OPENCL_VENDOR_PATH=none)
    p = subprocess.run([sys.executable, "-m", "giga_tof_cl", "devices"], env=env,
                       capture_output=True, text=True, check=False)
    assert p.returncode == 1
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "pip install pocl-binary-distribution" in lines[0]


@pytest.fixture
def probe_kernel(tmp_path, monkeypatch):
    """A throwaway kernel file in a temporary kernels folder plus a fresh binary cache."""
    src_dir = tmp_path / "kernels"
    src_dir.mkdir()
    (src_dir / "common.h").write_text(runtime.kernel_source("common.h").split("#line")[0])
    (src_dir / PROBE).write_text(
        "__kernel void scale(__global float *x) { int i = get_global_id(0); x[i] *= FACTOR; }\n")
    (src_dir / "broken.cl").write_text("__kernel void broken(__global float *x) { x[0] = ; }\n")

    def fake_source(filename):
        path = src_dir / filename
        if not path.is_file():
            raise DeviceError(f"kernel source {filename} not found")
        return (src_dir / "common.h").read_text() + path.read_text()

    monkeypatch.setattr(runtime, "kernel_source", fake_source)
    monkeypatch.setenv("GIGA_TOF_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path


def test_defines_reach_the_kernel(probe_kernel):
    rt = Runtime()
    x = np.arange(16, dtype=np.float32)
    buf = rt.upload(x)
    rt.kernel(PROBE, "scale", {"FACTOR": 3.0})(rt.queue, (16,), None, buf)
    np.testing.assert_array_equal(rt.download(buf, 16), 3 * x)
    rt.release()


def test_a_named_device_whose_compiler_does_not_know_the_cpu_fails_in_one_line(probe_kernel):
    """Named explicitly, a device that compiles nothing (the pip PoCL on a CPU its LLVM
    does not know, such as AMD Zen 5) is not passed over: its first build is one line with
    the remedy. Where every device here compiles, there is nothing to name."""
    broken = [d for _, _, _, d in runtime._all_devices()
              if "unknown target CPU" in (runtime.build_problem(d) or "")]
    if not broken:
        pytest.skip("every compiler here knows this CPU")
    with pytest.raises(DeviceError) as e:
        Runtime(broken[0]).program(PROBE, {"FACTOR": 2.0})
    message = str(e.value)
    assert "\n" not in message and "unknown target CPU" in message
    assert "giga-tof-cl[intel-cpu]" in message


def test_second_start_loads_cached_binary_instead_of_compiling(probe_kernel):
    cold = Runtime()
    cold.program(PROBE, {"FACTOR": 2.0})
    assert (cold.cache_misses, cold.cache_hits) == (1, 0)
    assert len(list((probe_kernel / "cache").glob("*.bin"))) == 1
    warm = Runtime()
    warm.program(PROBE, {"FACTOR": 2.0})
    assert (warm.cache_misses, warm.cache_hits) == (0, 1)
    warm.program(PROBE, {"FACTOR": 5.0})  # other options: another cache key
    assert warm.cache_misses == 1


def test_a_cold_build_says_once_that_it_compiles_and_a_warm_start_says_nothing(probe_kernel,
                                                                             caplog):
    caplog.set_level(logging.INFO, logger="giga_tof_cl.runtime")
    cold = Runtime()
    cold.program(PROBE, {"FACTOR": 2.0})
    cold.program(PROBE, {"FACTOR": 3.0})               # a second cold build: no second line
    notes = [r.getMessage() for r in caplog.records if "compiling kernels" in r.getMessage()]
    assert len(notes) == 1 and "first run only" in notes[0]
    caplog.clear()
    Runtime().program(PROBE, {"FACTOR": 2.0})
    assert not [r for r in caplog.records if "compiling kernels" in r.getMessage()]


def test_corrupt_cache_entry_is_rebuilt(probe_kernel):
    Runtime().program(PROBE, {"FACTOR": 2.0})
    (entry,) = (probe_kernel / "cache").glob("*.bin")
    entry.write_bytes(b"garbage")
    rt = Runtime()
    rt.program(PROBE, {"FACTOR": 2.0})
    assert rt.cache_misses == 1


def test_build_failure_names_file_and_includes_log(probe_kernel):
    with pytest.raises(DeviceError, match=r"kernel build failed for broken\.cl") as err:
        Runtime().program("broken.cl")
    assert "error" in str(err.value).lower()


def test_a_kernel_the_built_program_lacks_is_one_device_error_naming_it(probe_kernel):
    """A damaged PoCL kernel cache builds programs without their kernels: creating one gave
    'LogicError: clCreateKernel failed: INVALID_KERNEL_NAME' and nothing to act on."""
    rt = Runtime()
    for make in (rt.kernel, rt.new_kernel):
        with pytest.raises(DeviceError, match=rf"cannot create kernel nothing of {PROBE} on ") \
                as err:
            make(PROBE, "nothing", {"FACTOR": 2.0})
        assert "INVALID_KERNEL_NAME" in str(err.value)
        if "portable computing language" in rt.device.platform.name.lower():
            assert f"remove {runtime.pocl_cache_dir()}" in str(err.value)
    rt.release()


def test_buffers_are_released_deterministically_over_many_frames(own_rt):
    rt = own_rt  # released below: not the session's runtime
    before = (rt.live_buffers, rt.allocated_bytes)
    for _ in range(200):
        buf = rt.alloc(4096)
        rt.free(buf)
    assert (rt.live_buffers, rt.allocated_bytes) == before
    bufs = [rt.alloc(1024) for _ in range(10)]
    assert rt.live_buffers == before[0] + 10
    del bufs
    rt.release()
    assert (rt.live_buffers, rt.allocated_bytes) == (0, 0)


def test_request_larger_than_device_memory_fails_before_allocating(rt):
    with pytest.raises(DeviceError, match="not enough device memory"):
        rt.alloc(rt.device.global_mem_size + 1)


def test_warm_start_is_faster_than_cold_start(probe_kernel):
    t0 = time.perf_counter()
    Runtime().program(PROBE, {"FACTOR": 7.0})
    cold = time.perf_counter() - t0
    t0 = time.perf_counter()
    Runtime().program(PROBE, {"FACTOR": 7.0})
    warm = time.perf_counter() - t0
    # Not a timing assertion on absolute values: the cached path must skip compilation.
    assert warm < cold


# ---------------------------------------------------------------- a damaged binary cache

def _only_entry(folder):
    (entry,) = folder.glob("*.bin")
    return entry


@pytest.mark.parametrize("keep", [0.0, 0.01, 0.5, 0.9])
def test_truncated_cache_entry_is_rebuilt_and_overwritten(probe_kernel, keep):
    """A driver handed a truncated binary can crash the process (PoCL segfaults): the
    entry's own header must catch it first, and the rebuild overwrites it."""
    Runtime().program(PROBE, {"FACTOR": 2.0})
    entry = _only_entry(probe_kernel / "cache")
    whole = entry.read_bytes()
    entry.write_bytes(whole[:int(keep * len(whole))])
    rt = Runtime()
    rt.program(PROBE, {"FACTOR": 2.0})
    assert (rt.cache_misses, rt.cache_hits) == (1, 0)
    rebuilt = entry.read_bytes()    # whole again (bitwise the same on PoCL; Intel's
    assert runtime.unpack_cache_entry(entry.stem, rebuilt) is not None   # binaries differ)
    assert len(rebuilt) > int(keep * len(whole))


def test_entry_of_another_program_copied_over_is_rebuilt(probe_kernel):
    """A whole, self-consistent entry under the wrong name (another program's binary)
    would fail only at kernel creation: the key in its header does not match."""
    Runtime().program(PROBE, {"FACTOR": 2.0})
    Runtime().program(PROBE, {"FACTOR": 3.0})
    a, b = sorted((probe_kernel / "cache").glob("*.bin"))
    a.write_bytes(b.read_bytes())
    for _ in range(2):                      # rebuilt once, then a hit again
        rt = Runtime()
        for factor in (2.0, 3.0):
            prog = rt.program(PROBE, {"FACTOR": factor})
            x = np.ones(4, np.float32)
            buf = rt.upload(x)
            prog.scale(rt.queue, (4,), None, buf)
            np.testing.assert_array_equal(rt.download(buf, 4), factor * x)
            rt.release()
    assert (rt.cache_misses, rt.cache_hits) == (0, 2)


def test_entry_with_a_flipped_bit_or_an_old_headerless_binary_is_rebuilt(probe_kernel):
    rt = Runtime()
    prog = rt.program(PROBE, {"FACTOR": 2.0})
    entry = _only_entry(probe_kernel / "cache")
    raw = bytearray(entry.read_bytes())
    raw[-1] ^= 1
    entry.write_bytes(bytes(raw))
    assert Runtime().program(PROBE, {"FACTOR": 2.0}) is not None
    entry.write_bytes(prog.binaries[0])     # the format before entries had a header
    again = Runtime()
    again.program(PROBE, {"FACTOR": 2.0})
    assert again.cache_misses == 1
    assert runtime.unpack_cache_entry(entry.stem, entry.read_bytes()) is not None


def test_full_disk_leaves_no_temp_file_and_the_program_runs(probe_kernel, monkeypatch, caplog):
    """ENOSPC while writing an entry: the temporary file is removed, the build goes on,
    and the cache says so once (not once a program)."""
    import builtins
    import errno

    real_open = builtins.open

    class FullDisk:
        def __init__(self, fh):
            self.fh = fh

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

        def write(self, data):
            raise OSError(errno.ENOSPC, "No space left on device")

    def full_disk_open(path, mode="r", *a, **kw):
        fh = real_open(path, mode, *a, **kw)
        if "w" in mode and str(path).startswith(str(probe_kernel / "cache")):
            return FullDisk(fh)      # the file exists (zero bytes), no write succeeds
        return fh

    monkeypatch.setattr(runtime, "_cache_noted", False)
    monkeypatch.setattr(builtins, "open", full_disk_open)
    rt = Runtime()
    with caplog.at_level("WARNING", logger="giga_tof_cl.runtime"):
        rt.program(PROBE, {"FACTOR": 2.0})
        rt.program(PROBE, {"FACTOR": 4.0})
    monkeypatch.undo()
    assert rt.cache_misses == 2
    assert list((probe_kernel / "cache").iterdir()) == []
    notes = [r for r in caplog.records if "kernel cache off" in r.getMessage()]
    assert len(notes) == 1 and "No space left" in notes[0].getMessage()


def test_full_tmpfs_leaves_no_zero_byte_file(probe_kernel, monkeypatch):
    """The same on a real full file system, where one can be mounted (root)."""
    target = probe_kernel / "full"
    target.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4k", "tmpfs", str(target)],
                             capture_output=True, check=False).returncode == 0
    if not mounted:
        pytest.skip("cannot mount a tmpfs here")
    try:
        (target / "filler").write_bytes(b"\0" * 4096)
        monkeypatch.setenv("GIGA_TOF_CACHE_DIR", str(target))
        monkeypatch.setattr(runtime, "_CACHES", {})
        Runtime().program(PROBE, {"FACTOR": 2.0})
        assert sorted(p.name for p in target.iterdir()) == ["filler"]
    finally:
        subprocess.run(["umount", str(target)], check=False)


def test_unwritable_cache_folder_turns_the_cache_off_with_one_note(probe_kernel, monkeypatch,
                                                                   caplog):
    blocker = probe_kernel / "a-file"
    blocker.write_text("")          # a folder below a file cannot exist, even for root
    monkeypatch.setenv("GIGA_TOF_CACHE_DIR", str(blocker / "cache"))
    monkeypatch.setattr(runtime, "_cache_noted", False)
    with caplog.at_level("WARNING", logger="giga_tof_cl.runtime"):
        for factor in (2.0, 3.0):
            rt = Runtime()
            rt.program(PROBE, {"FACTOR": factor})
            assert rt.cache_misses == 1
    assert sum("kernel cache off" in r.getMessage() for r in caplog.records) == 1


def test_temp_files_of_killed_writers_are_swept(probe_kernel, monkeypatch, dead_pid):
    cache = probe_kernel / "cache"
    cache.mkdir()
    stale = cache / f".{'0' * 64}.tmp-{dead_pid}-0123abcd"
    live = cache / f".{'1' * 64}.tmp-{os.getpid()}-0123abcd"    # a writer still running
    stale.write_bytes(b"")
    live.write_bytes(b"")
    monkeypatch.setattr(runtime, "_CACHES", {})
    Runtime().program(PROBE, {"FACTOR": 2.0})
    assert not stale.exists() and live.exists()
    stale.write_bytes(b"")              # a warm start (nothing written) sweeps too
    monkeypatch.setattr(runtime, "_CACHES", {})
    rt = Runtime()
    rt.program(PROBE, {"FACTOR": 2.0})
    assert rt.cache_hits == 1 and not stale.exists()


# ---------------------------------------------------------------- read-only HOME

def _run_cli(args, **env):
    base = {k: v for k, v in os.environ.items()
            if k not in ("XDG_CACHE_HOME", "POCL_CACHE_DIR", "GIGA_TOF_CACHE_DIR",
                         "PYOPENCL_NO_CACHE")}
    return subprocess.run([sys.executable, "-m", "giga_tof_cl", *map(str, args)],
                          env={**base, **env}, capture_output=True, text=True, check=False,
                          timeout=600)


def test_read_only_home_still_runs_with_one_note(tmp_path):
    """PoCL offers no device when it cannot create its cache, and pyopencl fails when it
    cannot create its own: with an unwritable HOME the engine still runs, one note."""
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    np.save(tmp_path / "x.npy", np.zeros((2, 8, 8), np.float32))
    p = _run_cli(["denoise", tmp_path / "x.npy", "-o", tmp_path / "out", "--model",
                  "glrun-dvtof"], HOME=str(blocker / "home"))
    assert p.returncode == 0, p.stderr
    notes = p.stderr.strip().splitlines()
    assert len(notes) == 1 and "kernel cache off" in notes[0] and "home" in notes[0], p.stderr
    assert (tmp_path / "out" / "x.npy").is_file()


def test_unwritable_pocl_cache_dir_is_named_not_install_pocl(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    only_pocl = tmp_path / "vendors"       # no other CPU runtime to fall back on
    only_pocl.mkdir()
    p = _run_cli(["devices"], POCL_CACHE_DIR=str(blocker / "pocl"), OCL_ICD_VENDORS=str(only_pocl))
    assert p.returncode == 1
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "POCL_CACHE_DIR" in lines[0] and str(blocker) in lines[0]
    assert "install" not in lines[0]


def test_device_error_names_giga_tof_device(monkeypatch):
    monkeypatch.setenv("GIGA_TOF_DEVICE", "no-such-device")
    with pytest.raises(DeviceError, match="'no-such-device' \\(from GIGA_TOF_DEVICE\\)"):
        select_device(None)
    with pytest.raises(DeviceError) as err:       # an explicit spec is not from there
        select_device("other-device")
    assert "GIGA_TOF_DEVICE" not in str(err.value)


# ---------------------------------------------------------------- host memory

def test_host_memory_figures_are_plausible():
    room, source = runtime.available_host_memory()
    assert 0 < room and source


def test_buffers_beyond_available_host_memory_are_refused_before_use(own_rt, monkeypatch):
    """On a device that shares host memory, buffers are backed only at first use; a set of
    them larger than the memory available must be refused at allocation, not crash later.
    A runtime of its own: buffers another test left untouched in the shared one would count
    against these."""
    rt = own_rt
    if not rt.shares_host_memory:
        pytest.skip("the device has its own memory")
    monkeypatch.setattr(runtime, "available_host_memory", lambda: (64 << 20, "a test figure"))
    live = rt.live_buffers
    a = rt.alloc(40 << 20)          # untouched: counted against the next ones
    with pytest.raises(DeviceError, match="not enough memory.*a test figure"):
        rt.alloc(40 << 20)
    rt.check_memory("a test frame")   # in use from here: MemAvailable reflects it now
    b = rt.alloc(40 << 20)
    with pytest.raises(DeviceError, match=r"for a big frame: .*\(a test figure\)"):
        rt.check_memory("a big frame", host_bytes=30 << 20)
    rt.free(a)
    rt.free(b)
    assert rt.live_buffers == live


def test_address_space_limit_refuses_a_huge_frame_in_one_line(tmp_path):
    """Under `ulimit -v` (RLIMIT_AS) a frame whose buffers do not fit gets one line, not
    a segfault (the engine's needs are checked against the room under the limit)."""
    np.save(tmp_path / "big.npy", np.zeros((2, 1500, 1500), np.float32))
    code = ("import resource, sys\nfrom giga_tof_cl.cli import main\n"
            "resource.setrlimit(resource.RLIMIT_AS, (1536 << 20, resource.RLIM_INFINITY))\n"
            "main(sys.argv[1:])\n")
    p = subprocess.run([sys.executable, "-c", code, "denoise", str(tmp_path / "big.npy"),
                        "-o", str(tmp_path / "out"), "--model", "giga-tof-dvtof"],
                       capture_output=True, text=True, check=False, timeout=600)
    assert p.returncode == 1, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "not enough memory" in lines[0] and "ulimit -v" in lines[0]


def test_cache_entry_that_is_not_a_regular_file_is_rebuilt(probe_kernel):
    """A link to /dev/zero would be read forever (the adversarial pass was killed for
    memory); a folder in an entry's place cannot be read at all."""
    Runtime().program(PROBE, {"FACTOR": 2.0})
    entry = _only_entry(probe_kernel / "cache")
    entry.unlink()
    entry.symlink_to("/dev/zero")
    t0 = time.perf_counter()
    rt = Runtime()
    rt.program(PROBE, {"FACTOR": 2.0})
    assert rt.cache_misses == 1 and time.perf_counter() - t0 < 60


def test_compiler_remarks_on_a_successful_build_do_not_reach_the_user(probe_kernel):
    """pyopencl warns whenever a build log is not empty; an out-of-range float define makes
    the compiler remark on it, and the program still builds."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Runtime().program(PROBE, {"FACTOR": 1e-300})
