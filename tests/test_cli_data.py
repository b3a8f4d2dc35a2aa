"""`giga-tof eval` (the synth commands are exercised in test_synth.py)."""
import json

import pytest
from click.testing import CliRunner
from giga_tof_train.synth import dataset

from giga_tof_cl.cli import cli
from giga_tof_train.cli.data import JSON_KEYS
from giga_tof_cl.errors import InputError


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    dataset.write_dataset(root / "d", 2, 2, 3, width=44, height=36)
    return root / "d"


def run(*args):
    return CliRunner().invoke(cli, ["-q", "eval", *map(str, args)])


def test_eval_writes_rows_with_exactly_the_documented_keys(data, tmp_path):
    res = run(data / "test", "-m", "noisy", "-m", "bilateral", "--json", tmp_path / "t.json")
    assert res.exit_code == 0, res.output
    rows = json.loads((tmp_path / "t.json").read_text())
    assert [r["method"] for r in rows] == ["noisy", "bilateral"]
    for r in rows:
        assert tuple(r) == JSON_KEYS
        assert r["frames"] == 2 * 3 and r["model"] is None and 0 < r["MAE"] < 1
        assert 0 < r["delta1"] <= 1 and r["TEPE"] > 0
    assert "noisy" in res.output and "TEPE_nocc" in res.output


def test_eval_figures_are_pngs(data, tmp_path):
    res = run(data / "test-edge" / "scene01_path00", "--figures", tmp_path / "fig")
    assert res.exit_code == 0, res.output
    pngs = sorted(p.name for p in (tmp_path / "fig").glob("*.png"))
    assert len(pngs) == 2 and any("xt_row" in p for p in pngs)
    assert all((tmp_path / "fig" / p).read_bytes()[:4] == b"\x89PNG" for p in pngs)


def test_eval_refuses_a_dataset_root_and_a_model_for_baselines(data):
    res = run(data)
    assert isinstance(res.exception, InputError) and "split" in str(res.exception)
    res = run(data / "test", "-m", "noisy", "--model", "x")
    assert isinstance(res.exception, InputError)


def test_eval_runs_a_model_through_the_engine(data, tmp_path, rt):
    torch = pytest.importorskip("torch")
    from giga_tof_train.models import build_model, model_metadata, to_tensors

    from giga_tof_cl.modelfile import save_model

    torch.manual_seed(0)
    model = build_model("glrun")
    save_model(tmp_path / "m.safetensors", to_tensors(model), model_metadata(model))
    out = {}
    for backend in ("opencl", "torch"):
        res = run(data / "test" / "scene01_path00", "-m", "glrun", "--model", tmp_path / "m.safetensors",
                  "--backend", backend, "--json", tmp_path / f"{backend}.json")
        assert res.exit_code == 0, res.output
        out[backend] = json.loads((tmp_path / f"{backend}.json").read_text())[0]
    assert out["opencl"]["model"].endswith("m.safetensors") and out["opencl"]["frames"] == 3
    assert out["opencl"]["MAE"] == pytest.approx(out["torch"]["MAE"], rel=1e-3)
