"""Local sizes within the device's limits: every launch's work-group fits its kernel's
CL_KERNEL_WORK_GROUP_SIZE (rusticl reports 32 for every kernel here, where the engine asks
for up to 256), the device's max_work_group_size and max_work_item_sizes, and each
dimension still divides the global size. With the kernels' reported limit lowered to 32,
every kernel and architecture of `giga-tof validate` still runs and matches."""
import json
import weakref

import numpy as np
import pytest
from cli_runner import run_main
from hypothesis import given
from hypothesis import strategies as st

from giga_tof_cl import ops, runtime
from giga_tof_cl.errors import InputError

dims = st.integers(1, 3)


@st.composite
def launches(draw):
    n = draw(dims)
    global_size = tuple(draw(st.integers(1, 400)) for _ in range(n))
    local = tuple(ops.divisor_at_most(g, draw(st.integers(1, 300))) for g in global_size)
    items = tuple(draw(st.integers(1, 512)) for _ in range(n))
    return global_size, local, draw(st.integers(1, 1024)), items


@given(launches())
def test_fitted_local_size_divides_and_fits(case):
    global_size, local, limit, items = case
    fitted = ops.fit_local_size(global_size, local, limit, items)
    assert len(fitted) == len(local)
    assert all(g % f == 0 and 1 <= f <= min(v, i)
               for g, f, v, i in zip(global_size, fitted, local, items))
    assert int(np.prod(fitted)) <= limit
    if int(np.prod(local)) <= limit and all(v <= i for v, i in zip(local, items)):
        assert fitted == local            # a legal local size is left as it is


def test_x_is_kept_widest():
    assert ops.fit_local_size((64, 30, 2), (64, 4, 1), 32, (4096,) * 3) == (32, 1, 1)
    assert ops.fit_local_size((40, 30, 2), (40, 6, 1), 256, (16, 16, 16)) == (10, 6, 1)


def _low_kernel_limit(monkeypatch, limit):
    """Every kernel reports `limit` as its CL_KERNEL_WORK_GROUP_SIZE; returns the list the
    local sizes of all launches are recorded in."""
    real = runtime.Kernel.__getattr__

    def info(self, attr):
        if attr != "get_work_group_info":
            return real(self, attr)
        return lambda what, device: limit if what == self._rt.cl.kernel_work_group_info.\
            WORK_GROUP_SIZE else self.kernel.get_work_group_info(what, device)

    monkeypatch.setattr(runtime.Kernel, "__getattr__", info)
    monkeypatch.setattr(ops, "_WORK_GROUP_LIMITS", weakref.WeakKeyDictionary())
    seen = []
    enqueue = ops.Launch.enqueue

    def record(self, queue, wait_for=None):
        seen.append((self.kernel.name, self.local_size))
        return enqueue(self, queue, wait_for)

    monkeypatch.setattr(ops.Launch, "enqueue", record)
    return seen


def test_every_kernel_runs_and_matches_under_a_32_item_limit(monkeypatch, tmp_path):
    seen = _low_kernel_limit(monkeypatch, 32)
    code, _, err = run_main("validate", "--sizes", "1x1,30x17", "--json", tmp_path / "v.json")
    rows = json.loads((tmp_path / "v.json").read_text())["rows"]
    failed = [r for r in rows if not r["passed"]]
    assert code == 0 and not failed and len(rows) > 100, failed or err
    sized = [(name, local) for name, local in seen if local is not None]
    assert sized and all(int(np.prod(local)) <= 32 for _, local in sized), \
        [s for s in sized if int(np.prod(s[1])) > 32]
    # the limit binds: at 30x17 the per-pixel kernels ask for 64 x-neighbours and more
    assert max(int(np.prod(local)) for _, local in sized) == 32


@pytest.mark.opencl_portable
def test_environment_cap_and_its_refusal(rt, monkeypatch):
    monkeypatch.setenv(ops.MAX_WORK_GROUP_ENV, "4")
    src, dst = rt.alloc(64 * 4), rt.alloc(64 * 4)
    try:
        launch = ops.crop_pl(rt, src, dst, 1, 8, 8, 8, 8)
        assert launch.local_size == (4, 1, 1)
        monkeypatch.setenv(ops.MAX_WORK_GROUP_ENV, "lots")
        with pytest.raises(InputError, match="GIGA_TOF_MAX_WORK_GROUP='lots' is not a positive"):
            ops.crop_pl(rt, src, dst, 1, 8, 8, 8, 8)
    finally:
        rt.free(src)
        rt.free(dst)


@pytest.mark.opencl_portable
def test_the_driver_limit_is_the_kernels_own(rt):
    src, dst = rt.alloc(64 * 4), rt.alloc(64 * 4)
    try:
        launch = ops.crop_pl(rt, src, dst, 1, 8, 8, 8, 8)
        limit, items = ops.work_group_limits(rt, launch.kernel, ("resample.cl", "crop_pl", None))
        wanted = launch.kernel.get_work_group_info(rt.cl.kernel_work_group_info.WORK_GROUP_SIZE,
                                                   rt.device)
        assert limit == min(wanted, rt.device.max_work_group_size)
        assert items == tuple(rt.device.max_work_item_sizes)
    finally:
        rt.free(src)
        rt.free(dst)
