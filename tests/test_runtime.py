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
