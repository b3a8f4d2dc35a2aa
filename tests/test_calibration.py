"""Confidence calibration (giga_tof_train.calibration) and the calibrate / reliability
commands."""
import numpy as np
import pytest
from cli_runner import run_main
from giga_tof_train import calibration
from giga_tof_train.synth import dataset

from giga_tof_cl import depth
from giga_tof_cl.errors import InputError
from giga_tof_cl.modelfile import load_model


def constructed_samples(n=20000, seed=0):
    """Features of the six kinds where 2 % of the pixels are outliers, recognisable by a
    low amplitude ratio and a large residual."""
    rng = np.random.default_rng(seed)
    outlier = rng.random(n) < 0.02
    feats = np.stack([rng.normal(5, 0.5, n),
                      np.where(outlier, rng.uniform(0.1, 0.5, n), rng.uniform(0.6, 1.0, n)),
                      rng.uniform(0, 0.1, n), rng.uniform(0, 0.05, n), np.ones(n),
                      np.where(outlier, rng.normal(-4, 1, n), rng.normal(-9, 1, n))])
    errors = np.where(outlier, rng.uniform(0.4, 2.0, n), rng.uniform(0, 0.05, n))
    return feats, errors, outlier


def test_fit_ranks_outliers_last_and_sets_the_threshold_at_the_reject_fraction():
    feats, errors, outlier = constructed_samples()
    cal = calibration.fit(feats, errors, reject=0.03)
    conf = depth.confidence(feats, cal)
    assert conf[outlier].max() < conf[~outlier].min() + 0.5   # clearly separated
    assert np.median(conf[outlier]) < 0.5 < np.median(conf[~outlier])
    assert np.mean(conf < cal.min_confidence) == pytest.approx(0.03, abs=1e-3)
    report = calibration.coverage_report(feats, errors, cal)
    assert report["coverage"] == pytest.approx(0.97, abs=1e-3)
    assert report["outliers"] < 0.1 * report["outliers_all"]
    assert depth.Calibration.from_metadata(cal.to_metadata()) == cal


def test_fit_rejects_bad_arguments():
    feats, errors, _ = constructed_samples(100)
    with pytest.raises(InputError):
        calibration.fit(feats[:3], errors)
    with pytest.raises(InputError):
        calibration.fit(feats, errors, reject=0.7)


def test_reliability_deciles_are_exact_on_a_constructed_case():
    conf = np.repeat(np.linspace(0.5, 0.95, 10), 100)
    errors = np.zeros(1000)
    errors[:30] = 1.0                 # 30 % outliers in the least confident decile
    errors[100:105] = 1.0             # 5 % in the second
    rows = calibration.reliability(conf, errors)
    assert [r["pixels"] for r in rows] == [100] * 10
    assert rows[0]["outliers"] == pytest.approx(0.3) and rows[1]["outliers"] == pytest.approx(0.05)
    assert all(r["outliers"] == 0 for r in rows[2:])
    assert rows[0]["confidence"] == pytest.approx(0.5)
    with pytest.raises(InputError):
        calibration.reliability(conf[:5], errors[:5])


def test_calibrate_and_reliability_commands_on_a_tiny_sequence(tmp_path, models):
    spec = dataset.SequenceSpec(width=40, height=32, frames=4, seed=3).resolved()
    dataset.write_sequence(tmp_path / "seq", spec)
    out = tmp_path / "calibrated.safetensors"
    rc, stdout, stderr = run_main("calibrate", str(models["glrun"].path), str(tmp_path / "seq"),
                                  "-o", str(out), "--every", "2", "--reject", "0.05")
    assert rc == 0, stderr
    _, meta = load_model(out)
    cal = depth.Calibration.from_metadata(meta["confidence"])
    assert 0 <= cal.min_confidence <= 1
    assert meta["provenance"]["confidence_calibration"]["coverage"] == pytest.approx(0.95, abs=0.01)
    rc, stdout, stderr = run_main("reliability", str(tmp_path / "seq"), "-m", str(out),
                                  "--json", str(tmp_path / "r.json"))
    assert rc == 0, stderr
    assert "decile" in stdout and (tmp_path / "r.json").is_file()
    rc, _, stderr = run_main("calibrate", str(models["glrun"].path), str(tmp_path / "seq"),
                             "-o", str(out), "--every", "0")
    assert rc == 1 and "--every" in stderr and len(stderr.strip().splitlines()) == 1
