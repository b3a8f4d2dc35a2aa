"""`giga-tof eval` and the library behind it, giga_tof_train.evaluation (the synth commands
are exercised in test_synth.py)."""
import json

import numpy as np
import pytest
from click.testing import CliRunner
from giga_tof_train import evaluation, metrics
from giga_tof_train.evaluation import JSON_KEYS
from giga_tof_train.synth import dataset

from giga_tof_cl.cli import cli
from giga_tof_cl.errors import InputError
from giga_tof_cl.layers import TEMPORAL_ARCHITECTURES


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
        assert 0 < r["coverage"] <= 1 and 0 <= r["outliers"] <= r["coverage"]
        assert r["MAE_valid"] > 0 and r["RMSE_valid"] >= r["MAE_valid"]
        curve = r["sparsification"]
        assert curve["coverage"] == list(metrics.SPARSIFICATION_COVERAGES)
        assert len(curve["MAE"]) == len(curve["coverage"])
        # no value above the method's own coverage, a value at or below it
        for c, mae in zip(curve["coverage"], curve["MAE"]):
            assert (mae is None) == (c > r["coverage"] + 1e-12)
        assert (r["MAE_at_95"] is None) == (r["coverage"] < 0.95)
    bilateral = rows[1]
    assert bilateral["coverage"] < rows[0]["coverage"]     # its edge-aware stage drops pixels
    for text in ("noisy", "TEPE_nocc", "coverage", "outliers", "MAE@95", "MAE_valid", "RMSE_valid"):
        assert text in res.output


def test_eval_prints_one_line_per_method_with_no_value_as_a_dash(data):
    res = run(data / "test", "-m", "noisy", "-m", "bilateral")
    assert res.exit_code == 0, res.output
    lines = res.output.strip().splitlines()
    assert lines[0].split() == ["method", "frames", "MAE", "RMSE", "AbsRel", "delta1", "TEPE",
                                "TEPE_nocc", "TEPE_valid", "coverage", "outliers", "MAE@95",
                                "TEPE@97", "TEPE@96", "MAE_valid", "RMSE_valid", "ms/frame",
                                "model"]
    assert [ln.split()[0] for ln in lines[1:]] == ["noisy", "bilateral"]
    assert all(len(ln.split()) == 18 for ln in lines[1:])
    assert lines[2].split()[-1] == "-"                    # a baseline runs no model


def test_eval_figures_are_pngs(data, tmp_path):
    res = run(data / "test-edge" / "scene01_path00", "--figures", tmp_path / "fig")
    assert res.exit_code == 0, res.output
    pngs = sorted(p.name for p in (tmp_path / "fig").glob("*.png"))
    assert len(pngs) == 3 and any("xt_row" in p for p in pngs) and "sparsification.png" in pngs
    assert all((tmp_path / "fig" / p).read_bytes()[:4] == b"\x89PNG" for p in pngs)


def test_eval_refuses_a_dataset_root_and_a_model_for_baselines(data):
    res = run(data)
    assert isinstance(res.exception, InputError) and "split" in str(res.exception)
    res = run(data / "test", "-m", "noisy", "--model", "x")
    assert isinstance(res.exception, InputError)
    res = run(data / "test", "--max-frames", "1")
    assert res.exit_code == 2 and "--max-frames" in res.output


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
    assert out["opencl"]["coverage"] == pytest.approx(out["torch"]["coverage"], abs=1e-3)


# ---------------------------------------------------------------- the library

def test_evaluate_on_a_tiny_sequence_matches_the_metrics_of_its_outputs(data):
    """evaluate() = the release metrics per frame averaged + the equal-coverage metrics
    pooled over the sequence, of what each method returned; reset before the sequence."""
    seen, resets = [], []

    def predict(frame):
        out = {"depth": frame.channels["gt.depth"] + 0.05, "valid": frame.channels["gt.valid"] > 0,
               "confidence": None}
        out["valid"][0, :] = False                      # drops the top row
        seen.append(out)
        return out

    mine = evaluation.Method("offset", predict, reset=lambda: resets.append(1))
    result = evaluation.evaluate(data / "test" / "scene01_path00", [mine, "noisy"],
                                 keep_first=True)
    assert [r["method"] for r in result.rows] == ["offset", "noisy"] and resets == [1]
    row = result.rows[0]
    assert tuple(row) == JSON_KEYS and row["frames"] == 3 and row["model"] is None
    frames, _ = dataset.load_sequence(data / "test" / "scene01_path00")
    gts = [f.channels["gt.depth"] for f in frames]
    delivered = [metrics.delivered_depth(o["depth"], o["valid"]) for o in seen]
    flows = [np.stack([f.channels["gt.flow.u"], f.channels["gt.flow.v"]]) for f in frames]
    expected = metrics.sequence_metrics(delivered, gts, flows)
    for k in evaluation.RELEASE_METRICS:
        assert row[k] == pytest.approx(expected[k], rel=1e-9)
    pooled = metrics.coverage_metrics(np.stack([o["depth"] for o in seen]),
                                      np.stack([o["valid"] for o in seen]), np.stack(gts))
    for k in metrics.COVERAGE_METRICS:
        assert row[k] == pytest.approx(pooled[k], rel=1e-9)
    assert row["MAE_valid"] == pytest.approx(0.05, abs=1e-4) and row["outliers"] == 0
    # no confidence: every covered pixel ties, so at a coverage it reaches all of them stay
    # and TEPE at that coverage is the release TEPE
    for c, key in zip(metrics.TEPE_COVERAGES, metrics.TEPE_COVERAGE_METRICS):
        assert (row[key] is None) == (row["coverage"] < c)
        if row[key] is not None:
            assert row[key] == pytest.approx(expected["TEPE"], rel=1e-9)
    gt_valid = np.stack([metrics.gt_valid(g) for g in gts])
    assert row["coverage"] == pytest.approx(1 - gt_valid[:, 0, :].sum() / gt_valid.sum())
    assert result.first.name == "scene01_path00" and result.first.gt.shape == (3, 36, 44)
    np.testing.assert_array_equal(result.first.depth["offset"], np.stack(delivered))


def test_evaluate_takes_sequences_in_memory_and_reports_every_frame(data):
    frames, _ = dataset.load_sequence(data / "test" / "scene01_path01")
    calls = []
    result = evaluation.evaluate(
        [evaluation.Sequence("in-memory", iter(frames))], ["noisy", "bilateral"],
        on_frame=lambda s, t, frame, outputs: calls.append((s, t, sorted(outputs))))
    assert calls == [(0, t, ["bilateral", "noisy"]) for t in range(3)]
    assert result.first is None and all(r["frames"] == 3 for r in result.rows)


def test_evaluate_refusals(data):
    with pytest.raises(InputError, match="dataset root"):
        evaluation.evaluate(data, ["noisy"])
    with pytest.raises(InputError, match="at least 2"):
        evaluation.evaluate(data / "test", ["noisy"], max_frames=1)
    with pytest.raises(InputError, match="unknown method"):
        evaluation.evaluate(data / "test", ["median"])
    with pytest.raises(InputError, match="must differ"):
        evaluation.evaluate(data / "test", ["noisy", evaluation.baseline_method("noisy")])
    with pytest.raises(InputError, match="exactly one model method"):
        evaluation.open_methods(["noisy", "glrun", "giga-tof"], model="x.safetensors")
    frame = dataset.load_sequence(data / "test" / "scene01_path00", [0])[0][0]
    frame.channels.pop("gt.depth")
    with pytest.raises(InputError, match="no ground truth"):
        evaluation.evaluate([evaluation.Sequence("bare", [frame])], ["noisy"])


def test_engine_options_reach_the_engine(monkeypatch):
    """eval and demo hand their Engine options to the constructor as one dict."""
    import giga_tof_cl.engine

    got = {}

    class FakeEngine:
        architecture = "giga-tof"

        def __init__(self, model, device, **options):
            got.update(model=model, device=device, options=options)

        def denoise(self, frame):
            raise AssertionError("not called")

        reset = close = lambda self: None

    monkeypatch.setattr(giga_tof_cl.engine, "Engine", FakeEngine)
    method = evaluation.open_method("giga-tof", "m.safetensors", "cpu",
                                    engine_options={"min_confidence": 0.5})
    assert got == {"model": "m.safetensors", "device": "cpu", "options": {"min_confidence": 0.5}}
    assert method.model == "m.safetensors" and method.name == "giga-tof"


def test_eval_passes_unwrap_and_min_confidence_to_the_engine(data, tmp_path, models):
    coverage = {}
    for unwrap, threshold in (("pixel", "0"), ("kde", "0"), ("kde", "1")):
        path = tmp_path / f"{unwrap}-{threshold}.json"
        res = run(data / "test" / "scene01_path00", "-m", "glrun", "--model", models["glrun"].path,
                  "--unwrap", unwrap, "--min-confidence", threshold, "--json", path)
        assert res.exit_code == 0, res.output
        coverage[unwrap, threshold] = json.loads(path.read_text())[0]["coverage"]
    assert coverage["kde", "1"] < coverage["kde", "0"]     # a stricter threshold keeps fewer
    assert coverage["pixel", "0"] > 0
    res = run(data / "test", "--min-confidence", "2")
    assert res.exit_code == 2 and "--min-confidence" in res.output


# ---------------------------------------------------------------- the reference frame

@pytest.mark.parametrize("arch", evaluation.GIGA_METHODS)
def test_reference_self_is_a_stream_restarted_before_every_frame(data, models, rt, arch):
    """reference "self" = an Engine reset before every frame; "previous" streams, so from
    frame 1 on its output differs. For giga-tof and giga-tof-paper the difference is the
    reference's: streaming a repeated frame gives exactly the restarted output. giga-tof-st's
    stream also carries the previous output (docs/MODEL.md §8), so there it does not."""
    from giga_tof_cl.engine import Engine

    frames, _ = dataset.load_sequence(data / "test" / "scene01_path00")
    path = models[arch].path
    outputs, rows = {}, {}
    for reference in evaluation.REFERENCES:
        method = evaluation.open_method(arch, path, rt, reference=reference)
        outputs[reference] = seen = []
        try:
            rows[reference] = evaluation.evaluate(
                [evaluation.Sequence("s", iter(frames))], [method],
                on_frame=lambda s, t, frame, out, seen=seen: seen.append(out[arch])).rows[0]
        finally:
            method.close()
    with Engine(path, rt) as engine:
        restarted = []
        for frame in frames:
            engine.reset()
            restarted.append(engine.denoise(frame))
        engine.reset()
        repeated = [engine.denoise(frames[1]) for _ in range(2)]
    if arch in TEMPORAL_ARCHITECTURES:
        assert not np.array_equal(repeated[1]["iq"], restarted[1]["iq"])
    else:
        np.testing.assert_array_equal(repeated[1]["iq"], restarted[1]["iq"])
    assert [r["reference"] for r in rows.values()] == list(evaluation.REFERENCES)
    for ours, expected in zip(outputs["self"], restarted):
        for key in ("iq", "depth", "valid", "confidence"):
            np.testing.assert_array_equal(ours[key], expected[key])
    np.testing.assert_array_equal(outputs["previous"][0]["iq"], outputs["self"][0]["iq"])
    for t in range(1, len(frames)):
        assert not np.array_equal(outputs["previous"][t]["iq"], outputs["self"][t]["iq"])
    assert rows["previous"]["MAE"] != rows["self"]["MAE"]


def test_eval_reference_reaches_the_giga_methods_only(data, tmp_path, models):
    rows = {}
    for reference in evaluation.REFERENCES:
        path = tmp_path / f"{reference}.json"
        res = run(data / "test" / "scene01_path00", "-m", "noisy", "-m", "giga-tof",
                  "--model", models["giga-tof"].path, "--reference", reference, "--json", path)
        assert res.exit_code == 0, res.output
        rows[reference] = {r["method"]: r for r in json.loads(path.read_text())}
    assert rows["self"]["giga-tof"]["reference"] == "self"
    assert rows["previous"]["giga-tof"]["reference"] == "previous"
    assert rows["self"]["noisy"]["reference"] is None
    assert rows["self"]["noisy"]["MAE"] == rows["previous"]["noisy"]["MAE"]
    assert rows["self"]["giga-tof"]["TEPE"] != rows["previous"]["giga-tof"]["TEPE"]
    method = evaluation.open_method("glrun", models["glrun"].path, reference="self")
    try:
        assert method.reference is None                   # glrun has no stream to restart
    finally:
        method.close()
    res = run(data / "test", "--reference", "next")
    assert res.exit_code == 2 and "--reference" in res.output
    with pytest.raises(InputError, match="unknown reference"):
        evaluation.open_method("noisy", reference="next")


def test_tepe_by_flow_splits_the_scored_pixels_into_thirds_by_motion(data):
    row = evaluation.evaluate(data / "test" / "scene01_path00", ["noisy"]).rows[0]
    by_flow = row["TEPE_by_flow"]
    assert len(by_flow["flow_px"]) == 2 and by_flow["flow_px"][0] < by_flow["flow_px"][1]
    assert len(by_flow["TEPE"]) == 3 and all(v > 0 for v in by_flow["TEPE"])
