"""The synthetic generator: exact geometry, flow ground truth, noise statistics, files."""
import numpy as np
import pytest
from click.testing import CliRunner
from giga_tof_train.metrics import warp_bilinear
from giga_tof_train.synth import camera, dataset, scene, tofsim
from giga_tof_train.synth.render import Renderer

from giga_tof_cl import io, tof
from giga_tof_cl.errors import InputError

K = camera.intrinsics_for(96, 72)


@pytest.fixture(scope="module")
def renderer():
    r = Renderer(K)
    yield r
    r.close()


def rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    x = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * x + (1 - np.cos(angle)) * x @ x


def test_plane_radial_distance_matches_ray_plane_intersection(renderer):
    point, normal = np.array([2.0, 0.0, 1.2]), np.array([-1.0, 0.3, 0.2])
    renderer.set_scene(scene.make_test_plane(point, normal))
    pose = camera.look_at([0.1, -0.2, 1.1], [2.0, 0.4, 1.0], roll=0.2)
    g = renderer.render(pose)
    w2c = np.linalg.inv(pose)
    n_c = w2c[:3, :3] @ (normal / np.linalg.norm(normal))
    p_c = w2c[:3, :3] @ point + w2c[:3, 3]
    rays = K.rays()
    analytic = (n_c @ p_c) / (rays @ n_c)
    assert g.valid.all()
    assert np.abs(g.radial - analytic).max() < 1e-3
    np.testing.assert_allclose(g.cos_incidence, np.abs(rays @ n_c), atol=1e-4)


def test_sphere_radial_distance_matches_ray_sphere_intersection(renderer):
    centre, radius = np.array([2.0, 0.1, 1.2]), 0.5
    renderer.set_scene(scene.make_test_sphere(centre, radius))
    pose = camera.look_at([0.0, 0.0, 1.2], [2.0, 0.0, 1.25])
    g = renderer.render(pose)
    w2c = np.linalg.inv(pose)
    c = w2c[:3, :3] @ centre + w2c[:3, 3]
    rays = K.rays()
    b = rays @ c
    disc = b * b - (c @ c - radius ** 2)
    t = b - np.sqrt(np.maximum(disc, 0))
    normal = (rays * t[..., None] - c) / radius
    cos_inc = -(normal * rays).sum(-1)
    # away from the silhouette, where a grazing ray turns the chord error into range error
    inner = (disc > 0) & (cos_inc > 0.3)
    assert inner.sum() > 300 and (g.valid[inner]).all()
    assert np.abs(g.radial[inner] - t[inner]).max() < 1e-3
    assert not g.valid[disc < -0.01].any()  # the background is empty


def _room_views(renderer, second_pose_from_first):
    room = scene.make_room(4)
    renderer.set_scene(room)
    pose0 = camera.random_path(room, 1, seed=4)[0]
    pose1 = second_pose_from_first(pose0)
    g0 = renderer.render(pose0)
    return g0, renderer.render(pose1, previous=g0)


def test_flow_of_pure_rotation_warps_previous_depth_onto_current(renderer):
    def rotate(p):
        q = p.copy()
        q[:3, :3] = p[:3, :3] @ rotation([0.3, 1.0, 0.2], np.radians(1.5))
        return q

    g0, g1 = _room_views(renderer, rotate)
    flow, occluded = g1.flow, g1.occluded
    ok = ~occluded
    assert ok.mean() > 0.6 and np.abs(flow).max() > 1.0
    # a pure rotation moves pixels by the homography K R K^-1, whatever the depth
    rel = np.linalg.inv(g0.pose) @ g1.pose
    kmat = np.array([[K.fx, 0, K.cx], [0, K.fy, K.cy], [0, 0, 1]])
    v, u = np.mgrid[0:K.height, 0:K.width]
    pix = np.stack([u, v, np.ones_like(u)], -1) @ (kmat @ rel[:3, :3] @ np.linalg.inv(kmat)).T
    homography_flow = np.stack([pix[..., 0] / pix[..., 2] - u, pix[..., 1] / pix[..., 2] - v])
    assert np.abs(flow - homography_flow)[:, g1.valid].max() < 1e-3
    # and keeps radial distances: warped t-1 depth = depth at t. Bilinear interpolation of
    # the radial depth is the error (median ~0.1 mm; the tail is at creases and edges)
    err = np.abs(warp_bilinear(g0.radial, flow) - g1.radial)[ok]
    assert np.median(err) < 3e-4 and np.percentile(err, 95) < 2e-3


def test_flow_of_translation_warps_previous_depth_onto_reprojected_depth(renderer):
    def move(p):
        q = p.copy()
        q[:3, 3] += p[:3, :3] @ np.array([0.03, -0.01, 0.04])  # right, up, forward (m)
        return q

    g0, g1 = _room_views(renderer, move)
    flow, occluded = g1.flow, g1.occluded
    ok = ~occluded
    assert ok.mean() > 0.6 and occluded.mean() > 0  # translation reveals/hides something
    # the distance camera t-1 sees at the flow target = |frame t's point in camera t-1|,
    # computed here from the radial depth and the pixel rays (not from the renderer's points)
    rel = np.linalg.inv(g0.pose) @ g1.pose
    points = g1.radial[..., None] * K.rays()
    expected = np.linalg.norm(points @ rel[:3, :3].T + rel[:3, 3], axis=-1)
    err = np.abs(warp_bilinear(g0.radial, flow) - expected)[ok]
    assert np.median(err) < 3e-4 and np.percentile(err, 95) < 2e-3


@pytest.mark.parametrize("preset", ["dvtof", "kinect-v2"])
def test_iq_noise_std_matches_read_plus_shot_model(renderer, preset):
    renderer.set_scene(scene.make_test_plane([2.0, 0.0, 1.2], [-1.0, 0.1, 0.05], albedo=0.6))
    g = renderer.render(camera.look_at([0, 0, 1.2], [2.0, 0.0, 1.2]))
    p = tof.PRESETS[preset]
    noise = tofsim.NoiseModel()
    amp = tofsim.amplitude(g, noise)
    clean = tof.depth_amplitude_to_frame_iq(g.radial, amp, p.frequencies_hz)
    sd_i, sd_q = tofsim.iq_noise_std(clean, amp, g.albedo, p.thetas, noise)
    residuals = []
    for seed in range(4):
        samples = tofsim.correlation_samples(clean, amp, g.albedo, p.thetas, noise,
                                             np.random.default_rng(seed))
        assert samples.max() < noise.saturation  # nothing clipped: the model applies
        iq = tofsim.samples_to_iq(samples, p.thetas)
        residuals.append(np.stack([(iq[:, 0] - clean[:, 0]) / sd_i, (iq[:, 1] - clean[:, 1]) / sd_q]))
    r = np.stack(residuals)
    assert r.size > 100_000
    assert abs(r.std() - 1) < 0.02  # integer rounding adds 1/12 count^2, < 0.1 % here
    assert abs(r.mean()) < 0.02


def test_saturation_clips_correlation_samples():
    noise = tofsim.NoiseModel(saturation=500.0)
    iq = np.zeros((1, 2, 4, 4), np.float32)
    iq[:, 0] = 3000.0
    s = tofsim.correlation_samples(iq, np.full((4, 4), 3000.0, np.float32), np.ones((4, 4), np.float32),
                                   tof.PRESETS["dvtof"].thetas, noise, np.random.default_rng(0))
    assert s.max() == 500.0 and s.min() >= 0 and np.all(s == np.rint(s))


def test_edge_noise_changes_only_pixels_near_depth_edges():
    spec = dataset.SequenceSpec(width=64, height=48, frames=2, seed=3)
    for _, frames in dataset.generate(spec, variants=(False, True)):
        plain, edged = frames[False], frames[True]
    changed = np.any(plain.iq != edged.iq, axis=(0, 1))
    depth = plain.channels["gt.depth"]
    jump = tofsim.discontinuities(depth, depth > 0, tofsim.EdgeNoise())
    near = np.zeros_like(jump)
    for dy in range(-2, 3):
        for dx in range(-2, 3):
            near |= tofsim._shift(jump, dy, dx)
    assert changed.any() and not (changed & ~near).any()
    for k in plain.channels:  # the ground truth is the unmixed scene
        np.testing.assert_array_equal(plain.channels[k], edged.channels[k])


def test_same_seed_gives_byte_identical_files(tmp_path):
    spec = dataset.SequenceSpec(width=40, height=30, frames=3, seed=11)
    a = dataset.write_sequence(tmp_path / "a", spec)
    b = dataset.write_sequence(tmp_path / "b", spec)
    files = sorted(p.name for p in a.iterdir())
    assert files == sorted(p.name for p in b.iterdir()) and len(files) == 4
    for name in files:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    c = dataset.write_sequence(tmp_path / "c", dataset.SequenceSpec(width=40, height=30, frames=3, seed=12))
    assert (a / "frame_00001.exr").read_bytes() != (c / "frame_00001.exr").read_bytes()


def test_load_sequence_returns_ground_truth_and_manifest(tmp_path):
    spec = dataset.SequenceSpec(width=36, height=20, frames=3, seed=2)  # not multiples of 8
    out = dataset.write_sequence(tmp_path / "s", spec)
    frames, manifest = dataset.load_sequence(out)
    assert len(frames) == 3 and manifest["preset"] == "dvtof" and len(manifest["frames"]) == 3
    assert manifest["intrinsics"]["width"] == 36 and manifest["noise"]["sigma_read"] > 0
    generated = [dataset.with_derived(f[False]) for _, f in dataset.generate(spec)]
    for f, g in zip(frames, generated):
        assert f.iq.shape == (3, 2, 20, 36)
        np.testing.assert_array_equal(f.iq, g.iq.astype(np.float16).astype(np.float32))
        np.testing.assert_allclose(f.channels["gt.depth"], g.channels["gt.depth"], rtol=2e-5)
        for k in range(3):
            for c in "IQ":
                np.testing.assert_allclose(f.channels[f"gt.f{k}.{c}"], g.channels[f"gt.f{k}.{c}"],
                                           atol=2e-3 * g.channels["gt.amplitude"].max())
    np.testing.assert_array_equal(frames[0].channels["gt.occluded"], 1)  # no predecessor


def test_clean_iq_of_generated_frame_unwraps_to_ground_truth_depth():
    spec = dataset.SequenceSpec(width=48, height=32, frames=1, seed=9)
    frame = next(dataset.generate_frames(spec))
    clean = np.stack([[frame.channels[f"gt.f{k}.I"], frame.channels[f"gt.f{k}.Q"]] for k in range(3)])
    from giga_tof_train.baselines import noisy_depth

    depth = noisy_depth(clean, frame.frequencies_hz)
    valid = frame.channels["gt.valid"] > 0
    assert np.abs(depth - frame.channels["gt.depth"])[valid].max() < 1e-3


def test_bad_input_is_refused(tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    spec = dataset.SequenceSpec(width=32, height=24, frames=2)
    with pytest.raises(InputError, match="not empty"):
        dataset.write_sequence(tmp_path / "full", spec)
    dataset.write_sequence(tmp_path / "full", spec, overwrite=True)
    assert not (tmp_path / "full" / "x").exists()
    for bad in ({"width": 8}, {"width": 100_000}, {"frames": 0}, {"frames": 10 ** 9},
                {"scene": "castle"}, {"preset": "nope"}):
        with pytest.raises(InputError):
            dataset.SequenceSpec(**{"width": 32, "height": 24, "frames": 2, **bad}).resolved()
    with pytest.raises(InputError):
        dataset.parse_size("320by240")


def test_synth_commands(tmp_path):
    from giga_tof_cl.cli import cli

    runner = CliRunner()
    res = runner.invoke(cli, ["-q", "synth", str(tmp_path / "s"), "--frames", "2", "--size", "36x20"])
    assert res.exit_code == 0, res.output
    assert len(list((tmp_path / "s").glob("*.exr"))) == 2
    res = runner.invoke(cli, ["-q", "synth", str(tmp_path / "s"), "--frames", "2"])
    assert isinstance(res.exception, InputError) and "not empty" in str(res.exception)
    res = runner.invoke(cli, ["-q", "synth-dataset", str(tmp_path / "d"), "--scenes", "2",
                              "--paths", "1", "--frames", "2", "--size", "32x24"])
    assert res.exit_code == 0, res.output
    for split in dataset.SPLITS:
        assert len(dataset.find_sequences(tmp_path / "d" / split)) == 1
    info = __import__("json").loads((tmp_path / "d" / "dataset.json").read_text())
    assert not set(info["scene_seeds"]["train"]) & set(info["scene_seeds"]["test"])


def test_dataset_written_by_worker_processes_is_identical(tmp_path):
    dataset.write_dataset(tmp_path / "one", 2, 1, 2, width=32, height=24)
    dataset.write_dataset(tmp_path / "two", 2, 1, 2, width=32, height=24, jobs=2)
    files = sorted(p.relative_to(tmp_path / "one") for p in (tmp_path / "one").rglob("*") if p.is_file())
    assert len(files) == 3 * 3 + 1  # 3 sequences of 2 frames + manifest, dataset.json
    for f in files:
        assert (tmp_path / "one" / f).read_bytes() == (tmp_path / "two" / f).read_bytes(), f


def test_random_access_generation_equals_sequential():
    spec = dataset.SequenceSpec(width=40, height=30, frames=5, seed=8)
    sequential = list(dataset.generate_frames(spec))
    picked = list(dataset.generate_frames(spec, frames=[3, 1]))
    for got, t in zip(picked, [3, 1]):
        np.testing.assert_array_equal(got.iq, sequential[t].iq)
        for k, a in sequential[t].channels.items():
            np.testing.assert_array_equal(got.channels[k], a)
    with pytest.raises(InputError):
        list(dataset.generate_frames(spec, frames=[5]))


def test_missing_egl_names_the_debian_packages(monkeypatch):
    import moderngl
    from giga_tof_train.synth.render import create_context

    from giga_tof_cl.errors import DeviceError

    def no_egl(**kwargs):
        raise Exception("libEGL.so.1: cannot open shared object file")  # noqa: TRY002 -- as glcontext does

    monkeypatch.setattr(moderngl, "create_standalone_context", no_egl)
    with pytest.raises(DeviceError, match="libegl1.*libegl-mesa0.*libgl1-mesa-dri"):
        create_context()


def test_standard_normal_draws_have_standard_normal_moments():
    z = tofsim.standard_normal(np.random.default_rng(5), (3, 333, 1001))  # odd count
    assert z.shape == (3, 333, 1001) and z.dtype == np.float32 and np.isfinite(z).all()
    flat = z.ravel().astype(np.float64)
    assert abs(flat.mean()) < 5e-3 and abs(flat.std() - 1) < 5e-3
    assert abs(np.mean(flat ** 4) - 3) < 0.05  # Gaussian kurtosis, not e.g. uniform's 1.8
    assert abs(np.mean(np.abs(flat) > 3) - 2.7e-3) < 5e-4  # the tails are there
    half = flat.size // 2  # draws are uncorrelated, also neighbours (from one random word)
    assert abs(np.corrcoef(flat[:half], flat[half:2 * half])[0, 1]) < 5e-3
    assert abs(np.corrcoef(flat[:-1], flat[1:])[0, 1]) < 5e-3


def test_frame_files_store_each_channel_losslessly_at_its_type(tmp_path):
    spec = dataset.SequenceSpec(width=40, height=24, frames=2, seed=6)
    out = dataset.write_sequence(tmp_path / "s", spec)
    for t, variants in dataset.generate(spec):
        want = variants[False]
        got = io.read_frame(out / dataset.frame_name(t))
        np.testing.assert_array_equal(got.iq, want.iq.astype(np.float16).astype(np.float32))
        assert set(got.channels) == set(want.channels)
        for name, a in want.channels.items():
            kind = np.float16 if name in dataset.HALF_CHANNELS else np.float32
            np.testing.assert_array_equal(got.channels[name], a.astype(kind).astype(np.float32), name)
        assert np.any(got.channels["gt.depth"] != got.channels["gt.depth"].astype(np.float16))


def test_a_failing_frame_write_leaves_no_output(tmp_path, monkeypatch):
    real = dataset.write_frame

    def fail_on_frame_2(path, frame):
        if path.name == dataset.frame_name(2):
            raise OSError("disk full")
        real(path, frame)

    monkeypatch.setattr(dataset, "write_frame", fail_on_frame_2)
    with pytest.raises(OSError, match="disk full"):
        dataset.write_sequence(tmp_path / "s", dataset.SequenceSpec(width=32, height=24, frames=5))
    assert not any(tmp_path.iterdir())


def test_files_do_not_depend_on_the_pipeline_threads(tmp_path, monkeypatch):
    spec = dataset.SequenceSpec(width=40, height=30, frames=4, seed=13)
    a = dataset.write_sequence(tmp_path / "a", spec)
    monkeypatch.setattr(dataset, "PIPELINE_THREADS", 1)
    monkeypatch.setattr(dataset, "PIPELINE_DEPTH", 1)
    b = dataset.write_sequence(tmp_path / "b", spec)
    for p in sorted(a.iterdir()):
        assert p.read_bytes() == (b / p.name).read_bytes(), p.name
