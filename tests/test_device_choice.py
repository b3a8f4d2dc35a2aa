"""The default device: hardware GPUs, then CPUs; simulators and software renderers
(Oclgrind, llvmpipe through rusticl, Intel's FPGA emulator) only where nothing else exists
or when named. One rule for the API (select_device, get_runtime) and `giga-tof devices`.
The device lists are fakes put in place of the enumeration, each case as the drivers
report themselves."""
from dataclasses import dataclass

import pyopencl as cl
import pytest

from giga_tof_cl import runtime
from giga_tof_cl.cli import main

GPU, CPU, ACC = cl.device_type.GPU, cl.device_type.CPU, cl.device_type.ACCELERATOR


@dataclass(eq=False)
class FakePlatform:
    name: str
    vendor: str


@dataclass(eq=False)
class FakeDevice:
    name: str
    type: int
    vendor: str
    platform: FakePlatform
    extensions: str = "cl_khr_fp64"
    max_compute_units: int = 2
    global_mem_size: int = 2**32
    max_mem_alloc_size: int = 2**30
    max_work_group_size: int = 256
    opencl_c_version: str = "OpenCL C 1.2 "
    driver_version: str = "1.0"


def _device(platform, vendor, name, kind):
    p = FakePlatform(platform, vendor)
    return FakeDevice(name, kind, vendor, p)


POCL = ("Portable Computing Language", "The pocl project", "pthread-Intel(R) Xeon(R)", CPU)
INTEL_CPU = ("Intel(R) OpenCL", "Intel(R) Corporation", "Intel(R) Xeon(R) Processor", CPU)
FPGA_EMU = ("Intel(R) FPGA Emulation Platform for OpenCL(TM)", "Intel(R) Corporation",
            "Intel(R) FPGA Emulation Device", ACC)
OCLGRIND = ("Oclgrind", "University of Bristol", "Oclgrind Simulator",
            GPU | CPU | ACC | cl.device_type.DEFAULT)
LLVMPIPE = ("rusticl", "Mesa/X.org", "llvmpipe (LLVM 15.0.6, 256 bits)", CPU)
NVIDIA = ("NVIDIA CUDA", "NVIDIA Corporation", "NVIDIA H100 80GB HBM3", GPU)
AMD_GPU = ("AMD Accelerated Parallel Processing", "Advanced Micro Devices, Inc.", "gfx90a", GPU)


def _use(monkeypatch, *specs):
    """Replace the enumeration by one platform per spec, in this order."""
    entries = [(pi, 0, d.platform, d) for pi, d in enumerate(_device(*s) for s in specs)]
    monkeypatch.setattr(runtime, "_all_devices", lambda: entries)
    monkeypatch.setattr(runtime, "build_problem", lambda d: getattr(d, "problem", None))
    monkeypatch.delenv("GIGA_TOF_DEVICE", raising=False)
    return [d for _, _, _, d in entries]


def _default(monkeypatch, *specs):
    devices = _use(monkeypatch, *specs)
    (pi, _, _, device), why = runtime.choose_device(None)
    assert runtime.select_device(None) is device is devices[pi]
    return pi, why


@pytest.mark.parametrize("specs, chosen, reason", [
    ((POCL, NVIDIA), 1, "hardware GPU"),
    ((OCLGRIND, POCL), 1, "the first CPU"),            # Oclgrind claims to be a GPU
    ((OCLGRIND, POCL, NVIDIA), 2, "hardware GPU"),
    ((LLVMPIPE, POCL), 1, "the first CPU"),            # llvmpipe claims to be a CPU
    ((FPGA_EMU, INTEL_CPU), 1, "the first CPU"),       # an emulator claims an accelerator
    ((POCL, INTEL_CPU), 0, "the first CPU"),           # among equals: enumeration order
    ((AMD_GPU, NVIDIA), 0, "hardware GPU"),
    ((LLVMPIPE, OCLGRIND), 0, "only simulators or software renderers"),
    ((OCLGRIND,), 0, "only simulators or software renderers"),
])
def test_default_is_hardware_gpu_then_cpu_then_software(monkeypatch, specs, chosen, reason):
    pi, why = _default(monkeypatch, *specs)
    assert pi == chosen and reason in why


@pytest.mark.parametrize("software, spec", [(OCLGRIND, "oclgrind"), (OCLGRIND, "1:0"),
                                            (LLVMPIPE, "LLVMPIPE"), (LLVMPIPE, "rusticl")])
def test_a_simulator_is_chosen_when_named(monkeypatch, software, spec):
    devices = _use(monkeypatch, POCL, software)
    assert runtime.select_device(spec) is devices[1]
    monkeypatch.setenv("GIGA_TOF_DEVICE", spec)
    entry, why = runtime.choose_device(None)
    assert entry[3] is devices[1] and "GIGA_TOF_DEVICE" in why


def test_kinds_are_listed(monkeypatch):
    _use(monkeypatch, OCLGRIND, LLVMPIPE, FPGA_EMU, POCL, NVIDIA)
    assert [i.kind for i in runtime.list_devices()] == \
        ["software", "software", "software", "CPU", "GPU"]


def test_devices_marks_the_default_and_says_why(monkeypatch, capsys):
    _use(monkeypatch, OCLGRIND, POCL)
    with pytest.raises(SystemExit) as e:
        main(["devices"])
    assert e.value.code in (0, None)
    lines = capsys.readouterr().out.splitlines()
    marked = [line for line in lines if line.startswith("*")]
    assert len(marked) == 1 and "1:0" in marked[0] and "Portable Computing Language" in marked[0]
    assert "default (no hardware GPU: the first CPU)" in marked[0]
    assert any("a simulator or software renderer" in line for line in lines)


def test_devices_json_marks_the_default(monkeypatch, capsys):
    import json

    _use(monkeypatch, POCL, INTEL_CPU)     # two CPUs: the mark goes by index, not by name
    with pytest.raises(SystemExit):
        main(["devices", "--json"])
    rows = json.loads(capsys.readouterr().out)
    assert [r["default"] for r in rows] == [True, False]
    assert rows[0]["default_reason"] == "no hardware GPU: the first CPU"
    assert "default_reason" not in rows[1]


UNKNOWN_CPU = ("pthread-AMD EPYC (Portable Computing Language 3.0-rc2) compiles no kernel: "
               "error: unknown target CPU 'generic'")


def test_a_device_that_compiles_nothing_is_skipped(monkeypatch):
    """The pip PoCL on a CPU its LLVM does not know lists a device that builds nothing:
    the default is the next one that builds, and the reason names what was skipped."""
    devices = _use(monkeypatch, POCL, INTEL_CPU)
    devices[0].problem = UNKNOWN_CPU
    (_, _, _, device), why = runtime.choose_device(None)
    assert device is devices[1] and "the first CPU that compiles kernels" in why
    assert "unknown target CPU" in why


def test_no_device_that_compiles_is_one_error_with_the_remedy(monkeypatch, capsys):
    devices = _use(monkeypatch, POCL)
    devices[0].problem = UNKNOWN_CPU
    with pytest.raises(runtime.DeviceError) as e:
        runtime.choose_device(None)
    message = str(e.value)
    assert "\n" not in message and "compiles kernels" in message
    assert "giga-tof-cl[intel-cpu]" in message
    with pytest.raises(SystemExit) as exit_:       # devices still lists, then fails
        main(["devices"])
    assert exit_.value.code == 1
    captured = capsys.readouterr()
    assert "Portable Computing Language" in captured.out and "intel-cpu" in captured.err


def test_the_registered_pip_runtime_comes_after_the_systems_cpu(monkeypatch):
    devices = _use(monkeypatch, INTEL_CPU, POCL)
    monkeypatch.setattr(runtime, "_registered_cpu_runtime", "Intel(R) OpenCL")
    (_, _, _, device), why = runtime.choose_device(None)
    assert device is devices[1] and why == "no hardware GPU: the first CPU"
    devices[1].problem = UNKNOWN_CPU
    assert runtime.select_device(None) is devices[0]


def test_pip_runtime_is_added_after_the_systems_drivers(monkeypatch, tmp_path):
    lib = tmp_path / "lib" / "libintelocl.so"
    lib.parent.mkdir()
    lib.write_bytes(b"")
    vendors = tmp_path / "vendors"
    vendors.mkdir()
    (vendors / "nvidia.icd").write_text("libnvidia-opencl.so.1\n")
    (vendors / "empty.icd").write_text("")
    monkeypatch.setattr(runtime, "pip_cpu_runtime", lambda: lib)
    monkeypatch.setattr(runtime, "SYSTEM_VENDORS", vendors)
    for name in ("OCL_ICD_VENDORS", "OCL_ICD_FILENAMES", "OPENCL_VENDOR_PATH"):
        monkeypatch.delenv(name, raising=False)
    seen = []

    class FakeCl:           # the loader's first query, which reads the list
        Error = cl.Error

        @staticmethod
        def get_platforms():
            seen.append(runtime.os.environ.get("OCL_ICD_FILENAMES"))

    monkeypatch.setattr(runtime, "_registered_cpu_runtime", None)
    monkeypatch.setattr(runtime, "_registration_checked", False)
    runtime._register_pip_cpu_runtime(FakeCl)
    assert seen == [f"libnvidia-opencl.so.1:{lib}"]
    assert "OCL_ICD_FILENAMES" not in runtime.os.environ     # children do not inherit it
    assert runtime.registered_cpu_runtime(FakePlatform("Intel(R) OpenCL", ""))
    runtime._register_pip_cpu_runtime(FakeCl)                  # once a process
    assert len(seen) == 1
    # a list the user chose is theirs
    monkeypatch.setattr(runtime, "_registered_cpu_runtime", None)
    monkeypatch.setattr(runtime, "_registration_checked", False)
    monkeypatch.setenv("OCL_ICD_VENDORS", str(vendors))
    runtime._register_pip_cpu_runtime(FakeCl)
    assert len(seen) == 1
    assert not runtime.registered_cpu_runtime(FakePlatform("Intel(R) OpenCL", ""))


def test_the_real_default_compiles():
    assert runtime.build_problem(runtime.select_device(None)) is None


def test_pip_cpu_runtime_is_found_by_its_package_files():
    """Where intel-opencl-rt is installed, its library is found through its package's file
    list (the venv's lib/ folder, or wherever pip put it); where it is not, None."""
    import importlib.metadata

    try:
        importlib.metadata.distribution("intel-opencl-rt")
    except importlib.metadata.PackageNotFoundError:
        assert runtime.pip_cpu_runtime() is None
    else:
        lib = runtime.pip_cpu_runtime()
        assert lib is not None and lib.name == "libintelocl.so" and lib.is_file()


def test_get_runtime_uses_the_same_rule(monkeypatch):
    """A simulator enumerated before the real device does not become the API's default."""
    real = runtime.select_device(None)
    fake = _device(*OCLGRIND)
    entries = [(0, 0, fake.platform, fake), (1, 0, real.platform, real)]
    monkeypatch.setattr(runtime, "_all_devices", lambda: entries)
    monkeypatch.setattr(runtime, "build_problem", lambda d: None if d is real else "not real")
    monkeypatch.delenv("GIGA_TOF_DEVICE", raising=False)
    monkeypatch.setattr(runtime, "_RUNTIMES", {})
    assert runtime.get_runtime(None).device == real
