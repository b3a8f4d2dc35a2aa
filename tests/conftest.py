"""Fixtures shared by the test modules. The suite writes nothing into the checkout: files go
to pytest's tmp_path, Hypothesis keeps its example database in the temp folder, and the
pytest cache plugin is off (pyproject.toml). Kernel binaries go to the user's caches
(GIGA_TOF_CACHE_DIR, POCL_CACHE_DIR), so reruns start warm."""
import hashlib
import os
import tempfile
from pathlib import Path
from typing import NamedTuple

import pytest
from hypothesis import configuration as hypothesis_configuration

ROOT = Path(__file__).resolve().parents[1]

# Hypothesis would create ./.hypothesis; one folder per checkout in the temp folder keeps a
# failing example replaying on the next run.
hypothesis_configuration.set_hypothesis_home_dir(
    Path(tempfile.gettempdir())
    / f"giga-tof-cl-hypothesis-{hashlib.sha256(str(ROOT).encode()).hexdigest()[:12]}")


class RandomModel(NamedTuple):
    model: object   # the torch reference (giga_tof_train.models), eval mode
    path: Path      # its model file


@pytest.fixture
def dead_pid() -> int:
    """The id of a process that has exited: a killed writer's, for its temporary files."""
    import subprocess
    import sys

    return int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                              capture_output=True, text=True, check=True).stdout)


@pytest.fixture(scope="session")
def rt():
    """The runtime the tests share (GIGA_TOF_TEST_DEVICE picks the device). A test that
    releases a runtime takes `own_rt` instead."""
    from giga_tof_cl.runtime import Runtime

    return Runtime(os.environ.get("GIGA_TOF_TEST_DEVICE"))


@pytest.fixture
def own_rt():
    """A runtime of the test's own, released afterwards (the session `rt` stays intact)."""
    from giga_tof_cl.runtime import Runtime

    runtime = Runtime(os.environ.get("GIGA_TOF_TEST_DEVICE"))
    yield runtime
    runtime.release()


@pytest.fixture(scope="session")
def models(tmp_path_factory):
    """{architecture: RandomModel} for every architecture: random weights
    (giga_tof_train.validate.random_model, seed 0) and the model file holding them."""
    from giga_tof_train.models import to_tensors
    from giga_tof_train.validate import random_model

    from giga_tof_cl.modelfile import ARCHITECTURES, default_metadata, save_model

    root = tmp_path_factory.mktemp("models")
    out = {}
    for arch in ARCHITECTURES:
        model = random_model(arch)
        path = save_model(root / f"{arch}.safetensors", to_tensors(model), default_metadata(arch))
        out[arch] = RandomModel(model, path)
    return out
