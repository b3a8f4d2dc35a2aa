"""Ground truth from static captures (`make-gt`, giga_tof_cl.groundtruth) and the pairs
folders `train` and `eval` read, on synthetic captures whose noise-free truth is known."""
import json
import shutil

import numpy as np
import pytest
from cli_runner import run_main
from giga_tof_train.synth import dataset

from giga_tof_cl import groundtruth, io
from giga_tof_cl.errors import InputError

SIZE = (44, 36)


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """16 frames of one still view with independent noise (synth --static) and 12 frames
    of a moving camera."""
    root = tmp_path_factory.mktemp("gt")
    for name, extra in (("static", ["--static", "-n", "16"]), ("moving", ["-n", "12"])):
        code, _, err = run_main("-q", "synth", root / name, "--size", "x".join(map(str, SIZE)),
                                "--seed", "2", *extra)
        assert code == 0, err
    return root


def _frames(folder, n=None):
    files, _ = io.list_frames(folder)
    return [io.read_frame(f) for f in files[:n]]


def _clean(folder):
    frame = dataset.load_sequence(folder, [0])[0][0]
    clean = np.stack([np.stack([frame.channels[f"gt.f{k}.I"], frame.channels[f"gt.f{k}.Q"]])
                      for k in range(frame.iq.shape[0])])
    return clean, frame.channels["gt.valid"] > 0


def _rms(iq, clean, valid):
    return float(np.sqrt(np.mean(((iq - clean) ** 2)[:, :, valid])))


def test_the_average_error_falls_like_one_over_sqrt_n(capture):
    clean, valid = _clean(capture / "static")
    frames = _frames(capture / "static")
    single = _rms(frames[0].iq, clean, valid)
    e4 = _rms(groundtruth.make_ground_truth(frames[:4]).iq, clean, valid)
    e16 = _rms(groundtruth.make_ground_truth(frames).iq, clean, valid)
    assert 1.7 < single / e4 < 2.3
    assert 1.7 < e4 / e16 < 2.3


def test_ground_truth_depth_is_the_truth_within_its_noise(capture):
    truth = dataset.load_sequence(capture / "static", [0])[0][0].channels["gt.depth"]
    gt = groundtruth.make_ground_truth(_frames(capture / "static"))
    valid = gt.channels["gt.valid"] > 0
    assert valid.mean() > 0.95 and np.all(gt.channels["gt.depth"][~valid] == 0)
    assert np.median(np.abs(gt.channels["gt.depth"] - truth)[valid & (truth > 0)]) < 0.02


def test_outliers_are_left_out(capture):
    frames = _frames(capture / "static", 9)
    clean_mean = groundtruth.make_ground_truth(frames[1:]).iq
    frames[0].iq[:, :, 10:20, 10:20] = 30000.0       # a burst in one frame
    robust = groundtruth.make_ground_truth(frames).iq
    plain = np.mean([f.iq for f in frames], axis=0)
    window = (slice(None), slice(None), slice(10, 20), slice(10, 20))
    assert np.abs(plain[window] - clean_mean[window]).min() > 1000
    np.testing.assert_allclose(robust[window], clean_mean[window], atol=40)


def test_a_moving_capture_and_too_few_frames_are_refused(capture):
    with pytest.raises(InputError, match="the scene moved"):
        groundtruth.make_ground_truth(_frames(capture / "moving"))
    assert groundtruth.moved_share(np.stack([f.iq for f in _frames(capture / "static")])) < 0.01
    with pytest.raises(InputError, match="at least 2 frames"):
        groundtruth.make_ground_truth(_frames(capture / "static", 1))
    frames = _frames(capture / "static", 3)
    frames[2] = io.Frame(frames[2].iq[:, :, :8], frames[2].frequencies_hz)
    with pytest.raises(InputError, match="frame 2 has I/Q of shape"):
        groundtruth.make_ground_truth(frames)


def test_make_gt_command_and_its_refusals(capture, tmp_path):
    out = tmp_path / "gt" / "desk.exr"
    code, stdout, err = run_main("make-gt", capture / "static", "-o", out)
    assert code == 0, err
    gt = io.read_frame(out)
    assert gt.iq.shape == (3, 2, SIZE[1], SIZE[0]) and "gt.depth" in gt.channels
    assert "ground truth of 16 frames" in stdout
    made = json.loads(io.read_exr(out)[1][io.PROVENANCE_KEY])
    assert made["frames"] == 16 and made["made_by"] == "giga-tof make-gt"
    code, _, err = run_main("-q", "make-gt", capture / "static", "-o", tmp_path / "desk.npz")
    assert code == 0, err
    assert json.loads(str(np.load(tmp_path / "desk.npz")[io.PROVENANCE_KEY]))["frames"] == 16
    assert set(io.read_frame(tmp_path / "desk.npz").channels) == set(gt.channels)
    code, _, err = run_main("make-gt", capture / "static", "-o", out)
    assert code == 1 and "exists" in err and err.count("\n") == 1
    one = tmp_path / "one"
    one.mkdir()
    shutil.copy(next((capture / "static").glob("*.exr")), one)
    for args, words in ((["make-gt", one, "-o", tmp_path / "a.exr"], "at least 2 frames"),
                        (["make-gt", capture / "moving", "-o", tmp_path / "b.exr"], "moved"),
                        (["make-gt", one, "-o", tmp_path / "c.png"], ".exr or .npz"),
                        # a later make-gt averaged a ground truth written there as a frame
                        (["make-gt", one, "-o", one / "gt.exr"], "inside the capture")):
        code, _, err = run_main("-q", *args)
        assert code == 1 and words in err and err.strip().count("\n") == 0, err
        assert not (tmp_path / "a.exr").exists() and not (tmp_path / "b.exr").exists()
        assert not (one / "gt.exr").exists()
    # the authors' (9, H, W) layout stores no frequencies: the error names the options
    raw = tmp_path / "raw"
    raw.mkdir()
    for n, frame in enumerate(_frames(capture / "static", 3)):
        io.write_giga9(raw / f"f{n}.npy", frame)
    code, _, err = run_main("make-gt", raw, "--format", "giga9", "-o", tmp_path / "d.exr")
    assert code == 1 and "--sensor" in err
    code, _, err = run_main("make-gt", raw, "--format", "giga9", "--sensor", "dvtof", "-o",
                            tmp_path / "d.exr")
    assert code == 0, err


@pytest.fixture(scope="module")
def pairs(capture, tmp_path_factory):
    """A pairs folder: the static capture's frames and the ground truth made from them."""
    root = tmp_path_factory.mktemp("pairs") / "desk"
    shutil.copytree(capture / "static", root / "noisy", ignore=shutil.ignore_patterns("*.json"))
    (root / "gt").mkdir()
    code, _, err = run_main("-q", "make-gt", capture / "static", "-o", root / "gt" / "desk.exr")
    assert code == 0, err
    return root


def test_pairs_folder_layout_and_its_refusals(pairs, tmp_path):
    files = groundtruth.pair_files(pairs)
    assert len(files) == 16 and {g.name for _, g in files} == {"desk.exr"}
    frame = groundtruth.read_pair(*files[0])
    assert {"gt.depth", "gt.valid", "gt.f0.I", "gt.f2.Q"} <= set(frame.channels)
    # names must match where gt/ holds more than one frame
    bad = tmp_path / "bad"
    shutil.copytree(pairs, bad)
    shutil.copy(bad / "gt" / "desk.exr", bad / "gt" / "frame_00000.exr")
    with pytest.raises(InputError, match="frame_00001.exr has no ground truth"):
        groundtruth.pair_files(bad)
    for f in list((bad / "noisy").iterdir())[1:]:
        f.unlink()
    (bad / "gt" / "desk.exr").rename(bad / "gt" / "other.exr")
    (bad / "noisy" / next((bad / "noisy").iterdir()).name).rename(bad / "noisy" / "frame_00000.exr")
    with pytest.raises(InputError, match="other.exr has no noisy frame"):
        groundtruth.pair_files(bad)
    # a ground truth of another size
    small = tmp_path / "small"
    small.mkdir()
    frame = io.read_frame(pairs / "gt" / "desk.exr")
    io.write_frame(small / "g.exr", io.Frame(frame.iq[:, :, :8, :8], frame.frequencies_hz))
    with pytest.raises(InputError, match="the ground truth has I/Q of shape"):
        groundtruth.read_pair(files[0][0], small / "g.exr")
    half = tmp_path / "half"
    shutil.copytree(pairs / "noisy", half / "noisy")
    code, _, err = run_main("eval", half, "-m", "noisy")
    assert code == 1 and "no gt/ folder" in err and err.count("\n") == 1


def test_pairs_folders_are_chosen_first_and_a_format_needs_them(pairs, capture):
    assert groundtruth.pairs_folders(pairs, "giga9") == [pairs]
    assert groundtruth.pairs_folders(pairs.parent) == [pairs]      # a folder of pairs folders
    assert groundtruth.pairs_folders(capture / "static") == []    # generated: another reader
    with pytest.raises(InputError, match="reads the noisy frames of pairs folders"):
        groundtruth.pairs_folders(capture / "static", "giga9")


def test_eval_on_a_pairs_folder_prints_metrics(pairs, tmp_path):
    code, out, err = run_main("eval", pairs.parent, "-m", "noisy", "-m", "glrun",
                              "--json", tmp_path / "r.json")
    assert code == 0, err
    rows = json.loads((tmp_path / "r.json").read_text())
    assert [r["frames"] for r in rows] == [16, 16]
    assert all(0 < r["MAE"] < 0.2 and r["coverage"] > 0.9 for r in rows)
    assert rows[0]["TEPE"] is None or np.isnan(rows[0]["TEPE"])   # no flow in a pairs folder
    assert "noisy" in out and "glrun" in out


def test_train_on_a_pairs_folder_runs_end_to_end(pairs, tmp_path):
    code, _, err = run_main("-q", "train", pairs, "--arch", "glrun", "--epochs", "1",
                              "--steps-per-epoch", "2", "--crop", "16", "--batch", "2",
                              "--val-frames", "2", "--threads", "1", "--out", tmp_path / "run")
    assert code == 0, err
    assert (tmp_path / "run" / "best.safetensors").is_file()
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert any(r["type"] == "val" and np.isfinite(r["val_l1"]) for r in log)


def test_pairs_frames_without_frequencies_take_the_sensor_option(pairs, tmp_path):
    raw = tmp_path / "raw"
    (raw / "noisy").mkdir(parents=True)
    shutil.copytree(pairs / "gt", raw / "gt")
    for n, (noisy, _) in enumerate(groundtruth.pair_files(pairs)[:3]):
        io.write_npy(raw / "noisy" / f"f{n}.npy", io.read_frame(noisy).iq)   # I/Q alone
    code, _, err = run_main("eval", raw, "-m", "noisy")
    assert code == 1 and err.count("\n") == 1
    assert "not their modulation frequencies" in err and "--sensor" in err
    code, _, err = run_main("-q", "eval", raw, "-m", "noisy", "--sensor", "dvtof")
    assert code == 0, err


def test_pairs_in_the_authors_giga9_layout_with_format(pairs, tmp_path, capture):
    nine = tmp_path / "nine"
    (nine / "noisy").mkdir(parents=True)
    shutil.copytree(pairs / "gt", nine / "gt")
    for n, (noisy, _) in enumerate(groundtruth.pair_files(pairs)[:3]):
        io.write_giga9(nine / "noisy" / f"f{n}.npy", io.read_frame(noisy))
    code, _, err = run_main("-q", "eval", nine, "-m", "noisy", "--format", "giga9",
                            "--sensor", "dvtof", "--json", tmp_path / "r.json")
    assert code == 0, err
    assert json.loads((tmp_path / "r.json").read_text())[0]["frames"] == 3
    code, _, err = run_main("eval", capture / "static", "-m", "noisy", "--format", "giga9")
    assert code == 1 and "reads the noisy frames of pairs folders" in err
