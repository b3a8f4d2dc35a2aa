"""A non-editable install into a fresh venv, run from another folder, finds its kernels."""
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


# What the wheel is built from: pyproject.toml's packages (giga_tof_cl, and kernels/ and
# training/ under their package names) and the readme it names.
SOURCES = ("pyproject.toml", "README.md", "giga_tof_cl", "kernels", "training")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    # Build from a copy: setuptools writes build/ and *.egg-info beside the sources.
    src = tmp_path_factory.mktemp("source")
    for name in SOURCES:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name,
                            ignore=shutil.ignore_patterns("__pycache__", ".*"))
        else:
            shutil.copy2(ROOT / name, src / name)
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                    str(src), "-w", str(out)], check=True, cwd=out)
    (whl,) = out.glob("giga_tof_cl-*.whl")
    return whl


def test_wheel_ships_every_kernel_source_and_model(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for src in (ROOT / "kernels").iterdir():
        if src.suffix in (".cl", ".h"):
            assert f"giga_tof_cl/kernels/{src.name}" in names
    for model in (ROOT / "giga_tof_cl" / "models").glob("*.safetensors"):
        assert f"giga_tof_cl/models/{model.name}" in names
    assert any(n.startswith("giga_tof_train/") for n in names)
    for data in (ROOT / "training").glob("*.json"):
        assert f"giga_tof_train/{data.name}" in names


def test_installed_wheel_builds_kernels_from_another_folder(wheel, tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    py = venv / "bin" / "python"
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          check=True, capture_output=True, text=True).stdout.strip()
    # Unpack the wheel as pip would (no network, no deps); deps come from this venv's site dir
    # through PYTHONPATH, which does not process the editable install's .pth finder.
    zipfile.ZipFile(wheel).extractall(site)
    deps = sysconfig.get_paths()["purelib"]
    run_dir = tmp_path / "elsewhere"
    run_dir.mkdir()
    code = ("import giga_tof_cl, giga_tof_cl.runtime as r; "
            f"assert giga_tof_cl.__file__.startswith({site!r}), giga_tof_cl.__file__; "
            "import importlib.resources as res; "
            "names = [p.name for p in res.files('giga_tof_cl.kernels').iterdir() if p.name.endswith('.cl')]; "
            "texts = [r.kernel_source(n) for n in names]; r.Runtime(); print(len(names))")
    p = subprocess.run([str(py), "-c", code], cwd=run_dir, capture_output=True, text=True, check=False,
                       env={"PYTHONPATH": deps, "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)})
    assert p.returncode == 0, p.stderr
    assert int(p.stdout) == len(list((ROOT / "kernels").glob("*.cl")))
