"""giga-tof-st's region motion in the engine (kernels/motion.cl, giga_ops.motion_pool /
region_motion) against the torch reference (models.region_motion, docs/MODEL.md §8 (2)),
and its meaning: a known shift of a textured frame comes back as that shift."""
import numpy as np
import pytest
import torch
from giga_tof_train.models import region_motion as torch_region_motion

from giga_tof_cl import giga_ops, ops
from giga_tof_cl.errors import InputError


def textured(seed, h, w):
    rng = np.random.default_rng(seed)
    z = torch.from_numpy(rng.normal(0, 1, (1, 2, h, w)).astype(np.float32))
    return (torch.nn.functional.avg_pool2d(z, 5, stride=1, padding=2) * 0.3)[0].numpy()


def engine_motion(rt, cur, ref):
    H, W = cur.shape[-2:]
    rh, rw = giga_ops.region_grid(H, W)
    pooled = giga_ops.motion_pooled_nbytes(H, W)

    def build(c, r, motion, pc, pr, costs):
        return [giga_ops.motion_pool(rt, c, pc, H, W), giga_ops.motion_pool(rt, r, pr, H, W),
                *giga_ops.region_motion(rt, pc, pr, costs, motion, H, W)]
    return ops.run_numpy(rt, build, [cur, ref], [(2, rh, rw)],
                         scratch=(pooled, pooled, giga_ops.region_costs_nbytes(H, W)))[0]


@pytest.mark.parametrize("size", [(8, 8), (24, 40), (240, 320), (136, 200)])
def test_engine_region_motion_matches_torch(rt, size):
    h, w = size
    big = textured(sum(size), h + 24, w + 24)
    ref = np.ascontiguousarray(big[:, 12:12 + h, 12:12 + w])
    cur = np.ascontiguousarray(big[:, 8:8 + h, 18:18 + w])     # backward flow (6, -4)
    cur = cur + np.random.default_rng(1).normal(0, 0.02, cur.shape).astype(np.float32)
    got = engine_motion(rt, cur, ref)
    want = torch_region_motion(torch.from_numpy(cur)[None], torch.from_numpy(ref)[None])[0]
    assert got.shape == tuple(want.shape)
    np.testing.assert_allclose(got, want.numpy(), atol=2e-3)
    whole = got[:, :h // 64, :w // 64]   # whole regions (a sliver at an edge may be unsure)
    np.testing.assert_allclose(whole[0], 6.0, atol=0.3)
    np.testing.assert_allclose(whole[1], -4.0, atol=0.3)


def test_equal_frames_have_no_motion(rt):
    frame = textured(3, 64, 96)
    assert np.array_equal(engine_motion(rt, frame, frame), np.zeros((2, 1, 2), np.float32))


def test_buffers_too_small_are_refused(rt):
    frame, small = rt.alloc(2 * 64 * 64 * 4), rt.alloc(64)
    try:
        with pytest.raises(InputError, match="pooled frame buffer holds 64 bytes"):
            giga_ops.motion_pool(rt, frame, small, 64, 64)
        with pytest.raises(InputError, match="region motion buffer holds 64 bytes, needs 80"):
            pooled = giga_ops.motion_pooled_nbytes(128, 320)      # 2 x 5 regions
            giga_ops.region_motion(rt, rt.alloc(pooled), rt.alloc(pooled),
                                   rt.alloc(giga_ops.region_costs_nbytes(128, 320)), small,
                                   128, 320)
    finally:
        frame.release()
        small.release()
