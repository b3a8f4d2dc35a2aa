"""`giga-tof denoise`: network-space .npy files and streams, sensor-space frames to depth
EXR, --resume equal to an uninterrupted run, --backend torch, refusals."""
import numpy as np
import pytest
from click.testing import CliRunner

from giga_tof_cl import io
from giga_tof_cl.cli import cli
from giga_tof_cl.cli.denoise import RECORD_NAME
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
    with pytest.raises(InputError, match="a2.npy: frames of different sizes in one sequence: "
                                         "16x8 with 1 frequency here, 16x16 with 1 frequency "
                                         "in a1.npy before it"):
        run(sizes, "-o", tmp_path / "out3", "--model", model_path)
    np.save(tmp_path / "bad.npy", np.zeros((3, 8, 8), np.float32))
    with pytest.raises(InputError):
        run(tmp_path / "bad.npy", "-o", tmp_path / "out2", "--model", model_path)
    assert not list((tmp_path / "out2").glob("*.npy"))     # nothing half-written
    # the input folder as -o: its results would join its frames (and make it unreadable)
    with pytest.raises(InputError, match="is the input folder"):
        run(sizes, "-o", sizes / ".." / "sizes", "--model", model_path)
    assert sorted(p.name for p in sizes.iterdir()) == ["a1.npy", "a2.npy"]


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
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [RECORD_NAME, "f0.npy",
                                                                    "f1.npy"]


def test_torch_backend_refuses_a_device(tmp_path, model_path):
    np.save(tmp_path / "x.npy", network_frames(1)[0])
    with pytest.raises(InputError, match="--backend torch"):
        run(tmp_path / "x.npy", "-o", tmp_path / "out", "--model", model_path,
            "--backend", "torch", "--device", "0:0")
    assert not (tmp_path / "out" / "x.npy").exists()


# ---------------------------------------------------------------- the output folder

def sensor_frames(n, h=17, w=30, seed=0):
    rng = np.random.default_rng(seed)
    return [io.Frame((300 * rng.standard_normal((3, 2, h, w)) + 400).astype(np.float32), FREQS)
            for _ in range(n)]


def _sequence(folder, frames):
    folder.mkdir()
    for k, frame in enumerate(frames):
        if isinstance(frame, np.ndarray):
            np.save(folder / f"f{k}.npy", frame)
        else:
            io.write_frame(folder / f"f{k}.exr", frame)
    return folder


def _cli_subprocess(*args):
    import subprocess
    import sys
    return subprocess.Popen([sys.executable, "-m", "giga_tof_cl", "-q", "denoise",
                             *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def test_second_run_into_a_locked_folder_refuses_and_a_stale_lock_is_taken_over(tmp_path,
                                                                              model_path,
                                                                              models):
    """Two runs into one folder mixed the models' frames silently: the second refuses
    with one line while the first holds the lock; a lock left by a killed run is taken."""
    import signal
    import time

    from cli_runner import run_main

    from giga_tof_cl.cli.denoise import LOCK_NAME

    seq = _sequence(tmp_path / "seq", network_frames(400, 64, 96, seed=5))
    out = tmp_path / "out"
    first = _cli_subprocess(seq, "-o", out, "--model", model_path)
    try:
        while not list(out.glob("f*.npy")):          # the lock is held from before this
            assert first.poll() is None, first.communicate()[1]
            time.sleep(0.01)
        code, _, err = run_main("denoise", seq, "-o", out, "--model", models["glrun"].path,
                                "--resume")
        assert code == 1 and len(err.strip().splitlines()) == 1, err
        assert f"being written by another giga-tof denoise (pid {first.pid})" in err
        first.send_signal(signal.SIGKILL)            # no cleanup at all: the lock file stays
        first.wait(timeout=60)
    finally:
        if first.poll() is None:
            first.kill()
    assert (out / LOCK_NAME).exists()
    code, _, err = run_main("-q", "denoise", seq, "-o", out, "--model", model_path, "--resume")
    assert code == 0, err
    assert not (out / LOCK_NAME).exists()
    assert len(list(out.glob("f*.npy"))) == 400


@pytest.mark.parametrize("kind", ["npy", "exr"])
def test_resume_writes_damaged_outputs_again(tmp_path, model_path, rt, kind):
    """--resume trusted an output truncated to 1000 bytes: each existing output is checked
    against its record (size, SHA-256, model, settings) before it is skipped."""
    frames = network_frames(4, seed=6) if kind == "npy" else sensor_frames(4, seed=6)
    seq = _sequence(tmp_path / "seq", frames)
    out = tmp_path / "out"
    run(seq, "-o", out, "--model", model_path)
    whole = {p.name: p.read_bytes() for p in out.glob(f"f*.{kind}")}
    damaged = out / f"f2.{kind}"
    damaged.write_bytes(whole[damaged.name][:1000])
    flipped = bytearray(whole[f"f1.{kind}"])
    flipped[-5] ^= 1                                # same size, other bytes
    (out / f"f1.{kind}").write_bytes(bytes(flipped))
    before = (out / f"f0.{kind}").stat().st_mtime_ns
    result = CliRunner().invoke(cli, ["denoise", str(seq), "-o", str(out), "--model",
                                      str(model_path), "--resume"])
    assert result.exit_code == 0, result.output
    assert "writing again 2 existing output(s)" in result.output
    assert {p.name: p.read_bytes() for p in out.glob(f"f*.{kind}")} == whole
    assert (out / f"f0.{kind}").stat().st_mtime_ns == before     # the whole one was kept


def test_resume_with_another_model_writes_everything_again(tmp_path, model_path, models):
    seq = _sequence(tmp_path / "seq", sensor_frames(3, seed=7))
    out = tmp_path / "out"
    run(seq, "-o", out, "--model", models["glrun"].path)
    run(seq, "-o", out, "--model", model_path, "--resume")
    run(seq, "-o", tmp_path / "clean", "--model", model_path)
    for k in range(3):
        a, _ = io.read_exr(out / f"f{k}.exr")
        b, attrs = io.read_exr(tmp_path / "clean" / f"f{k}.exr")
        assert all(np.array_equal(a[c], b[c]) for c in b), k
    assert "model_sha256" in attrs["giga_tof_denoise"]   # the EXR names what made it


def test_stale_temp_files_of_a_killed_run_are_removed(tmp_path, model_path, dead_pid):
    seq = _sequence(tmp_path / "seq", network_frames(2, seed=8))
    out = tmp_path / "out"
    run(seq, "-o", out, "--model", model_path)
    stale = [out / f".f1.tmp-{dead_pid}-0badc0de.npy", out / f".f7.tmp-{dead_pid}-12345678.exr"]
    for p in stale:
        p.write_bytes(b"")
    foreign = out / ".notes.txt"                    # not our naming: left alone
    foreign.write_text("mine")
    run(seq, "-o", out, "--model", model_path, "--resume")
    assert not any(p.exists() for p in stale) and foreign.exists()


def test_failed_run_removes_the_output_folders_it_created(tmp_path, model_path):
    np.save(tmp_path / "bad.npy", np.zeros((3, 8, 8), np.float32))     # not (2, H, W)
    out = tmp_path / "a" / "b" / "out"
    with pytest.raises(InputError):
        run(tmp_path / "bad.npy", "-o", out, "--model", model_path)
    assert not (tmp_path / "a").exists()
    existing = tmp_path / "existing"
    existing.mkdir()
    with pytest.raises(InputError):
        run(tmp_path / "bad.npy", "-o", existing, "--model", model_path)
    assert existing.is_dir() and list(existing.iterdir()) == []   # not ours to remove


def test_lock_and_record_never_write_through_a_link(tmp_path, model_path):
    """As root, opening the lock through a planted link truncated the file it pointed at."""
    from cli_runner import run_main

    from giga_tof_cl.cli.denoise import LOCK_NAME

    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    out = tmp_path / "out"
    out.mkdir()
    np.save(tmp_path / "x.npy", network_frames(1)[0])
    (out / LOCK_NAME).symlink_to(victim)
    code, _, err = run_main("denoise", tmp_path / "x.npy", "-o", out, "--model", model_path)
    assert code == 1 and len(err.strip().splitlines()) == 1, err
    (out / LOCK_NAME).unlink()
    (out / RECORD_NAME).symlink_to(victim)
    code, _, err = run_main("denoise", tmp_path / "x.npy", "-o", out, "--model", model_path)
    assert code == 1 and len(err.strip().splitlines()) == 1, err
    assert victim.read_text() == "precious\n"


def test_unwrap_and_min_confidence_options_change_validity_and_resume_redoes(tmp_path):
    """--min-confidence 1 keeps (almost) nothing valid; a resumed run with other depth
    settings writes its outputs again."""
    import numpy as np
    from cli_runner import run_main

    from giga_tof_cl import tof
    freqs = tof.PRESETS["dvtof"].frequencies_hz
    rng = np.random.default_rng(0)
    d = rng.uniform(1, 5, (16, 24))
    iq = tof.depth_amplitude_to_frame_iq(d, 500.0, freqs)
    inp = tmp_path / "in"
    inp.mkdir()
    np.savez(inp / "frame0.npz", iq=iq.astype(np.float32), frequencies_hz=np.array(freqs))
    out = tmp_path / "out"
    rc, _, err = run_main("denoise", inp, "-o", out, "-m", "glrun-dvtof", "--unwrap", "pixel")
    assert rc == 0, err
    from giga_tof_cl.io import read_exr
    first, _ = read_exr(next(out.glob("*.exr")))
    assert first["valid"].mean() > 0.9
    rc, _, err = run_main("denoise", inp, "-o", out, "-m", "glrun-dvtof", "--resume",
                          "--min-confidence", "1")
    assert rc == 0, err
    second, _ = read_exr(next(out.glob("*.exr")))
    assert second["valid"].mean() < 0.05
    rc, _, err = run_main("denoise", inp, "-o", out, "--unwrap", "median")
    assert rc == 2 and "median" in err


# --- sensors, input formats, writers --------------------------------------------------------

def _kinect_scene(h=12, w=16):
    """A kinect-v2 frame of a plane at 2.5 m (clean I/Q), without stored frequencies."""
    from giga_tof_cl import tof

    freqs = tof.PRESETS["kinect-v2"].frequencies_hz
    iq = tof.depth_amplitude_to_frame_iq(np.full((h, w), 2.5), 800.0, freqs)
    return iq, freqs


def test_frequencies_are_never_guessed_and_sensor_is_recorded(tmp_path, model_path):
    from cli_runner import run_main

    iq, freqs = _kinect_scene()
    np.savez_compressed(tmp_path / "k.npz", iq=iq)      # no frequencies_hz stored
    code, _, err = run_main("denoise", tmp_path / "k.npz", "-o", tmp_path / "out",
                            "--model", model_path)
    assert code == 1 and len(err.strip().splitlines()) == 1
    assert "--sensor NAME|FILE or --frequencies" in err
    assert not (tmp_path / "out").exists()                 # nothing half-written
    run(tmp_path / "k.npz", "-o", tmp_path / "out", "--model", model_path, "--sensor", "kinect-v2")
    _, attrs = io.read_exr(tmp_path / "out" / "k.exr")
    assert io._parse_frequencies(attrs["frequencies_hz"], "k") == freqs
    provenance = __import__("json").loads(attrs["provenance"])
    assert provenance["sensor"] == "kinect-v2" and provenance["package"].startswith("giga-tof-cl")
    run(tmp_path / "k.npz", "-o", tmp_path / "out2", "--model", model_path,
        "--frequencies", "80MHz,16MHz,120MHz")
    code, _, err = run_main("denoise", tmp_path / "k.npz", "-o", tmp_path / "out3",
                            "--model", model_path, "--sensor", "dvtof", "--frequencies", "20MHz")
    assert code == 1 and "exclude each other" in err


def test_single_frequency_sensor_decodes_within_its_unambiguous_range(tmp_path, model_path):
    from giga_tof_cl import tof

    f = 20e6
    depth = np.linspace(0.5, 7.0, 12 * 16).reshape(12, 16)
    iq = tof.depth_amplitude_to_frame_iq(depth, 2000.0, [f])
    np.save(tmp_path / "one.npy", iq)
    run(tmp_path / "one.npy", "-o", tmp_path / "out", "--model", model_path, "--format", "npy",
        "--sensor", "generic-1f", "--min-confidence", "0")
    channels, _ = io.read_exr(tmp_path / "out" / "one.exr")
    assert channels["depth"].max() <= tof.unit_range(f) + 1e-6


def test_giga9_layout_and_a_readme_in_the_frames_folder(tmp_path, model_path):
    from cli_runner import run_main

    frame = sensor_frames(1, 12, 16)[0]
    folder = tmp_path / "seq"
    folder.mkdir()
    io.write_giga9(folder / "a.npy", frame)
    raw = np.load(folder / "a.npy")
    np.testing.assert_array_equal(raw[1], frame.iq[0, 0])     # channel 1: I of frequency 0
    np.testing.assert_array_equal(raw[3], frame.iq[1, 1])     # channel 3: Q of frequency 1
    assert io.read_frame(folder / "a.npy", FREQS, fmt="giga9").iq.tobytes() == frame.iq.tobytes()
    io.write_frame(folder / "b.exr", frame)
    (folder / "README").write_text("captured on a Tuesday\n")
    code, _, err = run_main("denoise", folder / "b.exr", "-o", tmp_path / "o0", "--model",
                            model_path)
    assert code == 0
    seq = tmp_path / "exrs"
    seq.mkdir()
    io.write_frame(seq / "b.exr", frame)
    (seq / "LICENSE").write_text("MIT\n")
    code, _, err = run_main("denoise", seq, "-o", tmp_path / "o1", "--model", model_path)
    assert code == 0 and "skipped 1 file(s)" in err and "LICENSE" in err
    g9 = tmp_path / "g9"
    g9.mkdir()
    io.write_giga9(g9 / "a.npy", frame)
    run(g9, "-o", tmp_path / "o2", "--model", model_path, "--format", "giga9", "--sensor", "dvtof")
    assert (tmp_path / "o2" / "a.exr").is_file()


def test_write_png16_ply_preview_with_the_sensor_intrinsics(tmp_path, model_path):
    from PIL import Image
    from plyfile import PlyData

    iq, freqs = _kinect_scene()
    np.savez_compressed(tmp_path / "k.npz", iq=iq, frequencies_hz=np.array(freqs))
    profile = tmp_path / "cam.toml"
    profile.write_text('name = "cam"\nfrequencies_hz = [80e6, 16e6, 120e6]\nmax_range_m = 18.0\n'
                       'width = 16\nheight = 12\n[intrinsics]\nfx = 20.0\nfy = 20.0\n'
                       'cx = 7.5\ncy = 5.5\n')
    run(tmp_path / "k.npz", "-o", tmp_path / "out", "--model", model_path, "--sensor", profile,
        "--write", "exr,png16,ply,preview", "--min-confidence", "0")
    out = tmp_path / "out"
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == \
        ["k.depth.png", "k.exr", "k.ply", "k.preview.png"]
    png = Image.open(out / "k.depth.png")
    assert png.text["depth_convention"] == "planar" and '"cam"' in png.text["provenance"]
    assert "confidence" in PlyData.read(str(out / "k.ply"))["vertex"].data.dtype.names
    assert Image.open(out / "k.preview.png").mode == "RGB"


def test_a_stream_of_frames_of_other_modulation_frequencies_is_refused(tmp_path, model_path,
                                                                       models):
    """Each frequency continues its own stream: a frame of another sensor mode went on
    silently against the previous mode's frames. glrun has no stream and takes it."""
    folder = tmp_path / "in"
    folder.mkdir()
    rng = np.random.default_rng(5)
    for i, freqs in enumerate((FREQS, (80e6, 16e6, 120e6), FREQS)):
        iq = (300 * rng.standard_normal((3, 2, 12, 20)) + 500).astype(np.float32)
        io.write_frame(folder / f"f{i}.npz", io.Frame(iq, freqs))
    with pytest.raises(InputError, match=r"f1.npz: frames of different modulation frequencies "
                                         r"in one sequence: 80, 16, 120 MHz here, 40, "
                                         r"30.303, 58.8235 MHz in f0.npz before it"):
        run(folder, "-o", tmp_path / "out", "--model", model_path)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [RECORD_NAME, "f0.exr"]
    run(folder, "-o", tmp_path / "glrun", "--model", models["glrun"].path)
    assert len(list((tmp_path / "glrun").glob("f*.exr"))) == 3
