"""giga_tof_cl.writers: 16-bit millimetre PNG (planar z or radial, recorded), PLY with
per-point confidence, turbo previews without matplotlib, provenance in each."""
import json

import numpy as np
import pytest
from PIL import Image
from plyfile import PlyData

from giga_tof_cl import writers
from giga_tof_cl.errors import InputError
from giga_tof_cl.sensors import Intrinsics

K = Intrinsics(fx=20.0, fy=22.0, cx=7.5, cy=5.5, width=16, height=12)
PROVENANCE = {"model": "m", "sensor": "cam", "package": "giga-tof-cl 0"}


def plane_radial(z=2.0, k=K):
    """Radial depths of the plane z = const seen through intrinsics k."""
    return (z / writers.ray_directions(k)[..., 2]).astype(np.float32)


def test_planar_depth_of_a_fronto_parallel_plane_is_constant():
    np.testing.assert_allclose(writers.planar_depth(plane_radial(2.0), K), 2.0, rtol=1e-6)
    pts = writers.points(plane_radial(2.0), K)
    u, v = 3, 9
    np.testing.assert_allclose(pts[v, u], [(u - K.cx) / K.fx * 2, (v - K.cy) / K.fy * 2, 2.0],
                               rtol=1e-5)


def test_undistortion_inverts_opencv_distortion():
    kd = Intrinsics(20.0, 20.0, 7.5, 5.5, 16, 12, (0.1, -0.05, 0.001, -0.002, 0.01))
    d = writers.ray_directions(kd)
    x, y = d[..., 0] / d[..., 2], d[..., 1] / d[..., 2]
    k1, k2, p1, p2, k3 = kd.distortion
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    u = np.arange(16)[None, :]
    np.testing.assert_allclose(xd * kd.fx + kd.cx, np.broadcast_to(u, xd.shape), atol=1e-6)


def test_png16_holds_millimetres_zero_where_invalid_and_records_convention(tmp_path):
    depth = np.full((12, 16), 1.234, np.float32)
    valid = np.ones((12, 16), bool)
    valid[0, 0] = False
    path = tmp_path / "d.depth.png"
    writers.write_png16(path, depth, valid, "radial", PROVENANCE)
    image = Image.open(path)
    mm = np.asarray(image)
    assert mm.dtype == np.uint16 and mm[0, 0] == 0 and np.all(mm.ravel()[1:] == 1234)
    assert image.text["depth_convention"] == "radial" and image.text["depth_scale"] == "1000"
    assert json.loads(image.text["provenance"]) == PROVENANCE


def test_ply_has_valid_points_with_confidence(tmp_path):
    radial = plane_radial(2.0)
    valid = np.ones(radial.shape, bool)
    valid[:, :4] = False
    confidence = np.linspace(0, 1, radial.size, dtype=np.float32).reshape(radial.shape)
    path = tmp_path / "p.ply"
    writers.write_ply(path, writers.points(radial, K), valid, confidence, radial * 0 + 7,
                      PROVENANCE)
    ply = PlyData.read(str(path))
    vertex = ply["vertex"]
    assert vertex.count == int(valid.sum())
    np.testing.assert_allclose(vertex["z"], 2.0, rtol=1e-5)
    np.testing.assert_array_equal(vertex["confidence"], confidence[valid])
    assert any("provenance" in c or "model" in c for c in ply.comments)


def test_turbo_matches_the_demo_colormap():
    pytest.importorskip("matplotlib")
    from matplotlib import colormaps

    want = np.rint(colormaps["turbo"](np.linspace(0, 1, 256))[:, :3] * 255)
    x = (np.arange(256) + 0.5) / 255          # one value inside each table entry's bin
    np.testing.assert_array_equal(writers.turbo(x), want)


def test_write_outputs_refuse_ply_without_intrinsics_of_the_frame_size():
    with pytest.raises(InputError, match="intrinsics"):
        writers.check_writable(("ply",), None, 12, 16)
    with pytest.raises(InputError, match="--write ply"):
        writers.check_intrinsics(K, 24, 32, "--write ply")
    with pytest.raises(InputError, match="unknown output format"):
        writers.parse_formats("exr,jpeg")
    assert writers.parse_formats("exr,png16,preview") == ("png16", "preview", "exr")
