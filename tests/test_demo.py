"""`giga-tof demo` end to end on a tiny sequence with random-weight models (the shipped
ones are trained separately): files, metrics consistent with the EXRs, reruns, refusals,
no torch import."""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from giga_tof_train import demo as demo_module
from giga_tof_train import metrics
from giga_tof_train.evaluation import JSON_KEYS
from PIL import Image

from giga_tof_cl import io
from giga_tof_cl.errors import ModelFileError

REPO = Path(__file__).resolve().parents[1]
W, H, N = 40, 24, 3


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory, models):
    """The shared random-weight models under the shipped names the demo loads."""
    folder = tmp_path_factory.mktemp("demo-models")
    for arch, name in (("glrun", "glrun-dvtof"), ("giga-tof", "giga-tof-dvtof"),
                       ("giga-tof-st", "giga-tof-st-dvtof")):
        shutil.copy(models[arch].path, folder / f"{name}.safetensors")
    return folder


def demo(out, model_dir, *extra):
    """The demo in a fresh interpreter that fails if torch gets imported."""
    code = ("import sys\nfrom giga_tof_cl.cli import main\ncode = 0\n"
            "try:\n    main(sys.argv[1:])\nexcept SystemExit as e:\n    code = e.code\n"
            "assert 'torch' not in sys.modules, 'the demo imported torch'\nsys.exit(code)\n")
    args = ["demo", "--out", str(out), "--frames", str(N), "--size", f"{W}x{H}",
            "--model-dir", str(model_dir), *map(str, extra)]
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          check=False, timeout=600, env={**os.environ, "PYTHONPATH": str(REPO)})


def test_demo_writes_everything_and_metrics_match_the_files(tmp_path, model_dir):
    out = tmp_path / "demo"
    r = demo(out, model_dir, "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary == json.loads((out / "metrics.json").read_text())
    rows = {row["method"]: row for row in summary["methods"]}
    assert list(rows) == ["noisy", "glrun-dvtof", "giga-tof-dvtof", "giga-tof-st-dvtof"]
    for row in rows.values():
        assert tuple(row) == JSON_KEYS          # the rows of `giga-tof eval`
        assert row["frames"] == N and row["ms_per_frame"] > 0
        assert all(np.isfinite(row[k]) for k in ("MAE", "AbsRel", "delta1", "TEPE"))
        assert 0 < row["coverage"] <= 1 and row["MAE_valid"] > 0
    assert summary["sequence"]["width"] == W and summary["sequence"]["height"] == H

    exrs = sorted((out / "exr").glob("*.exr"))
    assert [p.name for p in exrs] == [f"frame_{t:05d}.exr" for t in range(N)]
    preds, gts = [], []
    for p in exrs:
        channels, attrs = io.read_exr(p)
        assert {"depth", "amplitude", "valid", "confidence", "gt.depth", "gt.valid",
                "den.f0.I", "den.f2.Q"} <= set(channels)
        assert channels["depth"].shape == (H, W)
        assert len(attrs["frequencies_hz"].split(",")) == 3
        preds.append(channels["depth"])
        gts.append(channels["gt.depth"])
    # the table's row of the default model (giga-tof-st) is the metric of the EXRs' depths
    frame_rows = [metrics.frame_metrics(p, g) for p, g in zip(preds, gts)]
    mae = metrics.average(frame_rows)["MAE"]
    assert abs(mae - rows["giga-tof-st-dvtof"]["MAE"]) < 1e-6
    valid = np.stack([io.read_exr(p)[0]["valid"] > 0.5 for p in exrs])
    confidence = np.stack([io.read_exr(p)[0]["confidence"] for p in exrs])
    pooled = metrics.coverage_metrics(np.stack(preds), valid, np.stack(gts), confidence)
    assert pooled["coverage"] == pytest.approx(rows["giga-tof-st-dvtof"]["coverage"], abs=1e-12)
    assert pooled["MAE_valid"] == pytest.approx(rows["giga-tof-st-dvtof"]["MAE_valid"],
                                                rel=1e-5)

    previews = sorted((out / "previews").glob("*.png"))
    assert len(previews) == N
    with Image.open(previews[0]) as im:
        assert im.size == (4 * W + 3 * 4, H)       # noisy | denoised | gt | error
    assert (out / "xt_slice.png").stat().st_size > 1000
    md = (out / "metrics.md").read_text()
    for name in rows:
        assert f"| {name} |" in md
    assert not [p for p in out.rglob(".*")], "temporary files left"

    # a rerun into its own earlier output works without --overwrite and is deterministic
    r = demo(out, model_dir, "--json")
    assert r.returncode == 0, r.stderr
    again = {row["method"]: row for row in json.loads(r.stdout)["methods"]}
    for name in rows:
        assert again[name]["MAE"] == rows[name]["MAE"]
        assert again[name]["TEPE"] == rows[name]["TEPE"]
    # a shorter rerun leaves none of the longer run's frames behind; others' files stay
    (out / "exr" / "notes.txt").write_text("mine")
    r = demo(out, model_dir, "--frames", 2)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (out / "exr").iterdir()) == [
        "frame_00000.exr", "frame_00001.exr", "notes.txt"]
    assert len(list((out / "previews").iterdir())) == 2


def test_demo_table_and_paths_are_printed(tmp_path, model_dir):
    r = demo(tmp_path / "d", model_dir)
    assert r.returncode == 0, r.stderr
    for text in ("noisy", "glrun-dvtof", "giga-tof-dvtof", "giga-tof-st-dvtof", "MAE", "TEPE",
                 "ms/frame",
                 "coverage", "outliers", "MAE@95",
                 str(tmp_path / "d" / "xt_slice.png"), str(tmp_path / "d" / "metrics.md")):
        assert text in r.stdout


def test_demo_refusals(tmp_path, model_dir):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("mine")
    r = demo(foreign, model_dir)
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "not empty" in r.stderr
    assert sorted(p.name for p in foreign.iterdir()) == ["thesis.tex"]
    (tmp_path / "file").write_text("x")
    r = demo(tmp_path / "file", model_dir)
    assert r.returncode in (1, 2) and "Traceback" not in r.stderr
    empty = tmp_path / "no-models"
    empty.mkdir()
    r = demo(tmp_path / "d2", empty)
    assert r.returncode == 1 and r.stderr.count("\n") == 1
    assert "glrun-dvtof" in r.stderr and "missing" in r.stderr
    assert not (tmp_path / "d2").exists()          # nothing written before the check


def test_missing_shipped_model_is_one_clear_error(tmp_path, monkeypatch):
    monkeypatch.setattr(demo_module, "MODELS_DIR", tmp_path)
    with pytest.raises(ModelFileError, match="needs the model glrun-dvtof"):
        demo_module.demo_models(None)


def test_demo_scene_is_held_out_of_training():
    """The demo's scene seed is a test scene of TEST_SET, never a training scene."""
    from giga_tof_train.synth import dataset
    spec = demo_module.demo_spec(5, 32, 24, None)
    plan = dataset.dataset_plan(frames=5, **demo_module.TEST_SET)
    train = {s.scene_seed for split, _, s in plan if split == "train"}
    test = {s.scene_seed for split, _, s in plan if split == "test"}
    assert spec.scene_seed in test and spec.scene_seed not in train
    # nor a scene of the shipped models' training set (docs/TRAINING.md's recipe)
    shipped_train = dataset.dataset_plan(7, 4, 5, seed=0, test_scenes=1)
    assert spec.scene_seed not in {s.scene_seed for _, _, s in shipped_train}
    assert demo_module.demo_spec(5, 32, 24, 7).scene_seed == spec.scene_seed


def test_demo_checks_each_models_architecture(tmp_path, model_dir):
    swapped = tmp_path / "swapped"
    swapped.mkdir()
    shutil.copy(model_dir / "giga-tof-dvtof.safetensors", swapped / "glrun-dvtof.safetensors")
    for name in ("giga-tof-dvtof", "giga-tof-st-dvtof"):
        shutil.copy(model_dir / f"{name}.safetensors", swapped / f"{name}.safetensors")
    r = demo(tmp_path / "d", swapped)
    assert r.returncode == 1 and r.stderr.count("\n") == 1
    assert "is a giga-tof model, the demo expects glrun" in r.stderr


@pytest.mark.parametrize("existing", ["none", "empty"])
def test_a_failed_or_interrupted_demo_leaves_nothing_the_next_run_refuses(tmp_path, model_dir,
                                                                           monkeypatch, existing):
    """An interrupted demo left OUT/exr and OUT/previews without metrics.json, and the next
    run refused the folder as not a demo's."""
    from giga_tof_train import figures

    out = tmp_path / "parent" / "demo"
    if existing == "empty":
        out.mkdir(parents=True)

    def interrupted(*a, **kw):
        raise KeyboardInterrupt
    monkeypatch.setattr(figures, "xt_slice_figure", interrupted)    # after the frames' EXRs
    with pytest.raises(KeyboardInterrupt):
        demo_module.run_demo(out, N, W, H, model_dir=model_dir)
    if existing == "none":
        assert not (tmp_path / "parent").exists()     # the folders it created, outermost
    else:
        assert out.is_dir() and list(out.iterdir()) == []
    demo_module.check_out(out, overwrite=False)       # the next run takes the folder
