"""giga_tof_train.results: the report runs in-process on a checkout named by --root (or the
current folder), caches every evaluation and reuses it, and drops cache files of old code."""
import json

import pytest
from click.testing import CliRunner
from giga_tof_train import results
from giga_tof_train.synth import dataset

from giga_tof_cl.errors import InputError


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("results-data")
    dataset.write_dataset(root / "d", 2, 1, 2, width=32, height=24)
    return root / "d"


@pytest.fixture
def checkout(tmp_path):
    """A checkout without shipped models: the report has the two baseline rows."""
    root = tmp_path / "checkout"
    for folder in ("giga_tof_cl/models", "training", "training-logs/some-run"):
        (root / folder).mkdir(parents=True)
    (root / "pyproject.toml").write_text("[project]\nname = 'x'\n")
    record = {"type": "start", "config": {"arch": "glrun", "loss": "l1", "epochs": 1, "crop": 64,
                                          "batch": 8}, "command": "giga-tof train ..."}
    val = {"type": "val", "epoch": 0, "val_l1": 0.02}
    train = {"type": "train", "global_step": 60, "elapsed_s": 36.0}
    (root / "training-logs/some-run/log.jsonl").write_text(
        "\n".join(json.dumps(r) for r in (record, train, val)) + "\n")
    return root


def report(checkout, data, *extra):
    return CliRunner().invoke(results.cli, ["--root", str(checkout), "report", "--test",
                                            str(data / "test"), "--edge", str(data / "test-edge"),
                                            *extra])


def test_report_evaluates_once_then_reads_the_cache(checkout, data):
    first = report(checkout, data)
    assert first.exit_code == 0, first.output
    text = (checkout / "docs" / "RESULTS.md").read_text()
    command = (f"python -m giga_tof_train.results report --test {data / 'test'} "
               f"--edge {data / 'test-edge'}")
    assert f"    {command}\n" in text                 # the one-line command at the top
    assert "generator version 3" in text and "| noisy |" in text and "| bilateral |" in text
    assert "MAE@95" in text and "coverage" in text and "some-run" in text
    assert "| TEPE@97 (m) | TEPE@96 (m) |" in text
    assert "issue" not in text.lower()
    cached = sorted((checkout / "training-logs" / "eval").glob("*.json"))
    assert len(cached) == 4                           # 2 methods x 2 test sets
    entry = json.loads(cached[0].read_text())
    assert not entry["key"]["data"].startswith(str(checkout))
    assert {"coverage", "MAE_at_95", "sparsification"} <= set(entry["result"])
    assert "eval noisy on" in first.stderr
    again = report(checkout, data)
    assert again.exit_code == 0 and "eval " not in again.stderr
    assert (checkout / "docs" / "RESULTS.md").read_text() == text
    assert sorted((checkout / "training-logs" / "eval").glob("*.json")) == cached


def test_cache_files_of_old_code_are_removed(checkout, data):
    stale = checkout / "training-logs" / "eval" / "noisy-0000000000000000.json"
    stale.parent.mkdir(parents=True)
    stale.write_text(json.dumps({"key": {"method": "noisy", "code_sha256": "old"}, "result": {}}))
    res = report(checkout, data)
    assert res.exit_code == 0, res.output
    assert not stale.exists()


def test_report_prunes_the_evaluations_it_did_not_use_when_asked(checkout, data):
    """A cache file of the current code that no row asks for (e.g. an earlier model's) stays
    through a plain report and goes with --prune-unused; the report's own stay."""
    assert report(checkout, data).exit_code == 0
    cache = checkout / "training-logs" / "eval"
    used = sorted(cache.glob("*.json"))
    entry = json.loads(used[0].read_text())
    entry["key"]["weights_sha256"] = "an earlier model"
    unused = cache / "noisy-ffffffffffffffff.json"
    unused.write_text(json.dumps(entry))
    assert report(checkout, data).exit_code == 0
    assert unused.is_file()
    res = report(checkout, data, "--prune-unused")
    assert res.exit_code == 0, res.output
    assert not unused.exists()
    assert sorted(cache.glob("*.json")) == used
    assert "eval " not in res.stderr                    # the used ones were read, not redone
    assert "noisy-ffffffffffffffff.json (not used by this report)" in res.stderr


def test_weights_hash_reads_a_model_file_once_until_it_is_replaced(tmp_path, models,
                                                                   monkeypatch):
    from giga_tof_cl.modelfile import load_model, save_model

    path = tmp_path / "m.safetensors"
    path.write_bytes(models["glrun"].path.read_bytes())
    reads = []
    monkeypatch.setattr(results, "load_model", lambda p: reads.append(p) or load_model(p))
    first = results.weights_hash(path)
    assert results.weights_hash(tmp_path / "." / "m.safetensors") == first
    assert len(reads) == 1
    tensors, meta = load_model(path)
    tensors["e0.0.bias"] = tensors["e0.0.bias"] + 1
    save_model(path, tensors, meta)          # same size: a new file all the same
    assert results.weights_hash(path) != first
    assert len(reads) == 2


def test_the_checkout_comes_from_root_or_the_current_folder(tmp_path, checkout, monkeypatch):
    assert results.find_project(checkout).root == checkout.resolve()
    monkeypatch.chdir(checkout)
    assert results.find_project().logs == checkout.resolve() / "training-logs"
    with pytest.raises(InputError, match="not a giga-tof-cl checkout"):
        results.find_project(tmp_path)


def test_report_gives_every_giga_model_streamed_and_restarted(checkout, data, models):
    """A GIGA model in the checkout is evaluated twice (reference previous and self, cached
    apart), and the report's reference section shows both, the TEPE ratio and TEPE by
    motion; bench rows of other weights are left out."""
    import shutil

    shutil.copyfile(models["giga-tof"].path,
                    checkout / "giga_tof_cl" / "models" / "giga-tof-dvtof.safetensors")
    stale = {"rows": [{"model": "giga-tof-dvtof", "weights_sha256": "other"}]}
    (checkout / "bench" / "results").mkdir(parents=True)
    (checkout / results.STREAM_BENCH).write_text(json.dumps(stale))
    res = report(checkout, data)
    assert res.exit_code == 0, res.output
    entries = [json.loads(f.read_text())
               for f in (checkout / "training-logs" / "eval").glob("giga-tof-*.json")]
    assert sorted(e["key"]["reference"] for e in entries) == ["previous", "previous", "self",
                                                              "self"]
    tepe = {e["key"]["reference"]: e["result"]["TEPE"] for e in entries
            if e["key"]["data"].endswith("test")}
    normal = {e["key"]["reference"]: e["result"] for e in entries
              if e["key"]["data"].endswith("test")}
    text = (checkout / "docs" / "RESULTS.md").read_text()
    section = text[text.index("## What the reference frame contributes"):
                   text.index("## Training runs")]
    table = [ln for ln in section.splitlines() if ln.startswith("| giga-tof-dvtof |")]
    assert len(table) == 2 + 2 * 2              # 2 test sets; then previous and self by motion
    assert f"**{tepe['previous'] / tepe['self']:.3f}**" in table[0]
    # TEPE at the highest coverage both rows reach (random weights may reach none: '-')
    equal = results.tepe_at_equal_coverage(normal["previous"], normal["self"])
    cell = "-" if equal is None else f"{equal[1] / equal[2]:.3f} ({100 * equal[0]:.0f} %)"
    assert table[0].split(" | ")[6] == cell
    assert "### TEPE by motion" in section and "| giga-tof-dvtof | self | normal |" in section
    assert "has no row of the current weights" in section
    bench = {"model": "giga-tof-dvtof", "data": "d/test/scene01_path00", "lag": 10,
             "device": "cpu ", "weights_sha256": results.weights_hash(models["giga-tof"].path),
             "change_denoising": 0.02, "change_previous_vs_self": 0.0001,
             "change_previous_vs_self_over_denoising": 0.005, "change_lag_vs_self": 0.0003,
             "change_lag_vs_self_over_denoising": 0.015, "ms_streaming": 100.0,
             "ms_restarted": 101.0, "restarted_over_streaming": 1.01, "streaming_over_glrun": 1.1}
    (checkout / results.STREAM_BENCH).write_text(json.dumps({"rows": [bench]}))
    again = report(checkout, data)
    assert again.exit_code == 0 and "eval " not in again.stderr
    text = (checkout / "docs" / "RESULTS.md").read_text()
    assert ("| giga-tof-dvtof | scene01_path00 | 0.02000 | 0.000100 | 0.0050 | 0.000300 (lag 10) "
            "| 0.0150 | 100 | 101 | 1.01 | 1.10 | cpu |") in text


def test_report_switches_giga_tof_st_temporal_term_part_by_part(checkout, data, models):
    """A shipped giga-tof-st gets the streamed and restarted rows of every GIGA model and a
    section of its temporal term's switches (torch reference, normal test set), each
    against the whole model at equal coverage."""
    import shutil

    shutil.copyfile(models["giga-tof-st"].path,
                    checkout / "giga_tof_cl" / "models" / f"{results.TEMPORAL_MODEL}.safetensors")
    res = report(checkout, data, "--backend", "torch")
    assert res.exit_code == 0, res.output
    keys = [json.loads(f.read_text())["key"]
            for f in (checkout / "training-logs" / "eval").glob("giga-tof-st-*.json")]
    whole = [k for k in keys if "max_frames" not in k]
    assert len(whole) == 2 * 2                     # previous, self x 2 test sets
    section = [k for k in keys if k.get("max_frames") == results.TEMPORAL_FRAMES]
    assert len(section) == 2 + len(results.TEMPORAL_ABLATION_ROWS)
    assert all(k["data"].endswith("test") for k in section)
    text = (checkout / "docs" / "RESULTS.md").read_text()
    section = text[text.index("## giga-tof-st: its temporal term"):text.index("## Training runs")]
    for label, _ in results.TEMPORAL_ABLATION_ROWS:
        assert f"| {label} | " in section
        assert "giga-tof-st-dvtof has MAE" in section and f"for {label} (" in section
    assert "| giga-tof-st-dvtof (reference self) | " in section


def test_table2_rows_come_from_the_checkpoints_in_training_logs(checkout, data, models,
                                                                monkeypatch):
    """Every Table 2 run with a best checkpoint in training-logs/ becomes a row (torch
    reference, normal test set, cached), all at one coverage; its summary.json gets the test
    metrics; a run without a checkpoint has no row."""
    from giga_tof_cl.modelfile import load_model, save_model

    tensors, meta = load_model(models["giga-tof-paper"].path)
    present = {"table2-full": None, "table2-no-glr": ["no-glr"]}
    # the working tree changes while the rows are evaluated: the summaries still get them
    real, calls = results.code_hash, []
    monkeypatch.setattr(results, "code_hash", lambda: calls.append(1) or f"{real()}-{len(calls)}")
    for run, ablation in present.items():
        save_model(checkout / "training-logs" / run / "best.safetensors", tensors,
                   {**meta, "ablation": ablation})
    res = CliRunner().invoke(results.cli, ["--root", str(checkout), "table2",
                                           "--test", str(data / "test")])
    assert res.exit_code == 0, res.output
    entries = [json.loads(f.read_text())
               for f in (checkout / "training-logs" / "eval").glob("giga-tof-paper-*.json")]
    assert len(entries) == 2 and {e["key"]["backend"] for e in entries} == {"torch"}
    assert all(e["key"]["data"].endswith("test") for e in entries)
    by_run = {e["result"]["model"].split("/")[1]: e["result"] for e in entries}
    rows = [ln for ln in res.output.splitlines() if ln.startswith("| ")][1:]
    assert [ln.split(" | ")[3] for ln in rows] == ["table2-no-glr", "table2-full"]
    assert "| - | - | - | table2-no-glr |" in rows[0] and "0.0409 | 0.0793 |" in rows[0]
    c = results.common_coverage(list(by_run.values()))
    header = next(ln for ln in res.output.splitlines() if ln.startswith("| GLR"))
    assert f"| MAE @{100 * c:.0f} % (m) |" in header
    for line, run in zip(rows, ("table2-no-glr", "table2-full")):
        cells = line.split(" | ")
        assert cells[4] == f"{results.mae_at(by_run[run], c):.5f}"
        assert cells[6] == f"{by_run[run]['TEPE']:.5f}"
    assert "table2-no-attention" not in res.output
    assert rows[0].split(" | ")[4:7] != rows[1].split(" | ")[4:7]   # the switch matters
    summary = json.loads((checkout / "training-logs" / "table2-no-glr" / "summary.json")
                         .read_text())
    assert set(summary["test_metrics"]) == {results.find_project(checkout).relative(
        data / "test")}
    monkeypatch.setattr(results, "code_hash", real)
    again = report(checkout, data, "--backend", "torch")
    assert again.exit_code == 0, again.output
    text = (checkout / "docs" / "RESULTS.md").read_text()
    section = text[text.index("## Table 2"):text.index("## Release form")]
    assert rows[0] in section and rows[1] in section and "not the paper's" in section


def test_training_curves_figure_draws_a_real_run_log(tmp_path):
    """The figure reads what the trainer writes: a 2-epoch run's log.jsonl."""
    from giga_tof_train import figures
    from giga_tof_train.trainer import Trainer, read_log
    from test_trainer import tiny_config, tiny_sequences

    run = tmp_path / "run"
    Trainer(tiny_config(), tiny_sequences(), run).fit(progress=False)
    records = read_log(run / "log.jsonl")
    out = tmp_path / "curves.png"
    figures.training_curves_figure({"tiny": records, "no start record": records[1:]}, out)
    from PIL import Image

    with Image.open(out) as image:
        assert image.size[0] > 500 and image.size[1] > 200


def test_tepe_at_equal_coverage_takes_the_highest_coverage_both_reach():
    a = {"TEPE_at_97": None, "TEPE_at_96": 0.2}
    b = {"TEPE_at_97": 0.1, "TEPE_at_96": 0.4}
    assert results.tepe_at_equal_coverage(a, b) == (0.96, 0.2, 0.4)
    assert results.tepe_at_equal_coverage(b, b) == (0.97, 0.1, 0.1)
    assert results.tepe_at_equal_coverage(a, {"TEPE_at_97": 0.1, "TEPE_at_96": None}) is None


def test_runtime_column_names_the_platform_that_ran_it():
    """The runtime column says which OpenCL implementation timed a row (recorded with the
    evaluation), not one assumed for every machine."""
    from giga_tof_train.results import _runtime

    row = {"ms_per_frame": 43.2}
    assert _runtime({**row, "device": "Intel(R) OpenCL | AMD EPYC"}, "opencl") == \
        "43 ms (Intel CPU runtime)"
    assert _runtime({**row, "device": "Portable Computing Language | pthread-AMD EPYC"},
                    "opencl") == "43 ms (PoCL)"
    assert _runtime({**row, "device": "NVIDIA CUDA | NVIDIA H100"}, "opencl") == \
        "43 ms (NVIDIA H100)"
    assert _runtime(row, "opencl") == "43 ms (OpenCL)"        # recorded before the field
    assert _runtime(row, None) == "43 ms (numpy)" and _runtime(row, "torch") == "43 ms (torch CPU)"
