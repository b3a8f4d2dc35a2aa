"""docs/RESULTS.md and the shipped models, from the training logs (one command each). Both
work on the project checkout: the current folder, or the one `--root` names.

    python -m giga_tof_train.results report --test data/dvtof-test/test --edge data/dvtof-test/test-edge --figures docs/figures
        evaluates every row in this process (giga_tof_train.evaluation) and writes
        docs/RESULTS.md: accuracy on both test sets (release and equal-coverage metrics),
        MAE against coverage, the comparisons at equal coverage, the ablations and loss
        comparison where their models exist, what the reference frame contributes (every
        GIGA model streamed and restarted before every frame, TEPE by motion, and the
        rows of bench/results/stream_reference.json of the current weights), and the
        training runs from training-logs/.

    python -m giga_tof_train.results ship runs/giga-tof-dvtof giga-tof-dvtof --test data/dvtof-test/test --edge data/dvtof-test/test-edge
        evaluates a run's best checkpoint and copies it into giga_tof_cl/models/<name>
        .safetensors with the test metrics in its provenance; the run's log.jsonl and a
        summary.json go to training-logs/<run folder name>/ (tracked: the shipped models'
        provenance).

Evaluations are cached in training-logs/eval/ (tracked, so that RESULTS.md can be
regenerated without re-running them), one file per method, backend, engine options, reference
frame, model weights, data set (its manifests) and the code that computes depth and metrics; a cache file
whose code is no longer current can never be used again and `report` removes it; `report
--prune-unused` also removes those none of its rows used (models, data sets or options it
no longer has).

Ablated models exist on the reference side only (the engine has no ablation switches), so
their rows are evaluated with the torch backend; the runtime column says which backend
gave a row.
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import click
from giga_tof_train.metrics import TEPE_COVERAGE_METRICS, TEPE_COVERAGES

from giga_tof_cl.errors import InputError
from giga_tof_cl.modelfile import load_model, save_model

LOGS = "training-logs"      # tracked: log.jsonl + summary.json per training run, eval/ cache
RUNS = "runs"               # ignored: run folders with their checkpoints
# The shipped models and the log folders of the runs they come from (docs/TRAINING.md).
SHIPPED = {"glrun-dvtof": "glrun-dvtof", "giga-tof-dvtof": "giga-tof-dvtof",
           "giga-tof-paper-dvtof": "giga-tof-paper-dvtof",
           "giga-tof-st-dvtof": "giga-tof-st-dvtof-3"}
# runs beside the shipped ones in the training-curves figure: the first two runs of the
# shipped giga-tof-st (each continues the one before) and giga-tof-st's equal-step
# control, its three runs
CURVE_RUNS = ("giga-tof-st-dvtof", "giga-tof-st-dvtof-2", "giga-tof-st-control",
              "giga-tof-st-control-2", "giga-tof-st-control-3")
# giga-tof-st's switches of its temporal term (MODEL.md §8), evaluated on the shipped model
# with the torch reference (the engine has no ablation switches), on the first
# TEMPORAL_FRAMES frames of every sequence of the normal test set (the torch reference
# streams at seconds a frame on a shared CPU).
TEMPORAL_MODEL = "giga-tof-st-dvtof"
TEMPORAL_FRAMES = 10
TEMPORAL_ABLATION_ROWS = [
    ("temporal term off (tau = 0)", "no-temporal"),
    ("previous output unmoved (F = 0)", "no-motion"),
    ("previous input instead of output", "temporal-input"),
]
# The paper's Table 2 rows (GLR, fusion, attention) and the run folder in training-logs/
# whose best.safetensors is the row's model: equal-schedule fine-tunes of giga-tof-paper
# from the shipped model (TABLE2_INIT), each with its ablation (their logs: the command). The
# paper's own figures (MAE, TEPE; trained from scratch, its metrics) stand beside ours.
# Rows whose checkpoint is missing are left out.
TABLE2_INIT = "giga-tof-paper-dvtof"
TABLE2_ROWS = [
    ("-", "-", "-", "table2-no-glr", 0.0409, 0.0793),
    ("unrolled", "-", "-", "table2-no-fusion", 0.0357, 0.0734),
    ("unrolled", "feature", "-", "table2-feature-fusion-no-attention", 0.0238, 0.0718),
    ("unrolled", "feature", "yes", "table2-feature-fusion", 0.0214, 0.0713),
    ("unrolled", "graph", "-", "table2-no-attention", 0.0219, 0.0702),
    ("unrolled", "graph", "yes", "table2-full", 0.0193, 0.0637),
]
LOSS_RUNS = {"l1": "giga-tof-l1", "release": "giga-tof-dvtof"}
BASELINE_ROWS = ("noisy", "bilateral")
FIGURE_FRAMES = 20
STREAM_BENCH = "bench/results/stream_reference.json"   # bench/stream_reference.py
# the coverage levels the sparsification table shows
TABLE_COVERAGES = (1.0, 0.99, 0.98, 0.97, 0.96, 0.95, 0.9, 0.85, 0.8)


@dataclass(frozen=True)
class Project:
    """The checkout the results belong to, and the cache files this process's evaluations
    read or wrote (evaluate_row), for prune_cache's unused=True."""
    root: Path
    used: set = field(default_factory=set, compare=False, repr=False)

    @property
    def logs(self) -> Path:
        return self.root / LOGS

    @property
    def eval_cache(self) -> Path:
        return self.logs / "eval"

    @property
    def models(self) -> Path:
        return self.root / "giga_tof_cl" / "models"

    @property
    def runs(self) -> Path:
        return self.root / RUNS

    def relative(self, path) -> str:
        """`path` relative to the root when it lies inside it (stable across checkouts)."""
        path = Path(path).resolve()
        try:
            return path.relative_to(self.root).as_posix()
        except ValueError:
            return str(path)


def find_project(root=None) -> Project:
    """The checkout at `root` (default: the current folder); InputError when it is not one."""
    root = Path(root or Path.cwd()).resolve()
    if not ((root / "pyproject.toml").is_file() and (root / "giga_tof_cl").is_dir()
            and (root / "training").is_dir()):
        raise InputError(f"{root} is not a giga-tof-cl checkout (pyproject.toml, giga_tof_cl/, "
                         f"training/): run from the checkout or pass --root")
    return Project(root)


@dataclass
class Row:
    label: str
    method: str                 # noisy | bilateral | an architecture (glrun, giga-tof, ...)
    model: Path | None = None   # model file (None for the baselines)
    backend: str | None = None  # opencl | torch (None for the baselines)
    reference: str | None = None  # a GIGA model's reference frame (evaluation.REFERENCES)


def model_row(label, model, backend, reference: str = "previous") -> Row:
    from giga_tof_train.evaluation import GIGA_METHODS

    _, meta = load_model(model)
    if meta.get("ablation"):
        backend = "torch"       # ablations are reference-side only
    arch = meta["architecture"]
    return Row(label, arch, Path(model).resolve(), backend,
               reference if arch in GIGA_METHODS else None)


def temporal_ablation_rows(project: Project) -> list[Row]:
    """Rows of TEMPORAL_ABLATION_ROWS: the shipped TEMPORAL_MODEL's tensors with each switch
    in the metadata, written under runs/ablations/ (derived files, not tracked); none when
    the model is not shipped."""
    src = project.models / f"{TEMPORAL_MODEL}.safetensors"
    if not src.is_file():
        return []
    tensors, meta = load_model(src)
    rows = []
    for label, ablation in TEMPORAL_ABLATION_ROWS:
        path = project.runs / "ablations" / f"{TEMPORAL_MODEL}-{ablation}.safetensors"
        save_model(path, tensors, {**meta, "ablation": [ablation]})
        rows.append(model_row(label, path, "torch"))
    return rows


def _temporal_ablation_section(rows, results) -> list[str]:
    """giga-tof-st's ablations (rows[2:]) against the whole model streaming (rows[0]) and
    restarted (rows[1])."""
    L = ["## giga-tof-st: its temporal term switched part by part", "",
         ("The shipped giga-tof-st model (MODEL.md §8) streamed with parts of its temporal "
          "term switched off, on the torch reference (the engine has no ablation switches), "
          f"over the first {TEMPORAL_FRAMES} frames of every sequence of the normal test set; "
          "the whole model's two rows are the engine's, on the same frames. Restarted: every "
          "frame its own reference, so no previous output at all."), ""]
    L += _accuracy_table(rows, results)
    L += ["", "At equal coverage, against the whole model streaming:", ""]
    L += [f"- {_compare(rows[0].label, r.label, results)};" for r in rows[1:]]
    L[-1] = L[-1][:-1] + "."
    return L


def table2_rows(project: Project) -> list[tuple[tuple, Row]]:
    """(TABLE2_ROWS entry, its torch row) for every Table 2 run whose best checkpoint is in
    training-logs/; the row is labelled by the run folder."""
    out = []
    for entry in TABLE2_ROWS:
        best = project.logs / entry[3] / "best.safetensors"
        if best.is_file():
            out.append((entry, model_row(entry[3], best, "torch")))
    return out


def evaluate_table2(project: Project, test, code: str, refresh=False) -> tuple[list, dict]:
    """The Table 2 rows evaluated (cached) on the normal test set -> (table2_rows, {label:
    result}); each run's summary.json gets its test metrics."""
    rows = table2_rows(project)
    found = {row.label: evaluate_row(project, row, test, code, refresh)[0] for _, row in rows}
    for _, row in rows:
        # the code the rows were evaluated by: the tree may change meanwhile
        keep_run_log(project, row.model.parent, cached_metrics(project, row.model, code) or None)
    return rows, found


def _table2_section(rows, results) -> list[str]:
    """Table 2 at one coverage for every row (the highest all of them reach)."""
    L = ["## Table 2: ablation (giga-tof-paper, l1 loss)", ""]
    if not rows:
        return L + [("The ablation models are not in the checkout (`training-logs/table2-*/"
                     "best.safetensors`), so this table has no rows.")]
    c = common_coverage([results[r.label] for _, r in rows])
    L += [("Each row is giga-tof-paper with the paper's Table 2 switches, fine-tuned from the "
           f"shipped {TABLE2_INIT} model with one equal schedule (same data, loss l1, steps, "
           "learning rate, seed and crops; the schedule is in the training runs below) and "
           "evaluated with the torch reference (the engine has no ablation switches) on the "
           "normal test set. These are short fine-tunes from the whole model, not the paper's "
           "trainings from scratch, so a switch that removes a part can keep what the part "
           "taught the rest. The paper's figures are its own (trained from scratch, its "
           "metrics), for the ordering only."), ""]
    if c is None:
        L += ["The rows share no coverage level of 80 % or more.", ""]
    # MAE@95 too: a sharper comparison of the rows that reach 95 % ('-': fewer kept)
    at = f"MAE @{100 * c:.0f} % (m)" if c is not None else "MAE @- (m)"
    L += [(f"| GLR | fusion | attention | run (`training-logs/`) | {at} | MAE@95 (m) | TEPE (m) "
           "| coverage | outliers | MAE valid (m) | paper MAE (m) | paper TEPE (m) |"),
          "|---|---|---|---|" + "---:|" * 8]
    for (glr, fusion, attention, _, paper_mae, paper_tepe), row in rows:
        r = results[row.label]
        mae = mae_at(r, c) if c is not None else None
        L.append(f"| {glr} | {fusion} | {attention} | {row.label} | {_fmt(mae, 5)} | "
                 f"{_fmt(r['MAE_at_95'], 5)} | {_fmt(r['TEPE'], 5)} | {_pct(r['coverage'])} | "
                 f"{_pct(r['outliers'], 3)} | {_fmt(r['MAE_valid'], 5)} | {paper_mae:.4f} | "
                 f"{paper_tepe:.4f} |")
    return L


def restarted_row(row: Row) -> Row:
    """The GIGA row `row` with every frame its own reference."""
    return Row(f"{row.label} (reference self)", row.method, row.model, row.backend, "self")


# ----------------------------------------------------------------------------- cache keys
def weights_hash(path) -> str:
    """sha256 of a model file's tensors, architecture, ablation and calibrated confidence
    (which decides the coverage), not its provenance, so shipping a run's best model with
    its metrics added keeps its cached evaluations. Read once per file as it stands (its
    inode, size and modification time: save_model replaces a file, so it gets a new inode),
    however many cache keys, runs and bench rows of a report ask for it."""
    st = Path(path).stat()
    return _weights_hash(Path(path).resolve(), st.st_ino, st.st_size, st.st_mtime_ns)


@functools.cache
def _weights_hash(path: Path, inode: int, size: int, mtime_ns: int) -> str:
    tensors, meta = load_model(path)
    h = hashlib.sha256(json.dumps([meta["architecture"], meta.get("ablation"),
                                   meta["input"], meta["constants"], meta.get("confidence")],
                                  sort_keys=True).encode())
    for name in sorted(tensors):
        h.update(name.encode())
        h.update(tensors[name].tobytes())
    return h.hexdigest()


def _hash_files(files, base) -> str:
    h = hashlib.sha256()
    for f in sorted(files, key=lambda p: Path(p).relative_to(base).as_posix()):
        h.update(Path(f).relative_to(base).as_posix().encode() + b"\0")
        h.update(Path(f).read_bytes())
    return h.hexdigest()


def data_hash(data) -> str:
    """sha256 of a data set's sequence manifests (generator version, seeds, noise, frames):
    a regenerated data set in the same folder gets new evaluations."""
    from giga_tof_train.evaluation import sequence_folders
    from giga_tof_train.synth.dataset import MANIFEST

    data = Path(data).resolve()
    return _hash_files([f / MANIFEST for f in sequence_folders(data)], data)


def code_hash() -> str:
    """sha256 of the code a row's numbers come from: the engine package (its modules and
    kernels, not its CLI), the torch reference, the baselines and their parameters, and the
    evaluation and metrics. Located through the imported packages, so it works from any
    install."""
    from importlib.resources import files as package_files

    import giga_tof_train

    import giga_tof_cl

    engine = Path(giga_tof_cl.__file__).parent
    kernels = Path(str(package_files("giga_tof_cl.kernels")))
    train = Path(giga_tof_train.__file__).parent
    files = {f"engine/{p.name}": p for p in engine.glob("*.py")}
    files.update({f"kernels/{p.name}": p for p in kernels.iterdir() if p.suffix in (".cl", ".h")})
    files.update({f"training/{name}": train / name for name in (
        "metrics.py", "evaluation.py", "baselines.py", "bilateral_params.json",
        "torch_engine.py", "models.py") if (train / name).is_file()})
    h = hashlib.sha256()
    for name in sorted(files):
        h.update(name.encode() + b"\0")
        h.update(files[name].read_bytes())
    return h.hexdigest()


def cache_key(project: Project, row: Row, data, code: str, engine_options=None,
              max_frames=None) -> dict:
    key = {"method": row.method, "data": project.relative(data), "data_sha256": data_hash(data),
           "backend": row.backend, "engine_options": dict(engine_options or {}),
           "reference": row.reference,
           "weights_sha256": weights_hash(row.model) if row.model else None,
           "code_sha256": code}
    if max_frames is not None:      # all frames: no entry (the keys of whole evaluations)
        key["max_frames"] = max_frames
    return key


def cache_path(project: Project, key: dict) -> Path:
    """One cached evaluation per key, whatever the row's label."""
    slug = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    return project.eval_cache / f"{key['method']}-{slug}.json"


def _write_json(path: Path, obj) -> None:
    from giga_tof_cl.io import atomic_write

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=1) + "\n")


def evaluate_row(project: Project, row: Row, data, code: str, refresh=False,
                 engine_options=None, max_frames=None) -> tuple[dict, bool]:
    """(the evaluation row of `row` on `data` (its first `max_frames` frames per sequence,
    all by default), whether it was computed now rather than read from the cache)."""
    from giga_tof_train import evaluation

    key = cache_key(project, row, data, code, engine_options, max_frames)
    cache = cache_path(project, key)
    project.used.add(cache)
    if cache.is_file() and not refresh:
        return json.loads(cache.read_text())["result"], False
    click.echo(f"eval {row.label} on {key['data']} ({row.backend or 'numpy'}) ...", err=True)
    method = evaluation.open_method(row.method, row.model, backend=row.backend or "opencl",
                                    engine_options=engine_options,
                                    reference=row.reference or evaluation.DEFAULT_REFERENCE)
    try:
        result = evaluation.evaluate(data, [method], max_frames=max_frames).rows[0]
    finally:
        method.close()
    result["model"] = project.relative(row.model) if row.model else None
    if row.backend == "opencl":
        result["device"] = _default_device()     # the device open_method's Engine took
    _write_json(cache, {"key": key, "result": result})
    return result, True


def _default_device() -> str:
    from giga_tof_cl.runtime import choose_device

    (_, _, platform, device), _ = choose_device(None)
    return f"{platform.name.strip()} | {device.name.strip()}"


def prune_cache(project: Project, code: str, unused=False) -> list[tuple[Path, str]]:
    """Remove the cached evaluations of code that is no longer current and, with `unused`,
    those this process's evaluations did not ask for (project.used: a report's rows) ->
    (path, why) of each."""
    removed = []
    for f in sorted(project.eval_cache.glob("*.json")):
        try:
            current = json.loads(f.read_text())["key"].get("code_sha256") == code
        except (ValueError, KeyError, TypeError):
            current = False
        why = ("evaluated by code that is no longer current" if not current
               else "not used by this report" if unused and f not in project.used else None)
        if why:
            f.unlink()
            removed.append((f, why))
    return removed


def cached_metrics(project: Project, model_path, code: str | None = None) -> dict:
    """{data set: metrics} of every cached evaluation of these weights by `code` (default:
    the current code_hash; streamed with the engine's defaults)."""
    from giga_tof_train.evaluation import JSON_KEYS

    wanted, code, found = weights_hash(model_path), code or code_hash(), {}
    for f in sorted(project.eval_cache.glob("*.json")):
        entry = json.loads(f.read_text())
        key = entry["key"]
        if (key.get("weights_sha256") == wanted and key.get("code_sha256") == code
                and key.get("reference") in (None, "previous") and not key.get("engine_options")):
            found[key["data"]] = {k: entry["result"].get(k) for k in JSON_KEYS
                                  if k not in ("method", "model", "reference",
                                               "sparsification", "TEPE_by_flow")}
    return found


# ----------------------------------------------------------------------------- runs
def run_summary(log_dir) -> dict | None:
    """Epochs, steps, time and best validation of a run (from its log.jsonl)."""
    from giga_tof_train.trainer import read_log

    log = Path(log_dir) / "log.jsonl"
    if not log.is_file():
        return None
    records = read_log(log)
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


def keep_run_log(project: Project, run_dir, metrics, shipped_as=None) -> Path:
    """training-logs/<run>/: the run's log.jsonl and a summary.json (its final record, the
    validation of its best model and its test metrics); checkpoints stay in the run folder."""
    run_dir = Path(run_dir).resolve()
    log_dir = project.logs / run_dir.name
    log_dir.mkdir(parents=True, exist_ok=True)
    if (run_dir / "log.jsonl").is_file() and run_dir != log_dir.resolve():
        shutil.copyfile(run_dir / "log.jsonl", log_dir / "log.jsonl")
    best = run_dir / "best.safetensors"
    summary = {"shipped_as": shipped_as, "training": run_summary(log_dir),
               "validation": load_model(best)[1]["provenance"].get("validation"),
               "test_metrics": metrics}
    _write_json(log_dir / "summary.json", summary)
    return log_dir


def ship(project: Project, run_dir, name, metrics: dict | None = None) -> Path:
    """Copy a run's best model into the checkout's models as <name>, metrics added to its
    provenance; its log and summary go to training-logs/."""
    run_dir = Path(run_dir)
    src = run_dir / "best.safetensors"
    if not src.is_file():
        raise InputError(f"{src}: no best checkpoint (has the run finished an epoch?)")
    tensors, meta = load_model(src)
    log_dir = keep_run_log(project, run_dir, metrics, shipped_as=name)
    prov = meta["provenance"]
    prov["shipped_as"] = name
    prov["run"] = project.relative(log_dir)
    prov["training_summary"] = run_summary(log_dir)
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
    return save_model(project.models / f"{name}.safetensors", tensors, meta)


# ----------------------------------------------------------------------------- report
def _fmt(value, digits=4) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _pct(value, digits=2) -> str:
    return "-" if value is None else f"{100 * value:.{digits}f} %"


# The runtime column's short names of the OpenCL platforms that ran an evaluation.
PLATFORM_LABELS = (("Portable Computing Language", "PoCL"), ("Intel(R) OpenCL", "Intel CPU runtime"))


def _runtime(result, backend) -> str:
    if not result or result.get("ms_per_frame") is None:
        return "-"
    if backend == "opencl":
        device = result.get("device") or "OpenCL"
        where = next((label for platform, label in PLATFORM_LABELS
                      if device.startswith(platform)), device.split(" | ")[-1])
    else:
        where = {"torch": "torch CPU", None: "numpy"}[backend]
    return f"{result['ms_per_frame']:.0f} ms ({where})"


def _accuracy_table(rows, results) -> list[str]:
    tepe_heads = "".join(f"| TEPE@{round(100 * c)} (m) " for c in TEPE_COVERAGES)
    lines = [("| method | runtime / frame | MAE (m) | RMSE (m) | AbsRel | δ1 | TEPE (m) "
              f"| coverage | outliers | MAE@95 (m) {tepe_heads}| MAE valid (m) "
              "| RMSE valid (m) |"),
             "|---|---|" + "---:|" * (10 + len(TEPE_COVERAGES))]
    for row in rows:
        r = results[row.label]
        lines.append(f"| {row.label} | {_runtime(r, row.backend)} | "
                     + " | ".join([_fmt(r[k]) for k in ("MAE", "RMSE", "AbsRel", "delta1", "TEPE")]
                                  + [_pct(r["coverage"]), _pct(r["outliers"], 3),
                                     _fmt(r["MAE_at_95"])]
                                  + [_fmt(r.get(k)) for k in TEPE_COVERAGE_METRICS]
                                  + [_fmt(r[k]) for k in ("MAE_valid", "RMSE_valid")])
                     + " |")
    return lines


def tepe_at_equal_coverage(a, b) -> tuple[float, float, float] | None:
    """(coverage, a's TEPE, b's TEPE) at the highest of TEPE_COVERAGES both results reach,
    or None."""
    for c, key in zip(TEPE_COVERAGES, TEPE_COVERAGE_METRICS):
        if a.get(key) is not None and b.get(key) is not None:
            return c, a[key], b[key]
    return None


def _tepe_ratio_at_equal_coverage(a, b) -> str:
    found = tepe_at_equal_coverage(a, b)
    return "-" if found is None else f"{_ratio(found[1], found[2], 3)} ({100 * found[0]:.0f} %)"


def mae_at(result, coverage) -> float | None:
    curve = result["sparsification"]
    for c, v in zip(curve["coverage"], curve["MAE"]):
        if abs(c - coverage) < 1e-9:
            return v
    return None


def common_coverage(results) -> float | None:
    """The highest coverage of the sparsification curve at which every result has a value."""
    levels = results[0]["sparsification"]["coverage"]
    return next((c for c in levels if all(mae_at(r, c) is not None for r in results)), None)


def _sparsification_table(rows, res_n, res_e) -> list[str]:
    lines = ["| method | test set | " + " | ".join(f"{100 * c:.0f} %" for c in TABLE_COVERAGES)
             + " |", "|---|---|" + "---:|" * len(TABLE_COVERAGES)]
    for name, results in (("normal", res_n), ("edge noise", res_e)):
        for row in rows:
            lines.append(f"| {row.label} | {name} | "
                         + " | ".join(_fmt(mae_at(results[row.label], c)) for c in TABLE_COVERAGES)
                         + " |")
    return lines


def _compare(label, other, results) -> str:
    """One equal-coverage comparison sentence of two rows' results."""
    a, b = results[label], results[other]
    c = common_coverage([a, b])
    if c is None:
        return f"{label} and {other} share no coverage level of 80 % or more"
    va, vb = mae_at(a, c), mae_at(b, c)
    return (f"at {100 * c:.0f} % coverage {label} has MAE {va:.4f} m against {vb:.4f} m for "
            f"{other} ({va / vb:.2f}x)")


def _comparisons(rows, results, set_name) -> list[str]:
    models = [r.label for r in rows if r.method not in BASELINE_ROWS]
    if not models:
        return []
    best = min(models, key=lambda k: (results[k]["MAE_at_95"] is None,
                                      results[k]["MAE_at_95"] or 0.0))
    lines = [f"On the {set_name} test set:", ""]
    for other in [r.label for r in rows if r.label != best]:
        lines.append(f"- {_compare(best, other, results)};")
    low = [r.label for r in rows if results[r.label]["MAE_at_95"] is None]
    if low:
        lines.append("- keeping fewer than 95 % of the ground-truth-valid pixels, hence without "
                     "MAE@95: " + ", ".join(f"{k} ({_pct(results[k]['coverage'])})" for k in low)
                     + "; a comparison with one of them is made at the highest coverage both "
                       "methods reach;")
    lines.append("- outliers (kept pixels off by more than 0.3 m, share of all ground-truth-"
                 "valid pixels): " + ", ".join(f"{r.label} {_pct(results[r.label]['outliers'], 3)}"
                                              for r in rows) + ".")
    return lines


def _ratio(a, b, digits=2) -> str:
    return "-" if a is None or b is None or not b else f"{a / b:.{digits}f}"


def stream_bench_rows(project: Project, giga_rows) -> list[tuple[str, dict]]:
    """(label, bench row) of the STREAM_BENCH rows whose weights are a GIGA row's here (rows
    of other weights are stale and left out)."""
    path = project.root / STREAM_BENCH
    if not path.is_file():
        return []
    try:
        bench = json.loads(path.read_text())["rows"]
    except (ValueError, KeyError, TypeError):
        return []
    labels = {weights_hash(r.model): r.label for r in giga_rows}
    return [(labels[b["weights_sha256"]], b) for b in bench
            if isinstance(b, dict) and b.get("weights_sha256") in labels]


def _by_flow(result) -> dict:
    """A result's TEPE_by_flow ({} where it has none)."""
    return (result or {}).get("TEPE_by_flow") or {}


def _flow_cells(result) -> list:
    return list(_by_flow(result).get("TEPE") or [None] * 3)


def _motion_table(glrun, pairs, res_n, res_e) -> list[str]:
    lines = [("| model | reference | test set | TEPE slow (m) | medium (m) | fast (m) "
              "| x glrun: slow | medium | fast |"), "|---|---|---|---:|---:|---:|---:|---:|---:|"]
    # (model label, row): a restarted row under its streaming row's label
    models = ([(glrun.label, glrun)] if glrun else []) + [(stream.label, r) for stream, restart
                                                          in pairs for r in (stream, restart)]
    for name, results in (("normal", res_n), ("edge noise", res_e)):
        base = _flow_cells(results[glrun.label]) if glrun else [None] * 3
        for label, row in models:
            cells = _flow_cells(results[row.label])
            ratios = ["-"] * 3 if row is glrun else [_ratio(c, b) for c, b in zip(cells, base)]
            lines.append(f"| {label} | {row.reference or '-'} | {name} | "
                         + " | ".join([_fmt(c) for c in cells] + ratios) + " |")
    return lines


def _flow_boundaries(results, labels) -> str:
    for label in labels:
        edges = _by_flow(results[label]).get("flow_px")
        if edges:
            return " and ".join(f"{e:.2f}" for e in edges) + " px"
    return "-"


def reference_section(project: Project, pairs, glrun, res_n, res_e) -> list[str]:
    """docs/RESULTS.md's "What the reference frame contributes": pairs are (streaming row,
    restarted row) of every GIGA model; glrun the glrun row the motion table divides by."""
    L = ["## What the reference frame contributes", "",
         ("Every GIGA model run twice: streaming, each frame against the previous one "
          "(reference `previous`, the engine's streams and Table 1's rows), and restarted "
          "before every frame, so that each frame is its own reference (reference `self`, "
          "`giga-tof eval --reference self`). What the previous frame contributes is the "
          "difference between the two; glrun and the baselines have no reference. A ratio "
          "streaming / restarted below 1 means the previous frame helps; the target for the "
          "default model is a TEPE ratio of at most 0.90. TEPE valid: TEPE over the pixels a "
          "method delivers in both frames; TEPE at equal coverage: the two rows' TEPE at "
          "the highest coverage both reach of those of Table 1 (training/metrics.py)."), ""]
    if not pairs:
        return L + ["No GIGA model is in the checkout, so this section has no rows."]
    L += [("| model | test set | TEPE previous (m) | TEPE self (m) | TEPE previous / self "
           "| TEPE valid previous / self | TEPE at equal coverage previous / self "
           "| MAE previous (m) | MAE self (m) | coverage previous "
           "| coverage self | MAE@95 previous (m) | MAE@95 self (m) | MAE@95 previous / self |"),
          "|---|---|" + "---:|" * 12]
    for stream, restart in pairs:
        for name, results in (("normal", res_n), ("edge noise", res_e)):
            a, b = results[stream.label], results[restart.label]
            L.append(f"| {stream.label} | {name} | {_fmt(a['TEPE'])} | {_fmt(b['TEPE'])} | "
                     f"**{_ratio(a['TEPE'], b['TEPE'], 3)}** | "
                     f"{_ratio(a.get('TEPE_valid'), b.get('TEPE_valid'), 3)} | "
                     f"{_tepe_ratio_at_equal_coverage(a, b)} | {_fmt(a['MAE'])} | {_fmt(b['MAE'])} | "
                     f"{_pct(a['coverage'])} | {_pct(b['coverage'])} | {_fmt(a['MAE_at_95'])} | "
                     f"{_fmt(b['MAE_at_95'])} | {_ratio(a['MAE_at_95'], b['MAE_at_95'], 3)} |")
    L += ["", "At equal coverage, streaming against restarted:", ""]
    for stream, restart in pairs:
        for name, results in (("normal", res_n), ("edge-noise", res_e)):
            L.append(f"- {name} test set: {_compare(stream.label, restart.label, results)};")
    L[-1] = L[-1][:-1] + "."
    labels = [r.label for r in ([glrun] if glrun else []) + [p[0] for p in pairs]]
    L += ["", "### TEPE by motion", "",
          ("The pixels TEPE scores (0.001 < gt < 10 m, every frame with a predecessor), "
           "pooled over a test set and split into equal thirds by their ground-truth motion "
           f"|flow| (boundaries: normal {_flow_boundaries(res_n, labels)}, edge noise "
           f"{_flow_boundaries(res_e, labels)} per frame). A third's TEPE is the mean temporal "
           "error over the pixels of it a method keeps, pooled over pixels (not Table 1's "
           "mean over frames). The thirds pool every sequence, so a third's level also says "
           "which scenes move fast; the ratios to glrun, within a third, say whether a GIGA "
           "model's temporal gain over glrun grows with motion."), ""]
    L += _motion_table(glrun, pairs, res_n, res_e)
    bench = stream_bench_rows(project, [p[0] for p in pairs])
    L += ["", "### Network-space output change (`bench/stream_reference.py`)", ""]
    if not bench:
        return L + [(f"`{STREAM_BENCH}` has no row of the current weights: run "
                     "`python bench/stream_reference.py` to add them.")]
    lag = bench[0][1]["lag"]
    L += [(f"From `{STREAM_BENCH}`: one held-out sequence, frames t >= {lag}, mean |a - b| "
           "over every network-space value (each frequency its own stream) of the output "
           "with the previous frame, frame t-lag or the frame itself as the reference, "
           "against the denoising change |out - in|; and the median time per frame of "
           "Engine.denoise streaming, restarted before every frame, and glrun, interleaved."),
          "",
          ("| model | sequence | \\|out - in\\| | ref t-1 vs ref t | x \\|out - in\\| "
           "| ref t-lag vs ref t | x \\|out - in\\| | ms streaming | ms restarted "
           "| restarted / streaming | streaming / glrun | device |"),
          "|---|---|" + "---:|" * 9 + "---|"]
    for label, b in bench:
        L.append(f"| {label} | {Path(b['data']).name} | {b['change_denoising']:.5f} | "
                 f"{b['change_previous_vs_self']:.6f} | "
                 f"{b['change_previous_vs_self_over_denoising']:.4f} | "
                 f"{b['change_lag_vs_self']:.6f} (lag {b['lag']}) | "
                 f"{b['change_lag_vs_self_over_denoising']:.4f} | {b['ms_streaming']:.0f} | "
                 f"{b['ms_restarted']:.0f} | {b['restarted_over_streaming']:.2f} | "
                 f"{b['streaming_over_glrun']:.2f} | {b['device'].strip()} |")
    return L


def dataset_info(data) -> dict:
    """The generator settings of the data set a split belongs to (its dataset.json)."""
    for folder in (Path(data), Path(data).parent):
        if (folder / "dataset.json").is_file():
            return json.loads((folder / "dataset.json").read_text())
    return {}


def report_command(test, edge, figures, backend, extra_models) -> str:
    parts = ["python -m giga_tof_train.results report", f"--test {test}", f"--edge {edge}"]
    if figures:
        parts.append(f"--figures {figures}")
    if backend != "opencl":
        parts.append(f"--backend {backend}")
    return " ".join(parts + [str(m) for m in extra_models])


def write_report(path, project, rows, table2, loss_rows, res_n, res_e, test, edge,
                 backend, figures, command, reference_pairs=(), temporal=None) -> str:
    """Write docs/RESULTS.md (path) from the evaluated rows; `table2`: evaluate_table2's
    (rows, results); `temporal`: the rows and results of _temporal_ablation_section, or None
    for no such section."""
    info = dataset_info(test)
    n_seq = len(info.get("splits", {}).get(Path(test).name, [])) or "?"
    L = ["# Results", "", "Regenerate (from the checkout):", "", f"    {command}", "",
         ("Generated by that command (training/results.py); do not edit by hand. "
          "Evaluations are cached in `training-logs/eval/`, keyed by the data set's "
          "manifests, the model weights and the code that computes depth and metrics, so a "
          "rerun evaluates again exactly what changed."), "",
         (f"Test sets: `{test}` (normal) and `{edge}` (the same sequences with edge noise), "
          f"generator version {info.get('generator_version', '?')}, {n_seq} sequences of "
          f"{info.get('frames', '?')} frames, {info.get('width', '?')}x{info.get('height', '?')} "
          f"{info.get('preset', '')}: scenes never seen in training (docs/TRAINING.md). Models "
          f"ran on the `{backend}` backend unless the runtime column says otherwise; runtime "
          "is the median per frame of the method alone on a shared CPU, so indicative only "
          "(bench/ has the controlled timings)."), "",
         "## Metrics", "",
         ("- Release columns (DATA.md, the GIGA-ToF release's definitions): MAE, RMSE, AbsRel, "
          "δ1, TEPE, per frame over the pixels a method keeps (prediction > 0), averaged over "
          "frames. A method that drops its hardest pixels scores better here without being "
          "better, so no comparison below uses them."),
         ("- Equal-coverage columns, over every ground-truth-valid pixel (0.01 < gt < 10 m), "
          "pooled over all pixels of all frames of a test set: **coverage** (the share a "
          "method keeps), **outliers** (the share it keeps with |error| > 0.3 m), **MAE@95** "
          "(the MAE of the 95 % of pixels the method trusts most: ranked by its confidence, or "
          "all equal for a method without one; none for a method that keeps fewer than 95 %), "
          "**TEPE@97** and **TEPE@96** (TEPE with the method's validity threshold raised "
          "until it keeps 97 % / 96 % of those pixels, ranked by its confidence as for "
          "MAE@95; none for a method that keeps fewer), "
          "and the MAE and RMSE over the pixels it keeps (**valid**)."),
         ("- The sparsification table and curve give the MAE at coverage 100 % down to 80 %: "
          "every comparison below is made at one coverage for both methods."), "",
         "## Table 1: accuracy, normal test set", ""]
    L += _accuracy_table(rows, res_n)
    L += ["", "## Table 1: accuracy, edge-noise test set", ""]
    L += _accuracy_table(rows, res_e)
    L += ["", "## MAE (m) against coverage", "",
          ("MAE over the given share of ground-truth-valid pixels, most trusted first ('-': "
           "the method keeps fewer pixels than that)."), ""]
    L += _sparsification_table(rows, res_n, res_e)
    L += ["", "## Comparisons at equal coverage", ""]
    L += _comparisons(rows, res_n, "normal") + [""] + _comparisons(rows, res_e, "edge-noise")
    L += [""] + _table2_section(*table2)
    L += ["", "## Release form vs paper form, l1 vs release loss", "",
          ("giga-tof (MODEL.md §4, the authors' code, trained with their composite loss) "
           "against giga-tof-paper (§5, the paper's equations, trained with eq. (17), `l1`).")]
    form = [r for r in rows if r.label in ("giga-tof-dvtof", "giga-tof-paper-dvtof")]
    if len(form) == 2:
        L += ["", f"- normal test set: {_compare(form[0].label, form[1].label, res_n)};",
              f"- edge-noise test set: {_compare(form[0].label, form[1].label, res_e)}."]
    if loss_rows:
        L += ["", "Same architecture, l1 against release loss:", ""]
        L += _accuracy_table(loss_rows, res_n)
    else:
        L += ["", ("The l1-loss giga-tof model (the loss comparison) is not shipped; its "
                   "training log is in `training-logs/` (below).")]
    glrun = next((r for r in rows if r.method == "glrun"), None)
    L += [""] + reference_section(project, list(reference_pairs), glrun, res_n, res_e)
    if temporal:
        L += [""] + _temporal_ablation_section(*temporal)
    L += ["", "## Training runs", "",
          ("| run (`training-logs/`) | arch | loss | ablation | epochs | steps | crop x batch "
           "| hours (shared CPU) | best val L1 (epoch) |"),
          "|---|---|---|---|---|---|---|---|---|"]
    for log_dir in sorted(p for p in project.logs.iterdir() if (p / "log.jsonl").is_file()):
        s = run_summary(log_dir)
        shipped = [k for k, v in SHIPPED.items() if v == log_dir.name]
        label = log_dir.name + (" (shipped)" if shipped else "")
        L.append(f"| {label} | {s['arch']} | {s['loss']} | {s['ablation'] or '-'} | "
                 f"{s['epochs_done']}/{s['epochs']} | {s['steps']} | {s['crop']} x {s['batch']} | "
                 f"{s['hours']:.2f} | {_fmt(s['best_val_l1'], 5)} ({s['best_epoch']}) |")
    if figures:
        from giga_tof_train import figures as figure_module
        from giga_tof_train.trainer import read_log

        curves = {name: read_log(project.logs / name / "log.jsonl")
                  for name in (*SHIPPED.values(), *CURVE_RUNS)
                  if (project.logs / name / "log.jsonl").is_file()}
        figure_module.training_curves_figure(curves, Path(figures) / "training_curves.png",
                                             "the shipped models' training runs")
        L += ["", "## Figures", "",
              ("The first test sequence: depth and error maps (one colormap, shared scale) and "
               "an x-t slice along the middle row (paper Fig. 6) of every Table 1 method; MAE "
               "against coverage on both test sets; and the training curves of the shipped "
               "models' runs (`training-logs/`):"), ""]
        for p in sorted(Path(figures).glob("*.png")):
            L.append(f"![{p.stem}]({os.path.relpath(p, Path(path).parent)})")
    text = "\n".join(L) + "\n"
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(text)
    return text


def write_figures(folder, rows, test, res_n, res_e) -> None:
    """The first test sequence's figures (evaluation.write_figures, first FIGURE_FRAMES
    frames, every Table 1 row) and the sparsification curves of both test sets."""
    from giga_tof_train import evaluation, figures

    click.echo(f"figures of {Path(test).name} -> {folder} ...", err=True)
    methods = []
    try:
        for r in rows:
            methods.append(evaluation.baseline_method(r.label) if r.model is None else
                           evaluation.engine_method(r.label, evaluation.open_engine(
                               r.model, backend=r.backend or "opencl")))
        sequence = evaluation.read_sequence(evaluation.sequence_folders(test)[0], FIGURE_FRAMES)
        first = evaluation.evaluate([sequence], methods, keep_first=True).first
    finally:
        for m in methods:
            m.close()
    evaluation.write_sequence_figures(folder, first)
    figures.sparsification_figure(
        {f"{name} test set": {r.label: results[r.label]["sparsification"] for r in rows}
         for name, results in (("normal", res_n), ("edge-noise", res_e))},
        Path(folder) / "sparsification.png")


@click.group()
@click.option("--root", default=None, type=click.Path(exists=True, file_okay=False),
              help="The project checkout [the current folder].")
@click.pass_context
def cli(ctx, root):
    """Shipped models and docs/RESULTS.md from the training runs."""
    ctx.obj = find_project(root)


@cli.command("ship")
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False))
@click.argument("name")
@click.option("--test", "test", type=click.Path(exists=True, file_okay=False), default=None,
              help="Evaluate on this test set first (cached) so the metrics go into the file.")
@click.option("--edge", "edge", type=click.Path(exists=True, file_okay=False), default=None)
@click.option("--backend", default="opencl", type=click.Choice(["opencl", "torch"]),
              show_default=True)
@click.pass_obj
def ship_cmd(project, run_dir, name, test, edge, backend):
    """Copy RUN_DIR/best.safetensors into the package as NAME, with its test metrics."""
    best = Path(run_dir) / "best.safetensors"
    code = code_hash()
    for data in (test, edge):
        if data:
            evaluate_row(project, model_row(name, best, backend), data, code)
    click.echo(ship(project, run_dir, name, cached_metrics(project, best) or None))


@cli.command("table2")
@click.option("--test", "test", required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--refresh", is_flag=True, help="Evaluate every row again (ignore the cache).")
@click.pass_obj
def table2_cmd(project, test, refresh):
    """Evaluate the Table 2 runs (cached, as `report` does), write their summary.json and
    print the section `report` puts into docs/RESULTS.md."""
    click.echo("\n".join(_table2_section(*evaluate_table2(project, test, code_hash(), refresh))))


@cli.command("report")
@click.option("--test", "test", required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--edge", "edge", required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--backend", default="opencl", type=click.Choice(["opencl", "torch"]),
              show_default=True)
@click.option("--out", "out", default=None, help="[ROOT/docs/RESULTS.md]")
@click.option("--figures", default=None, help="Write the figures (PNG) into this folder.")
@click.option("--refresh", is_flag=True, help="Evaluate every row again (ignore the cache).")
@click.option("--prune-unused", is_flag=True,
              help="Also remove the cached evaluations this report did not use (models, "
                   "data sets or options no longer in it).")
@click.argument("extra_models", nargs=-1)
@click.pass_obj
def report_cmd(project, test, edge, backend, out, figures, refresh, prune_unused, extra_models):
    """Evaluate every row and write docs/RESULTS.md. EXTRA_MODELS: more model files as rows."""
    rows = [Row(name, name) for name in BASELINE_ROWS]
    for name in SHIPPED:
        if (project.models / f"{name}.safetensors").is_file():
            rows.append(model_row(name, project.models / f"{name}.safetensors", backend))
    for m in extra_models:
        p = Path(m)    # runs/<name>/best.safetensors is labelled by its run folder
        rows.append(model_row(p.parent.name if p.stem in ("best", "last") else p.stem, m, backend))
    loss_rows = [model_row(f"giga-tof ({loss} loss)", project.runs / d / "best.safetensors",
                           backend) for loss, d in LOSS_RUNS.items()
                 if (project.runs / d / "best.safetensors").is_file()]
    reference_pairs = [(r, restarted_row(r)) for r in rows if r.reference is not None]
    code = code_hash()
    res_n, res_e, fresh = {}, {}, False
    for row in rows + [p[1] for p in reference_pairs] + loss_rows:
        res_n[row.label], new_n = evaluate_row(project, row, test, code, refresh)
        res_e[row.label], new_e = evaluate_row(project, row, edge, code, refresh)
        fresh = fresh or new_n or new_e
    table2 = evaluate_table2(project, test, code, refresh)
    temporal = None
    whole = next((p for p in reference_pairs if p[0].label == TEMPORAL_MODEL), None)
    if whole:
        t_rows = list(whole) + temporal_ablation_rows(project)
        temporal = (t_rows, {r.label: evaluate_row(project, r, test, code, refresh,
                                                   max_frames=TEMPORAL_FRAMES)[0]
                             for r in t_rows})
    for f, why in prune_cache(project, code, unused=prune_unused):
        click.echo(f"removed {project.relative(f)} ({why})", err=True)
    if figures and (fresh or refresh or not (Path(figures) / "sparsification.png").is_file()):
        write_figures(figures, rows, test, res_n, res_e)
    out = Path(out) if out else project.root / "docs" / "RESULTS.md"
    text = write_report(out, project, rows, table2, loss_rows, res_n, res_e, test, edge,
                        backend, figures, report_command(test, edge, figures, backend,
                                                         extra_models), reference_pairs,
                        temporal)
    click.echo(text)


if __name__ == "__main__":
    cli()
