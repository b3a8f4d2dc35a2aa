import os

import pytest

# Each test process gets its own PoCL kernel cache and our binary cache under a temp
# folder only when asked; by default they share the user cache so reruns are warm.


@pytest.fixture(scope="session")
def rt():
    from giga_tof_cl.runtime import Runtime

    return Runtime(os.environ.get("GIGA_TOF_TEST_DEVICE"))
