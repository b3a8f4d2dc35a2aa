"""kernels/common.h's own exp (OWN_EXP, CPU devices) against the builtin: within
1.5 ulp of the float64 exp over the whole float range, the same zeros (below FLT_MIN, as the
builtin under -cl-denorms-are-zero), infinities and NaNs; and every kernel that takes an
exponential matches its reference with either exp, whatever the device would choose."""
import numpy as np
import pytest
from giga_tof_train import validate as validation

from giga_tof_cl import ops, runtime

PROBE = """
__kernel void exps(__global const float *x, __global float *own, __global float *builtin)
{
    const int i = get_global_id(0);
    const float16 v = vload16(i, x);
    vstore16(own_exp(v), i, own);
    vstore16(exp(v), i, builtin);
    /* the scalar and narrower forms give the same values as the float16 one */
    if (own_exp(x[16 * i]) != own_exp(v).s0 || own_exp(vload2(8 * i, x)).s1 != own_exp(v).s1 ||
        own_exp(vload8(2 * i, x)).s7 != own_exp(v).s7)
        own[16 * i] = -1.0f;
}
"""


def _exps(rt, x):
    cl = rt.cl
    header = runtime.kernel_source("common.h").split("#line")[0]
    prog = cl.Program(rt.ctx, header + PROBE).build(
        options=[*runtime.BUILD_OPTIONS, "-DOWN_EXP=1"])
    xb = rt.upload(x)
    own, builtin = rt.alloc(x.nbytes), rt.alloc(x.nbytes)
    try:
        prog.exps(rt.queue, (x.size // 16,), None, xb, own, builtin)
        return rt.download(own, x.shape), rt.download(builtin, x.shape)
    finally:
        for b in (xb, own, builtin):
            rt.free(b)


@pytest.mark.filterwarnings("ignore:Non-empty compiler output")     # the probe's build log
def test_own_exp_is_within_1_5_ulp_and_agrees_at_the_edges(rt):
    edges = np.array([-np.inf, np.inf, np.nan, 0.0, -0.0, -200.0, -87.34, -87.33, 88.37, 88.38,
                      88.72, 88.73, 1e-8, -1e-8, 0.5, -0.5], np.float32)
    x = np.concatenate([np.linspace(-110, 90, 2**20, dtype=np.float32), edges])
    own, builtin = _exps(rt, x)
    ref = np.exp(x.astype(np.float64))
    normal = (ref > np.finfo(np.float32).tiny) & (ref < np.finfo(np.float32).max)
    ulp = np.spacing(ref[normal].astype(np.float32)).astype(np.float64)
    assert np.max(np.abs(own[normal] - ref[normal]) / ulp) <= 1.5
    assert np.array_equal(own == 0, builtin == 0)          # the same underflow to zero
    assert np.array_equal(np.isinf(own), np.isinf(builtin))
    assert np.array_equal(np.isnan(own), np.isnan(x))


EXP_CHECKS = [*validation.GLR_CHECKS, *validation.GIGA_CHECKS]


@pytest.mark.parametrize("own", [False, True], ids=["builtin exp", "own exp"])
@pytest.mark.parametrize("size", [validation.Size(1, 1), validation.Size(17, 30)],
                         ids=lambda s: f"{s.w}x{s.h}")
def test_exp_kernels_match_with_either_exp(rt, monkeypatch, own, size):
    monkeypatch.setattr(ops, "own_exp_pays", lambda rt: own)
    rows = [row for check in EXP_CHECKS for row in check.at(rt, size)]
    failed = [r for r in rows if not r.passed]
    assert rows and not failed, failed


def test_own_exp_is_for_cpu_devices(rt):
    assert ops.own_exp_pays(rt) == bool(rt.device.type & rt.cl.device_type.CPU)
