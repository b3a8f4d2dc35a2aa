"""--sensor / --frequencies on `synth` and `eval` (denoise's are in test_cli_denoise.py), and
the compile feedback around progress bars."""
import json
import logging

import numpy as np
import pytest
from cli_runner import run_main
from giga_tof_train.synth import dataset

from giga_tof_cl import io, sensors, tof


@pytest.fixture(scope="module")
def one_freq(tmp_path_factory):
    """A 3-frame sequence of the generic single-frequency sensor (20 MHz: 7.49 m)."""
    out = tmp_path_factory.mktemp("sensor") / "one"
    code, _, err = run_main("-q", "synth", out, "-n", "3", "--size", "44x36", "--sensor",
                            "generic-1f", "--seed", "3")
    assert code == 0, err
    return out


def test_synth_renders_the_sensor_and_records_it(one_freq):
    manifest = json.loads((one_freq / "manifest.json").read_text())
    profile = sensors.load_profile("generic-1f")
    assert manifest["sensor"]["name"] == "generic-1f"
    assert manifest["frequencies_hz"] == list(profile.frequencies_hz)
    frames, _ = dataset.load_sequence(one_freq)
    for f in frames:
        assert f.frequencies_hz == profile.frequencies_hz and f.iq.shape == (1, 2, 36, 44)
        gt = f.channels["gt.depth"]
        # the sensor's range bounds the ground truth; the room reaches beyond it
        assert gt.max() <= profile.max_range_m and (gt > 0).mean() > 0.5


def test_synth_kinect_profile_scales_its_intrinsics_and_phase_steps(tmp_path):
    code, _, err = run_main("-q", "synth", tmp_path / "k", "-n", "1", "--size", "64x53",
                            "--sensor", "kinect-v2")
    assert code == 0, err
    manifest = json.loads((tmp_path / "k" / "manifest.json").read_text())
    k = sensors.load_profile("kinect-v2").intrinsics
    assert manifest["phase_steps"] == 3
    assert manifest["intrinsics"]["fx"] == pytest.approx(k.fx * 64 / 512)
    assert manifest["intrinsics"]["cx"] == pytest.approx((k.cx + 0.5) * 64 / 512 - 0.5)
    assert manifest["frequencies_hz"] == [80e6, 16e6, 120e6]


def test_synth_frequencies_alone_keep_the_preset_and_sensor_excludes_preset(tmp_path):
    code, _, err = run_main("-q", "synth", tmp_path / "f", "-n", "1", "--size", "32x24",
                            "--preset", "kinect-v2", "--frequencies", "60MHz,80MHz")
    assert code == 0, err
    manifest = json.loads((tmp_path / "f" / "manifest.json").read_text())
    assert manifest["frequencies_hz"] == [60e6, 80e6] and manifest["phase_steps"] == 3
    code, _, err = run_main("synth", tmp_path / "g", "--sensor", "dvtof", "--preset", "dvtof")
    assert code == 1 and err.count("\n") == 1 and "exclude" in err
    assert not (tmp_path / "g").exists()


def test_eval_single_frequency_decodes_within_the_unambiguous_range(one_freq, tmp_path):
    code, _, err = run_main("-q", "eval", one_freq, "-m", "noisy", "-m", "giga-tof",
                              "--sensor", "generic-1f", "--json", tmp_path / "r.json")
    assert code == 0, err
    rows = json.loads((tmp_path / "r.json").read_text())
    assert [r["sensor"] for r in rows] == ["generic-1f", "generic-1f"]
    assert all(0 < r["MAE"] < 0.5 and r["coverage"] > 0.5 for r in rows)
    # the frames store their frequency: without --sensor they decode the same way
    code, _, err = run_main("-q", "eval", one_freq, "-m", "noisy", "--json", tmp_path / "s.json")
    assert code == 0, err
    row = json.loads((tmp_path / "s.json").read_text())[0]
    assert row["sensor"] is None and row["MAE"] == pytest.approx(rows[0]["MAE"])


def test_eval_refuses_a_sensor_whose_frequencies_differ_from_the_frames(one_freq):
    code, _, err = run_main("eval", one_freq, "-m", "noisy", "--sensor", "dvtof")
    assert code == 1 and err.count("\n") == 1
    assert "holds 1 frequency of I/Q but 3 frequencies were given" in err
    code, _, err = run_main("eval", one_freq, "-m", "noisy", "--frequencies", "30MHz")
    assert code == 1 and err.count("\n") == 1
    assert "stores frequencies 20 MHz, but 30 MHz were given" in err
    code, _, err = run_main("eval", one_freq, "--sensor", "dvtof", "--frequencies", "20MHz")
    assert code == 1 and "exclude each other" in err


def test_baselines_decode_one_frequency_within_its_range():
    from giga_tof_train import baselines

    f = 20e6
    depth = np.array([[1.0, 5.0, 7.0]], np.float32)
    iq = tof.depth_amplitude_to_frame_iq(depth, 500.0, [f])
    out = baselines.noisy(iq, (f,))
    np.testing.assert_allclose(out["depth"], depth, atol=1e-3)
    assert out["depth"].max() < tof.unit_range(f)


# ------------------------------------------------------------------ compile feedback

class _CompilingEngine:
    """An engine whose first frame logs what a cold kernel build logs (our note and
    pyopencl's chatter), as the real one does while it compiles."""
    streaming, architecture = False, "glrun"

    def __init__(self):
        from giga_tof_cl import depth, runtime

        runtime._cl()          # pyopencl loaded through the runtime, as an engine loads it
        self.depth_settings = depth.DepthSettings()
        self.calls = 0

    def denoise(self, frame):
        if self.calls == 0:
            logging.getLogger("giga_tof_cl.runtime").info("compiling kernels for DEVICE "
                                                          "(first run only)")
            logging.getLogger("pyopencl").info("build program: kernel 'x' was part of a "
                                               "lengthy uncached source build")
        self.calls += 1
        h, w = frame.iq.shape[2:]
        return {"depth": np.ones((h, w), np.float32), "amplitude": np.ones((h, w), np.float32),
                "valid": np.ones((h, w), bool), "confidence": np.ones((h, w), np.float32),
                "iq": frame.iq.copy()}

    def close(self):
        pass


def test_denoise_progress_bar_starts_after_the_first_frame_built_the_kernels(tmp_path,
                                                                            monkeypatch):
    from giga_tof_cl.cli import denoise

    (tmp_path / "in").mkdir()
    for t in range(3):
        iq = np.full((3, 2, 8, 8), 100.0 + t, np.float32)
        io.write_frame(tmp_path / "in" / f"f{t}.npz",
                       io.Frame(iq, tof.get_preset("dvtof").frequencies_hz))
    monkeypatch.setattr(denoise, "make_engine", lambda *a, **k: _CompilingEngine())
    # as in a shell: the command's logging.basicConfig puts its handler on stderr
    monkeypatch.setattr(logging.root, "handlers", [])
    monkeypatch.setattr(logging.root, "level", logging.root.level)
    code, _, err = run_main("denoise", tmp_path / "in", "-o", tmp_path / "out")
    assert code == 0, err
    note = err.index("compiling kernels for DEVICE")
    assert "%|" not in err[:note]               # no bar before the build's note
    assert err[note:].split("\n", 1)[0].strip() == "compiling kernels for DEVICE (first run only)"
    assert "3/3" in err[note:]                  # the bar ran after it
    assert "lengthy" not in err                 # pyopencl's chatter: --verbose only


def test_pyopencl_chatter_is_debug_only(caplog):
    from giga_tof_cl import runtime

    runtime._demote_pyopencl_log()
    logging.getLogger("giga_tof_cl").setLevel(logging.INFO)
    with caplog.at_level(logging.INFO):
        logging.getLogger("pyopencl").info("build program: lengthy uncached source build")
    assert not caplog.records
    with caplog.at_level(logging.DEBUG):
        logging.getLogger("giga_tof_cl").setLevel(logging.DEBUG)
        logging.getLogger("pyopencl").info("build program: lengthy uncached source build")
    assert [r.levelname for r in caplog.records] == ["DEBUG"]
    logging.getLogger("giga_tof_cl").setLevel(logging.NOTSET)


def test_synth_dataset_renders_the_sensor_in_every_sequence(tmp_path):
    code, _, err = run_main("-q", "synth-dataset", tmp_path / "d", "--scenes", "2", "--paths",
                            "1", "--frames", "2", "--size", "32x24", "--sensor", "generic-2f")
    assert code == 0, err
    assert json.loads((tmp_path / "d" / "dataset.json").read_text())["sensor"] == "generic-2f"
    for split in dataset.SPLITS:
        (seq,) = dataset.find_sequences(tmp_path / "d" / split)
        manifest = json.loads((seq / "manifest.json").read_text())
        assert manifest["frequencies_hz"] == [80e6, 100e6] and manifest["sensor"]["name"] == "generic-2f"
    code, _, err = run_main("synth-dataset", tmp_path / "e", "--sensor", "dvtof", "--preset",
                            "dvtof")
    assert code == 1 and "exclude" in err
