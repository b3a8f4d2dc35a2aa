"""docs/RESULTS.md and the shipped models, from the training runs (one command each).

    python -m giga_tof_train.results ship runs/giga-tof-dvtof giga-tof-dvtof \
        --test data/dvtof-test/test --edge data/dvtof-test/test-edge
        evaluates a run's best checkpoint (cached) and copies it into
        giga_tof_cl/models/<name>.safetensors with the test metrics in its provenance.

    python -m giga_tof_train.results report --test data/test/test --edge data/test/test-edge \\
        [--backend opencl|torch] [--figures docs/figures] [EXTRA_MODEL ...]
        evaluates every row with `giga-tof eval ... --json` (cached in runs/eval/ per model
        file hash, backend and data set) and writes docs/RESULTS.md: Table 1 (both test sets),
        Table 2 (ablations), release vs paper form, l1 vs release loss, the targets of issue 6
        and a training summary from the runs' logs.

Ablated models exist on the reference side only (the engine ignores ablations), so their
rows are always evaluated with the torch backend; the table says which backend gave a row.
"""
from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import click

from giga_tof_cl.errors import InputError
from giga_tof_cl.modelfile import MODELS_DIR, load_model, save_model

REPO = Path(__file__).resolve().parent.parent
RUNS = REPO / "runs"
EVAL_CACHE = RUNS / "eval"
METRICS = ("MAE", "AbsRel", "delta1", "TEPE")
# The shipped models and the run folders they come from (docs/TRAINING.md).
SHIPPED = {"glrun-dvtof": "runs/glrun-dvtof", "giga-tof-dvtof": "runs/giga-tof-dvtof",
           "giga-tof-paper-dvtof": "runs/giga-tof-paper-dvtof"}
# Extra runs that the comparisons use (label -> run folder); missing runs are left out.
ABLATION_RUNS = [
    ("single frame (no fusion)", "runs/paper-no-fusion"),
    ("graph fusion w/o attention", "runs/paper-no-attention"),
    ("feature fusion", "runs/paper-feature-fusion"),
]
LOSS_RUNS = {"l1": "runs/giga-tof-l1", "release": "runs/giga-tof-dvtof"}


@dataclass
class Row:
    label: str
    method: str                 # noisy | bilateral | glrun | giga-tof | giga-tof-paper
    model: str | None = None    # model file path or shipped name
    backend: str | None = None  # opencl | torch (None for the baselines)


def weights_hash(path) -> str:
    """sha256 of a model file's tensors and architecture/ablation (not its provenance), so
    shipping a run's best model with its metrics added keeps its cached evaluations."""
    tensors, meta = load_model(path)
    h = hashlib.sha256(json.dumps([meta["architecture"], meta.get("ablation"),
                                   meta["input"], meta["constants"]], sort_keys=True).encode())
    for name in sorted(tensors):
        h.update(name.encode())
        h.update(tensors[name].tobytes())
    return h.hexdigest()


def model_row(label, model, backend) -> Row:
    from giga_tof_cl.modelfile import resolve_model

    _, meta = load_model(model)
    if meta.get("ablation"):
        backend = "torch"       # ablations are reference-side only
    return Row(label, meta["architecture"], str(resolve_model(model)), backend)


def cache_path(key) -> Path:
    """One cached evaluation per (method, data set, backend, weights), whatever its label."""
    slug = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    return EVAL_CACHE / f"{key['method']}-{slug}.json"


def evaluate(row: Row, data, refresh=False) -> dict:
    """One `giga-tof eval` of a row on a data set -> its JSON object (cached)."""
    data = Path(data)
    key = {"method": row.method, "data": str(data.resolve()), "backend": row.backend,
           "weights_sha256": weights_hash(row.model) if row.model else None}
    cache = cache_path(key)
    if cache.is_file() and not refresh:
        return json.loads(cache.read_text())["result"]
    cache.parent.mkdir(parents=True, exist_ok=True)
    out_json = cache.with_suffix(".eval.json")
    cmd = [sys.executable, "-m", "giga_tof_cl", "eval", str(data), "--method", row.method,
           "--json", str(out_json)]
    if row.model:
        cmd += ["--model", row.model]
    if row.backend == "torch":
        cmd += ["--backend", "torch"]
    click.echo(f"eval {row.label} on {data.name} ({row.backend or 'numpy'}) ...", err=True)
    # One torch thread: on this shared 2-core machine two threads ran ~10x slower (TRAINING.md).
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if proc.returncode != 0:
        raise InputError(f"giga-tof eval failed for {row.label} on {data}: "
                         f"{(proc.stderr or proc.stdout).strip().splitlines()[-1:]}")
    results = json.loads(out_json.read_text())
    out_json.unlink()
    result = results[0] if isinstance(results, list) else results
    cache.write_text(json.dumps({"key": key, "command": " ".join(cmd[2:]), "result": result},
                                indent=1))
    return result


def write_figures(folder, data, backend):
    """Error maps and the x-t slice (paper Fig. 6) of every Table 1 method, one figure each
    (eval's figures of the first sequence; the model methods use the shipped models)."""
    cmd = [sys.executable, "-m", "giga_tof_cl", "eval", str(data), "--backend", backend,
           "--figures", str(folder), "--max-frames", "20"]
    for m in ("noisy", "bilateral", "glrun", "giga-tof", "giga-tof-paper"):
        cmd += ["--method", m]
    click.echo(f"figures of {Path(data).name} -> {folder} ...", err=True)
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise InputError(f"giga-tof eval --figures failed: {proc.stderr.strip()[-300:]}")


# ----------------------------------------------------------------------------- runs
def run_summary(run_dir) -> dict | None:
    """Epochs, steps, time and best validation of a run folder (from its log.jsonl)."""
    log = Path(run_dir) / "log.jsonl"
    if not log.is_file():
        return None
    records = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    start = next((r for r in records if r["type"] == "start"), {})
    vals = [r for r in records if r["type"] == "val"]
    trains = [r for r in records if r["type"] == "train"]
    cfg = start.get("config", {})
    best = min(vals, key=lambda r: r["val_l1"]) if vals else None
    return {"arch": cfg.get("arch"), "loss": cfg.get("loss"), "ablation": cfg.get("ablation"),
            "epochs_done": len(vals), "epochs": cfg.get("epochs"),
            "steps": trains[-1]["global_step"] if trains else 0,
            "crop": cfg.get("crop"), "batch": cfg.get("batch"),
            "hours": (trains[-1]["elapsed_s"] / 3600) if trains else 0.0,
            "best_val_l1": best["val_l1"] if best else None,
            "best_epoch": best["epoch"] + 1 if best else None,
            "first_val_l1": vals[0]["val_l1"] if vals else None,
            "command": start.get("command")}


def cached_metrics(model_path) -> dict:
    """{data set name: metrics} of every cached evaluation of these weights."""
    wanted, metrics = weights_hash(model_path), {}
    for f in sorted(EVAL_CACHE.glob("*.json")):
        entry = json.loads(f.read_text())
        if entry["key"].get("weights_sha256") == wanted:
            metrics[os.path.relpath(entry["key"]["data"], REPO)] = {
                k: entry["result"].get(k) for k in ("frames", "MAE", "RMSE", "AbsRel", "delta1",
                                                    "TEPE")}
    return metrics


def write_run_summary(run_dir, metrics, shipped_as=None):
    """runs/<name>/summary.json: the run's final record beside its log (both committed;
    checkpoints are not)."""
    best = Path(run_dir) / "best.safetensors"
    summary = {"shipped_as": shipped_as, "training": run_summary(run_dir),
               "validation": load_model(best)[1]["provenance"].get("validation"),
               "test_metrics": metrics}
    (Path(run_dir) / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")


def ship(run_dir, name, metrics: dict | None = None) -> Path:
    """Copy a run's best model into the package as <name>, metrics added to its provenance."""
    src = Path(run_dir) / "best.safetensors"
    if not src.is_file():
        raise InputError(f"{src}: no best checkpoint (has the run finished an epoch?)")
    tensors, meta = load_model(src)
    prov = meta["provenance"]
    prov["shipped_as"] = name
    prov["run"] = str(Path(run_dir))
    prov["training_summary"] = run_summary(run_dir)
    # The generator settings of the training data (synth-dataset's dataset.json).
    data_root = Path(prov.get("data", {}).get("path", ""))
    for candidate in (data_root, data_root.parent):
        if (candidate / "dataset.json").is_file():
            info = json.loads((candidate / "dataset.json").read_text())
            prov["data"]["dataset"] = {k: info.get(k) for k in (
                "generator_version", "seed", "scenes", "paths", "frames", "preset", "width",
                "height", "scene_seeds")}
            break
    if metrics:
        prov["metrics"] = metrics
    write_run_summary(run_dir, metrics, shipped_as=name)
    return save_model(MODELS_DIR / f"{name}.safetensors", tensors, meta)


# ----------------------------------------------------------------------------- report
def _fmt(result, key):
    v = result.get(key) if result else None
    if v is None:
        return "-"
    return f"{v:.4f}"


def _runtime(result, backend):
    if not result or result.get("ms_per_frame") is None:
        return "-"
    where = {"opencl": "PoCL", "torch": "torch CPU", None: "numpy"}[backend]
    return f"{result['ms_per_frame']:.0f} ms ({where})"


def _table(rows, res_normal, res_edge) -> list[str]:
    head = ("| method | runtime / frame | MAE (m) | AbsRel | δ1 | TEPE (m) "
            "| MAE (m) | AbsRel | δ1 | TEPE (m) |")
    lines = [head, "|" + "---|" * 10]
    for row in rows:
        a, b = res_normal.get(row.label), res_edge.get(row.label)
        lines.append(f"| {row.label} | {_runtime(a, row.backend)} | "
                     + " | ".join(_fmt(a, k) for k in METRICS) + " | "
                     + " | ".join(_fmt(b, k) for k in METRICS) + " |")
    return lines


def _ratio(a, b):
    return a / b if a is not None and b not in (None, 0) else float("nan")


def write_report(path, rows, ablation_rows, loss_rows, res_n, res_e, test, edge, backend,
                 figures, command) -> str:
    L = ["# Results", "",
         (f"Generated by `{command}` (training/results.py; evaluations cached in runs/eval/ by "
         "hash of the model weights). Do not edit by hand."), "",
         (f"Test sets: `{test}` (normal) and `{edge}` (edge noise): scenes never seen in "
         "training (docs/TRAINING.md). Metrics as DATA.md (the GIGA-ToF release's "
         "definitions), metres, averaged over frames. Runtime per frame: the eval command's "
         "median per frame (method alone, no file reading) on this shared 2-core CPU while "
         "other jobs ran, so indicative only (bench/ has the controlled timings); models "
         f"ran on the `{backend}` backend unless the runtime column says otherwise."), "",
         "## Table 1: denoising accuracy (normal | edge noise)", ""]
    L += _table(rows, res_n, res_e)
    L += ["", "## Targets (issue 6), measured on the normal test set", ""]
    glr = res_n.get("glrun-dvtof")
    giga_labels = [r.label for r in rows if r.label in ("giga-tof-dvtof", "giga-tof-paper-dvtof")
                   and res_n.get(r.label)]
    bil = res_n.get("bilateral")
    if glr and giga_labels:
        best = min(giga_labels, key=lambda k: res_n[k]["MAE"])
        rm = _ratio(res_n[best]["MAE"], glr["MAE"])
        rt = _ratio(res_n[best]["TEPE"], glr["TEPE"])
        L.append(f"- better GIGA model: **{best}**. MAE / glrun-dvtof MAE = {rm:.3f} "
                 f"(target <= 0.6: {'met' if rm <= 0.6 else 'missed'}); TEPE / glrun-dvtof "
                 f"TEPE = {rt:.3f} (target <= 0.9: {'met' if rt <= 0.9 else 'missed'}).")
    if bil and res_n.get("giga-tof-dvtof"):
        f = _ratio(bil["MAE"], res_n["giga-tof-dvtof"]["MAE"])
        L.append(f"- bilateral MAE / giga-tof-dvtof MAE = {f:.2f} (target >= 3: "
                 f"{'met' if f >= 3 else 'missed'}).")
    if bil and res_n.get("noisy"):
        L += ["", "Reading the numbers:", "",
              ("- The metric mask keeps only pixels with a prediction > 0 (DATA.md). The "
              "bilateral baseline's edge-aware stage sets pixels with a large local depth "
              "spread to 0, so its MAE is taken over the pixels it keeps; the networks "
              "predict every pixel."),
              f"- Phase-unwrapping outliers dominate the errors: on the normal test set the "
              f"noisy input has RMSE {res_n['noisy']['RMSE']:.3f} m against MAE "
              f"{res_n['noisy']['MAE']:.3f} m"
              + "".join(f", {k} RMSE {res_n[k]['RMSE']:.3f} m" for k in
                        ("glrun-dvtof", "giga-tof-dvtof") if res_n.get(k)) + "."]
    if ablation_rows:
        L += ["", "## Table 2: ablation (giga-tof-paper, l1 loss)", "",
              ("Every row trained with the same data, schedule (30 x 60 steps) and seed. "
              "Ablation switches as giga_tof_train.models documents them; ablated models run on "
              "the torch reference (the engine has no ablation switches), the others reuse "
              "their Table 1 evaluation."), ""]
        L += _table(ablation_rows, res_n, res_e)
    L += ["", "## Release form vs paper form, l1 vs release loss", "",
          ("giga-tof (MODEL.md §4, the authors' code) against giga-tof-paper (§5, the paper's "
          "equations), and giga-tof trained with eq. (17) (`l1`) against the authors' composite "
          "loss (`release`). Same data, schedule and seed; the equal-loss form comparison is "
          "giga-tof (l1 loss) against giga-tof-paper-dvtof (l1)."), ""]
    compare, seen = [], set()
    for row in [r for r in rows if r.label in ("giga-tof-dvtof", "giga-tof-paper-dvtof")] + loss_rows:
        if weights_hash(row.model) not in seen:
            seen.add(weights_hash(row.model))
            compare.append(row)
    L += _table(compare, res_n, res_e)
    L += ["", "## Training runs", "",
          ("| model | arch | loss | ablation | epochs | steps | crop x batch | hours (steps, shared CPU) "
          "| best val L1 (epoch) |"),
          "|---|---|---|---|---|---|---|---|---|"]
    run_dirs = {**{k: v for k, v in SHIPPED.items()}, **{lbl: d for lbl, d in ABLATION_RUNS},
                **{f"giga-tof ({k} loss)": d for k, d in LOSS_RUNS.items()}}
    for row in rows:   # extra model files that are run checkpoints
        if row.model and Path(row.model).name == "best.safetensors" and row.label not in run_dirs:
            run_dirs[row.label] = os.path.relpath(Path(row.model).resolve().parent, REPO)
    for label, d in run_dirs.items():
        s = run_summary(REPO / d)
        if s is None or label == "giga-tof (release loss)":   # = giga-tof-dvtof
            continue
        L.append(f"| {label} (`{d}`) | {s['arch']} | {s['loss']} | {s['ablation'] or '-'} | "
                 f"{s['epochs_done']}/{s['epochs']} | {s['steps']} | {s['crop']} x {s['batch']} | "
                 f"{s['hours']:.2f} | {s['best_val_l1']:.5f} ({s['best_epoch']}) |")
    if figures:
        L += ["", "## Figures", "",
              ("Depth and error maps (one colormap, shared scale) and an x-t slice along a "
              "fixed row (paper Fig. 6) of noisy, bilateral and the three shipped models, on "
              "the first test sequence:"), ""]
        for p in sorted(Path(figures).glob("*.png")):
            rel = os.path.relpath(p, Path(path).parent)
            L.append(f"![{p.stem}]({rel})")
    text = "\n".join(L) + "\n"
    Path(path).write_text(text)
    return text


@click.group()
def cli():
    """Shipped models and docs/RESULTS.md from the training runs."""


@cli.command("ship")
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False))
@click.argument("name")
@click.option("--test", "test", type=click.Path(exists=True, file_okay=False), default=None,
              help="Evaluate on this test set first (cached) so the metrics go into the file.")
@click.option("--edge", "edge", type=click.Path(exists=True, file_okay=False), default=None)
@click.option("--backend", default="opencl", type=click.Choice(["opencl", "torch"]),
              show_default=True)
def ship_cmd(run_dir, name, test, edge, backend):
    """Copy RUN_DIR/best.safetensors into the package as NAME, with its test metrics."""
    best = Path(run_dir) / "best.safetensors"
    for data in (test, edge):
        if data:
            evaluate(model_row(name, best, backend), data)
    click.echo(ship(run_dir, name, cached_metrics(best) or None))


@cli.command("report")
@click.option("--test", "test", required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--edge", "edge", required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--backend", default="opencl", type=click.Choice(["opencl", "torch"]),
              show_default=True)
@click.option("--out", "out", default=str(REPO / "docs" / "RESULTS.md"), show_default=True)
@click.option("--figures", default=None, help="Write eval figures (normal test set) here.")
@click.option("--refresh", is_flag=True, help="Re-run every evaluation (ignore runs/eval/).")
@click.argument("extra_models", nargs=-1)
def report_cmd(test, edge, backend, out, figures, refresh, extra_models):
    """Evaluate every row and write docs/RESULTS.md. EXTRA_MODELS: more model files as rows."""
    rows = [Row("noisy", "noisy"), Row("bilateral", "bilateral")]
    for name in SHIPPED:
        if (MODELS_DIR / f"{name}.safetensors").is_file():
            rows.append(model_row(name, name, backend))
    for m in extra_models:
        p = Path(m)    # runs/<name>/best.safetensors is labelled by its run folder
        label = p.parent.name if p.stem in ("best", "last") else p.stem
        rows.append(model_row(label, m, backend))
    ablation_rows = []
    for label, d in ABLATION_RUNS:
        if (REPO / d / "best.safetensors").is_file():
            ablation_rows.append(model_row(label, REPO / d / "best.safetensors", "torch"))
    has_single = any(r.label.startswith("single frame") for r in ablation_rows)
    # No single-frame GIGA run: glrun-dvtof (same backbone, release GLR) stands in.
    if ablation_rows and not has_single and (MODELS_DIR / "glrun-dvtof.safetensors").is_file():
        ablation_rows.insert(0, model_row("single frame (glrun-dvtof)", "glrun-dvtof", backend))
    if (MODELS_DIR / "giga-tof-paper-dvtof.safetensors").is_file() and ablation_rows:
        ablation_rows.append(model_row("full GIGA-ToF (paper form)", "giga-tof-paper-dvtof",
                                       backend))
    loss_rows = []
    for loss, d in LOSS_RUNS.items():
        if (REPO / d / "best.safetensors").is_file():
            loss_rows.append(model_row(f"giga-tof ({loss} loss)", REPO / d / "best.safetensors",
                                       backend))
    res_n, res_e = {}, {}
    for row in rows + ablation_rows + loss_rows:
        res_n[row.label] = evaluate(row, test, refresh)
        res_e[row.label] = evaluate(row, edge, refresh)
    if figures and (refresh or not any(Path(figures).glob("*.png"))):
        write_figures(figures, test, backend)
    run_dirs = [REPO / d for _, d in ABLATION_RUNS] + [REPO / d for d in LOSS_RUNS.values()]
    run_dirs += [Path(m).resolve().parent for m in extra_models if Path(m).name == "best.safetensors"]
    for d in run_dirs:
        shipped = any(d == (REPO / s).resolve() for s in SHIPPED.values())
        if (d / "best.safetensors").is_file() and (d / "log.jsonl").is_file() and not shipped:
            write_run_summary(d, cached_metrics(d / "best.safetensors"))
    command = "python -m giga_tof_train.results report " + " ".join(sys.argv[2:])
    text = write_report(out, rows, ablation_rows, loss_rows, res_n, res_e, test, edge, backend,
                        figures, command)
    click.echo(text)


if __name__ == "__main__":
    cli()
