"""The kernels of tof.cl and resample.cl launch with one local size at every image size
(PoCL compiles a kernel once per local size: a new resolution then compiles none of
them), and stay exact where the rounded-up global size overhangs the image."""
import numpy as np
import pytest

from giga_tof_cl import depth, ops, tof, tof_ops
from giga_tof_cl.tof_ops import DepthGeometry

SIZES = [(240, 320), (256, 336), (29, 37)]
FREQS = tof.get_preset("dvtof").frequencies_hz


def _tof_launches(rt, h, w):
    g = DepthGeometry(h, w)
    plan = tof.unwrap_plan(FREQS)
    buf = rt.alloc(4 * max(6 * h * w + 8, 2 * g.padded_floats))
    return {
        "to_network": tof_ops.launch_to_network(rt, buf, buf, 1.0, "sqrt", 3, h, w),
        "input_usable": tof_ops.launch_input_usable(rt, buf, buf, plan, g),
        "unwrap_hypotheses": tof_ops.launch_unwrap_hypotheses(rt, buf, buf, buf, buf, buf,
                                                              plan, g),
        "unwrap_kde": tof_ops.launch_unwrap_kde(rt, buf, buf, buf, buf, buf, buf, g),
        "depth_confidence": tof_ops.launch_depth_confidence(rt, buf, buf, buf, buf, buf, buf,
                                                            buf, buf, 0.5, g),
    }


def _resample_launches(rt, h, w):
    buf = rt.alloc(4 * 64 * (h + 2) * (w + 2) * 4 + 4096)
    table = ops.ResampleTable(rt, ops.up_matrix(w, 2))
    table_y = ops.ResampleTable(rt, ops.up_matrix(h, 2))
    return {
        "upsample_blk": ops.upsample_blk(rt, buf, buf, 64, h, w, 2 * h, 2 * w),
        "resample_x_pl": ops.resample_x(rt, buf, buf, table, 2, h, w),
        "resample_x_blk": ops.resample_x(rt, buf, buf, table, 22, h, w, src_blk=True),
        "resample_y": ops.resample_y(rt, buf, buf, table_y, 2, h, 2 * w),
        "pad_edge_pl_to_blk": ops.pad_edge_pl_to_blk(rt, buf, buf, 2, h, w, h + 3, w + 5),
        "pad_edge_pl": ops.pad_edge_pl(rt, buf, buf, 2, h, w, h + 3, w + 5),
        "crop_pl": ops.crop_pl(rt, buf, buf, 2, h + 3, w + 5, h, w),
    }


@pytest.mark.parametrize("launches", [_tof_launches, _resample_launches])
def test_one_local_size_at_every_image_size(rt, launches):
    seen = {}
    for h, w in SIZES:
        for name, launch in launches(rt, h, w).items():
            assert all(g % v == 0 for g, v in zip(launch.global_size, launch.local_size)), name
            seen.setdefault(name, set()).add(launch.local_size)
    assert all(len(local) == 1 for local in seen.values()), seen


def test_overhanging_work_items_leave_the_depth_stage_exact(rt):
    h, w = 29, 37     # neither a multiple of the depth stage's 8 x 16 groups
    rng = np.random.default_rng(4)
    d = rng.uniform(0.5, 9.0, (h, w))
    iq = tof.depth_amplitude_to_frame_iq(d, 800.0, FREQS)
    got = tof_ops.unwrap_hypotheses(rt, iq, FREQS)
    want = depth.hypotheses(iq, FREQS)
    for a, b in zip(got, want):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)
    dep, _, valid = tof_ops.unwrap_iq(rt, iq, FREQS)
    assert valid.all() and dep.shape == (h, w)
    np.testing.assert_allclose(dep, d, atol=2e-3)


def test_overhanging_work_items_leave_the_resampling_exact(rt):
    h, w = 13, 19
    x = np.random.default_rng(5).normal(size=(2, h, w)).astype(np.float32)
    table = ops.ResampleTable(rt, ops.up_matrix(w, 2))
    (rows,) = ops.run_numpy(rt, lambda s, o: ops.resample_x(rt, s, o, table, 2, h, w), [x],
                            [(2, h, 2 * w)])
    np.testing.assert_allclose(rows, x @ ops.up_matrix(w, 2).T, rtol=1e-5, atol=1e-6)
    (cropped,) = ops.run_numpy(rt, lambda s, o: ops.crop_pl(rt, s, o, 2, h, w, 7, 11), [x],
                               [(2, 7, 11)])
    np.testing.assert_array_equal(cropped, x[:, :7, :11])
