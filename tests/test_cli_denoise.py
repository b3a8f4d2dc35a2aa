"""`giga-tof denoise`: network-space .npy files and streams, sensor-space frames to depth
EXR, --resume equal to an uninterrupted run, --backend torch, refusals."""
import numpy as np
import pytest
from click.testing import CliRunner

from giga_tof_cl import io
from giga_tof_cl.cli import cli
from giga_tof_cl.engine import Engine
from giga_tof_cl.errors import InputError

FREQS = (40e6, 100e6 / 3.3, 100e6 / 1.7)


@pytest.fixture(scope="module")
def model_path(models):
    return models["giga-tof"].path


def run(*args):
    result = CliRunner().invoke(cli, ["-q", "denoise", *map(str, args)])
    if result.exception and not isinstance(result.exception, SystemExit):
        raise result.exception
    assert result.exit_code == 0, result.output
    return result


def network_frames(n, h=17, w=30, seed=0):
    rng = np.random.default_rng(seed)
    return [(0.5 * rng.standard_normal((2, h, w))).astype(np.float32) for _ in range(n)]


def test_npy_file_writes_network_space_result(tmp_path, model_path, rt):
    x = network_frames(1)[0]
    np.save(tmp_path / "one.npy", x)
    run(tmp_path / "one.npy", "-o", tmp_path / "out", "--model", model_path)
    with Engine(model_path, device=rt) as engine:
        assert np.array_equal(np.load(tmp_path / "out" / "one.npy"), engine.denoise_iq(x))


def test_npy_folder_is_one_stream_in_natural_order_and_resume_matches(tmp_path, model_path, rt):
    xs = network_frames(4, seed=1)
    seq = tmp_path / "seq"
    seq.mkdir()
    names = ["f2.npy", "f10.npy", "f1.npy", "f3.npy"]   # natural order: f1 f2 f3 f10
    for name, x in zip(names, xs):
        np.save(seq / name, x)
    order = sorted(range(4), key=lambda i: int(names[i][1:-4]))
    run(seq, "-o", tmp_path / "out", "--model", model_path)
    with Engine(model_path, device=rt) as engine:
        want = {names[i]: engine.denoise_iq(xs[i]) for i in order}
    for name, w in want.items():
        assert np.array_equal(np.load(tmp_path / "out" / name), w), name

    # an interrupted run resumed: same bits as the uninterrupted one
    for name in ("f3.npy", "f10.npy"):
        (tmp_path / "out" / name).unlink()
    with pytest.raises(InputError, match="--resume"):
        run(seq, "-o", tmp_path / "out", "--model", model_path)
    run(seq, "-o", tmp_path / "out", "--model", model_path, "--resume")
    for name, w in want.items():
        assert np.array_equal(np.load(tmp_path / "out" / name), w), name
    run(seq, "-o", tmp_path / "out", "--model", model_path, "--overwrite")
    for name, w in want.items():
        assert np.array_equal(np.load(tmp_path / "out" / name), w), name


def test_sensor_frame_to_depth_exr(tmp_path, model_path, rt):
    rng = np.random.default_rng(2)
    iq = (300 * rng.standard_normal((3, 2, 17, 30)) + 400).astype(np.float32)
    io.write_frame(tmp_path / "frame.exr", io.Frame(iq, FREQS))
    run(tmp_path / "frame.exr", "-o", tmp_path / "out", "--model", model_path)
    channels, attrs = io.read_exr(tmp_path / "out" / "frame.exr")
    expected = {"depth", "amplitude", "valid", "confidence"} | {
        f"den.f{k}.{c}" for k in range(3) for c in "IQ"}
    assert set(channels) == expected
    with Engine(model_path, device=rt) as engine:
        want = engine.denoise(io.Frame(iq, FREQS))
    np.testing.assert_array_equal(channels["depth"], want["depth"])
    np.testing.assert_array_equal(channels["den.f2.Q"], want["iq"][2, 1])
    np.testing.assert_array_equal(channels["valid"], want["valid"].astype(np.float32))
    assert "frequencies_hz" in attrs


def test_torch_backend_agrees(tmp_path, model_path):
    xs = network_frames(2, seed=3)
    for i, x in enumerate(xs):
        np.save(tmp_path / f"x{i}.npy", x)
    src = tmp_path
    run(src, "-o", tmp_path / "cl", "--model", model_path)
    run(src, "-o", tmp_path / "torch", "--model", model_path, "--backend", "torch")
    for i in range(2):
        a, b = np.load(tmp_path / "cl" / f"x{i}.npy"), np.load(tmp_path / "torch" / f"x{i}.npy")
        assert np.abs(a - b).max() <= 1e-4 * np.abs(b).max()


def test_refusals(tmp_path, model_path):
    with pytest.raises(InputError, match="no such"):
        run(tmp_path / "missing.npy", "-o", tmp_path / "out", "--model", model_path)
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    np.save(mixed / "a.npy", network_frames(1)[0])
    io.write_frame(mixed / "b.exr", io.Frame(np.ones((3, 2, 8, 8), np.float32), FREQS))
    with pytest.raises(InputError, match="mixes"):
        run(mixed, "-o", tmp_path / "out", "--model", model_path)
    sizes = tmp_path / "sizes"
    sizes.mkdir()
    np.save(sizes / "a1.npy", network_frames(1, 16, 16)[0])
    np.save(sizes / "a2.npy", network_frames(1, 8, 16)[0])
    with pytest.raises(InputError, match="a2.npy.*middle of a stream"):
        run(sizes, "-o", tmp_path / "out3", "--model", model_path)
    np.save(tmp_path / "bad.npy", np.zeros((3, 8, 8), np.float32))
    with pytest.raises(InputError):
        run(tmp_path / "bad.npy", "-o", tmp_path / "out2", "--model", model_path)
    assert not list((tmp_path / "out2").glob("*.npy"))     # nothing half-written


def test_corrupt_frame_mid_sequence_keeps_earlier_results(tmp_path, model_path, rt):
    """Frames are read ahead and written behind in an I/O thread: a corrupt third frame
    stops the run with its name, after frames 1 and 2 are fully written (and no output,
    not even a temporary file, for frames 3 and 4)."""
    xs = network_frames(4, seed=4)
    seq = tmp_path / "seq"
    seq.mkdir()
    for k, x in enumerate(xs):
        np.save(seq / f"f{k}.npy", x)
    (seq / "f2.npy").write_bytes(b"\x93NUMPY truncated")
    with pytest.raises(InputError, match="f2.npy"):
        run(seq, "-o", tmp_path / "out", "--model", model_path)
    with Engine(model_path, device=rt) as engine:
        for k in (0, 1):
            assert np.array_equal(np.load(tmp_path / "out" / f"f{k}.npy"),
                                  engine.denoise_iq(xs[k]))
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["f0.npy", "f1.npy"]


def test_torch_backend_refuses_a_device(tmp_path, model_path):
    np.save(tmp_path / "x.npy", network_frames(1)[0])
    with pytest.raises(InputError, match="--backend torch"):
        run(tmp_path / "x.npy", "-o", tmp_path / "out", "--model", model_path,
            "--backend", "torch", "--device", "0:0")
    assert not (tmp_path / "out" / "x.npy").exists()
