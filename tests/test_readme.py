"""README.md's Python example runs exactly as written, on the input its first line names."""
import re
import runpy
import shlex
from pathlib import Path

import numpy as np
from cli_runner import run_main

README = Path(__file__).resolve().parents[1] / "README.md"


def python_example() -> str:
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.DOTALL)
    assert len(blocks) == 1, "README.md should hold exactly one Python example"
    return blocks[0]


def test_readme_python_example_runs_as_written(tmp_path, monkeypatch):
    code = python_example()
    # the example's first line says how its input is made: run that command here
    command = re.search(r"`giga-tof ([^`]+)`", code.splitlines()[0])
    assert command, "the example's first line names the `giga-tof ...` command making its input"
    monkeypatch.chdir(tmp_path)
    status, _, err = run_main("-q", *shlex.split(command.group(1)))
    assert status == 0, err
    script = tmp_path / "readme_example.py"
    script.write_text(code)
    namespace = runpy.run_path(str(script))
    depth, valid, out = namespace["depth"], namespace["valid"], namespace["out"]
    frame = namespace["frame"]
    assert depth.shape == valid.shape == frame.iq.shape[2:]
    assert out.shape == frame.iq.shape and np.isfinite(out).all()
    assert valid.any() and np.isfinite(depth).all()
