"""Evaluation of depth methods on synthetic sequences: the library behind `giga-tof eval`,
`giga-tof demo` and docs/RESULTS.md (giga_tof_train.results). numpy, torch-free (the torch
backend imports torch only when asked for).

A method turns a sensor-space Frame into a dict with "depth" (m), "valid" (bool, (H, W))
and "confidence" ((H, W), higher = more trusted, or None: its pixels rank by the mask
alone): the keys of Engine.denoise, of the torch reference (TorchEngine.denoise) and of
the baselines (giga_tof_train.baselines).

`evaluate` runs every method on every frame of every sequence and reports per method:
- the release columns (metrics.py: per frame, then averaged over frames) of the depth
  the method delivers (0 where it marks a pixel invalid): MAE, RMSE, AbsRel, delta1, TEPE
  and TEPE_nocc beside them, and TEPE_valid (TEPE where the method delivers depth in both
  frames: metrics.py);
- the equal-coverage columns (metrics.CoveragePool: pixels pooled over every evaluated
  frame): coverage, outliers, MAE_at_95, MAE_valid, RMSE_valid and the sparsification
  curve;
- TEPE at equal coverage (metrics.TepeCoveragePool): TEPE_at_97 and TEPE_at_96, the
  release TEPE with the method's validity threshold raised until it keeps 97 % / 96 % of
  the gt-valid pixels of every evaluated frame (None for a method that covers less);
- TEPE_by_flow (metrics.FlowPool): TEPE pooled over the pixels of every evaluated frame,
  in thirds of the scored pixels by ground-truth motion |flow| (slow, medium, fast);
- ms_per_frame: the median time per frame of the method alone (no file reading).

The reference frame of the GIGA methods (`reference`): "previous" streams, each frame
against the previous one (the Engine's streams, MODEL.md §6); "self" restarts the stream
before every frame, so that every frame is its own reference: the ablation that measures
what the previous frame contributes. glrun and the baselines have no reference (None).
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from giga_tof_train import metrics

from giga_tof_cl.errors import InputError

BASELINE_METHODS = ("noisy", "bilateral")
GIGA_METHODS = ("giga-tof", "giga-tof-paper", "giga-tof-st")
MODEL_METHODS = ("glrun", *GIGA_METHODS)
METHODS = BASELINE_METHODS + MODEL_METHODS
DEFAULT_MODELS = {"glrun": "glrun-dvtof", "giga-tof": "giga-tof-dvtof",
                  "giga-tof-paper": "giga-tof-paper-dvtof", "giga-tof-st": "giga-tof-st-dvtof"}
BACKENDS = ("opencl", "torch")
REFERENCES = ("previous", "self")
DEFAULT_REFERENCE = "previous"
RELEASE_METRICS = ("MAE", "RMSE", "AbsRel", "delta1", "TEPE")
# The keys of every row, in order (`eval --json`, the demo's metrics.json, the report's cache).
JSON_KEYS = ("method", "model", "reference", "sensor", "frames", *RELEASE_METRICS, "TEPE_nocc", "TEPE_valid",
             *metrics.COVERAGE_METRICS, "sparsification", *metrics.TEPE_COVERAGE_METRICS,
             "TEPE_by_flow", "ms_per_frame")


def _nothing() -> None:
    return None


@dataclass
class Method:
    """A named depth method: predict(frame) -> dict(depth, valid, confidence); reset()
    starts a new stream (called before every sequence); close() frees what it holds.
    `model`: the model file or shipped name it runs (None for a baseline); `reference`:
    a GIGA method's reference frame (REFERENCES), None for a method without one."""
    name: str
    predict: Callable
    model: str | None = None
    reset: Callable[[], None] = _nothing
    close: Callable[[], None] = _nothing
    reference: str | None = None


def baseline_method(name: str, max_range=None) -> Method:
    """A baseline decoding within sensors.decode_range(frame frequencies, max_range)."""
    from giga_tof_train import baselines

    method = baselines.BASELINES[name]
    return Method(name, lambda frame: method(frame.iq, frame.frequencies_hz,
                                             max_range=max_range))


def engine_options(**options) -> dict:
    """The Engine keyword options that were given (None: leave the engine's default)."""
    return {k: v for k, v in options.items() if v is not None}


def open_engine(model, device=None, backend: str = "opencl", engine_options=None):
    """The OpenCL Engine of a model, or its torch reference (backend "torch", on the CPU);
    `engine_options` (a dict) go to the constructor as keyword arguments."""
    options = dict(engine_options or {})
    if backend == "torch":
        if device is not None:
            raise InputError(f"device {device} selects an OpenCL device, but the torch "
                             f"backend runs the torch reference on the CPU: drop one of them")
        from giga_tof_train.torch_engine import TorchEngine

        return TorchEngine(model, **options)
    if backend != "opencl":
        raise InputError(f"unknown backend {backend!r}: one of {', '.join(BACKENDS)}")
    from giga_tof_cl.engine import Engine

    return Engine(model, device, **options)


def check_reference(reference: str) -> str:
    if reference not in REFERENCES:
        raise InputError(f"unknown reference {reference!r}: one of {', '.join(REFERENCES)}")
    return reference


def restarted(engine, denoise) -> Callable:
    """predict(frame) of an engine whose stream restarts before every frame: each frame is
    its own reference."""
    def predict(frame):
        engine.reset()
        return denoise(frame)
    return predict


def engine_method(name: str, engine, model=None, reference: str = DEFAULT_REFERENCE,
                  max_range=None) -> Method:
    """A Method running an Engine (or TorchEngine) that the Method then owns, decoding
    within sensors.decode_range(frame frequencies, max_range); `reference` (REFERENCES)
    applies to a GIGA engine and is None for any other."""
    from giga_tof_cl.sensors import denoise_within_range

    check_reference(reference)
    model = None if model is None else str(model)

    def denoise(frame):
        return denoise_within_range(engine, frame, max_range)

    if engine.architecture not in GIGA_METHODS:
        return Method(name, denoise, model, engine.reset, engine.close)
    predict = restarted(engine, denoise) if reference == "self" else denoise
    return Method(name, predict, model, engine.reset, engine.close, reference)


def model_method(method: str, model=None, device=None, backend: str = "opencl",
                 engine_options=None, reference: str = DEFAULT_REFERENCE,
                 max_range=None) -> Method:
    """A model method (glrun, giga-tof, giga-tof-paper) on `model` (default: the shipped
    DEFAULT_MODELS[method]); InputError when the file holds another architecture.
    `reference`: the GIGA methods' reference frame (module docstring; glrun has none)."""
    check_reference(reference)
    model = DEFAULT_MODELS[method] if model is None else model
    engine = open_engine(model, device, backend, engine_options)
    if engine.architecture != method:
        engine.close()
        raise InputError(f"model {model} is a {engine.architecture} model, not {method}")
    return engine_method(method, engine, model, reference, max_range)


def open_method(method: str, model=None, device=None, backend: str = "opencl",
                engine_options=None, reference: str = DEFAULT_REFERENCE,
                max_range=None) -> Method:
    """A method by name; `max_range`: the sensor's decode range (None: the frames'
    frequencies' default, giga_tof_cl.sensors.decode_range)."""
    check_reference(reference)
    if method in BASELINE_METHODS:
        if model is not None:
            raise InputError(f"{method} is a baseline and runs no model (got model {model})")
        return baseline_method(method, max_range)
    if method in MODEL_METHODS:
        return model_method(method, model, device, backend, engine_options, reference,
                            max_range)
    raise InputError(f"unknown method {method!r}: one of {', '.join(METHODS)}")


def open_methods(names, model=None, device=None, backend: str = "opencl",
                 engine_options=None, reference: str = DEFAULT_REFERENCE,
                 max_range=None) -> list[Method]:
    """Methods by name (duplicates dropped; none: the baselines). `model` replaces the
    default model of the one model method among them (InputError when there is not
    exactly one); device, backend and engine_options apply to every model method,
    `reference` to every GIGA method, `max_range` (open_method) to every method."""
    names = tuple(dict.fromkeys(names or BASELINE_METHODS))
    model_names = [m for m in names if m in MODEL_METHODS]
    if model is not None and len(model_names) != 1:
        raise InputError(f"a model ({model}) needs exactly one model method among the "
                         f"methods ({', '.join(MODEL_METHODS)}); got {len(model_names)}")
    opened = []
    try:
        for name in names:
            opened.append(open_method(name, model if name in MODEL_METHODS else None, device,
                                      backend, engine_options, reference, max_range))
    except BaseException:
        for method in opened:
            method.close()
        raise
    return opened


# ----------------------------------------------------------------------------- sequences
@dataclass
class Sequence:
    """A named sequence of frames with ground truth (gt.depth; gt.flow.u/v and gt.occluded
    for TEPE), e.g. read lazily from a folder or generated in memory."""
    name: str
    frames: Iterable


def sequence_folders(data) -> list[Path]:
    """The sequence folders of DATA: one sequence folder or a split folder (not the root
    of a dataset, whose splits must not be mixed)."""
    from giga_tof_train.synth.dataset import DATASET_MANIFEST, find_sequences

    data = Path(data)
    if (data / DATASET_MANIFEST).is_file():
        raise InputError(f"{data} is a dataset root: pass one split, e.g. {data / 'test'} or "
                         f"{data / 'test-edge'}")
    return find_sequences(data)


def read_sequence(folder, max_frames: int | None = None, frequencies_hz=None) -> Sequence:
    """A sequence folder's first `max_frames` frames (all by default), read one at a time;
    `frequencies_hz` (a sensor's) for frames that store none, checked against those that
    do (giga_tof_cl.sensors.frame_frequencies)."""
    from giga_tof_train.synth.dataset import load_sequence, read_manifest

    folder = Path(folder)
    count = len(read_manifest(folder)["frames"])
    if max_frames is not None:
        count = min(count, max_frames)
    return Sequence(folder.name, _Reread(lambda t: load_sequence(folder, [t], frequencies_hz)[0][0],
                                         count))


class _Reread:
    """Frames read one at a time, afresh on every iteration (warm_up reads the first)."""

    def __init__(self, read, count: int):
        self.read, self.count = read, count

    def __iter__(self):
        return (self.read(t) for t in range(self.count))


def warm_up(methods, sequences) -> None:
    """Run every method once on the first frame of the first sequence (of re-readable
    frames, as read_sequences gives), then reset it: its kernels are built before a
    progress bar starts, and the first frame's time is the steady one."""
    first = next(iter(sequences[0].frames), None) if sequences else None
    if first is None:
        return
    for m in methods:
        m.predict(first)
        m.reset()


def read_pairs_sequence(folder, max_frames: int | None = None, frequencies_hz=None,
                        max_range=None, fmt=None) -> Sequence:
    """A pairs folder (giga_tof_cl.groundtruth: the user's noisy frames and their ground
    truth) as a Sequence, read one frame at a time; no flow, so no TEPE."""
    from giga_tof_cl import groundtruth

    files = groundtruth.pair_files(folder, fmt)[:max_frames]
    return Sequence(Path(folder).name, _Reread(
        lambda t: groundtruth.read_pair(*files[t], frequencies_hz, max_range, fmt), len(files)))


def read_sequences(data, max_frames: int | None = None, frequencies_hz=None,
                   max_range=None, fmt=None) -> list[Sequence]:
    """The Sequences of DATA: its pairs folders (read_pairs_sequence; `fmt`: their noisy
    frames' format), else its synthetic sequences (sequence_folders); `max_range`: the
    sensor's, for ground truth decoded from I/Q."""
    from giga_tof_cl import groundtruth

    if max_frames is not None and max_frames < 2:
        raise InputError(f"at most {max_frames} frames per sequence: at least 2 are needed "
                         f"(TEPE needs a predecessor)")
    pairs = groundtruth.pairs_folders(data, fmt)
    if pairs:
        return [read_pairs_sequence(p, max_frames, frequencies_hz, max_range, fmt)
                for p in pairs]
    return [read_sequence(folder, max_frames, frequencies_hz) for folder in sequence_folders(data)]


def ground_truth(frame, where: str):
    """(gt depth, flow (2, H, W) or None, occluded (H, W) bool or None) of a frame."""
    channels = frame.channels
    if "gt.depth" not in channels:
        raise InputError(f"{where}: no ground truth (channel gt.depth): evaluate synthetic "
                         f"sequences (giga-tof synth / synth-dataset)")
    flow = occluded = None
    if "gt.flow.u" in channels and "gt.flow.v" in channels:
        flow = np.stack([channels["gt.flow.u"], channels["gt.flow.v"]])
    if "gt.occluded" in channels:
        occluded = channels["gt.occluded"] > 0.5
    return channels["gt.depth"], flow, occluded


# ----------------------------------------------------------------------------- evaluate
@dataclass
class FirstSequence:
    """The first sequence's ground truth and each method's delivered depth, (T, H, W)."""
    name: str
    gt: np.ndarray
    depth: dict


@dataclass
class Evaluation:
    rows: list          # one dict per method, keys JSON_KEYS
    first: FirstSequence | None = None


class _Scores:
    """What evaluate accumulates for one method."""

    def __init__(self):
        self.frame_rows = []
        self.pool = metrics.CoveragePool()
        self.tepe_pool = metrics.TepeCoveragePool()
        self.flow_pool = metrics.FlowPool()
        self.seconds = []
        self.previous = None    # the delivered depth of the previous frame


def evaluate(data, methods, *, max_frames: int | None = None, keep_first: bool = False,
             on_frame=None, progress=None, sensor: str | None = None) -> Evaluation:
    """Run `methods` on every frame of `data` and score them (module docstring).

    data: a sequence folder or a split folder (read from disk; at most `max_frames` frames
      per sequence), or an iterable of Sequence (e.g. generated in memory);
    methods: Method objects (the caller closes them) or method names (opened with their
      default models, closed here);
    keep_first: keep the first sequence's ground truth and delivered depths
      (Evaluation.first, for `write_figures`);
    on_frame(sequence_index, t, frame, outputs): called after every frame, `outputs` the
      method name -> predict() dict of that frame;
    progress(n): called with 1 after every sequence;
    sensor: the name of the sensor profile the frames were read with, recorded in every
      row (None: the frames' own frequencies).
    """
    sequences = read_sequences(data, max_frames) if isinstance(data, (str, Path)) else data
    opened = []
    try:
        chosen = []
        for m in methods:
            if isinstance(m, str):
                opened.append(open_method(m))
                chosen.append(opened[-1])
            else:
                chosen.append(m)
        names = [m.name for m in chosen]
        if len(set(names)) != len(names):
            raise InputError(f"method names must differ: {', '.join(names)}")
        scores = {m.name: _Scores() for m in chosen}
        first = None
        for s_index, sequence in enumerate(sequences):
            keep = keep_first and s_index == 0
            kept_gt, kept_depth = [], {m.name: [] for m in chosen}
            for m in chosen:
                m.reset()
                scores[m.name].previous = None
            gt_previous = None
            for t, frame in enumerate(sequence.frames):
                gt, flow, occluded = ground_truth(frame, f"{sequence.name} frame {t}")
                outputs = {}
                for m in chosen:
                    s = scores[m.name]
                    start = time.perf_counter()
                    out = m.predict(frame)
                    s.seconds.append(time.perf_counter() - start)
                    depth = metrics.delivered_depth(out["depth"], out["valid"])
                    s.frame_rows.append(metrics.frame_row(depth, gt, s.previous, gt_previous,
                                                          flow, occluded))
                    s.pool.add(out["depth"], out["valid"], gt, out.get("confidence"))
                    s.tepe_pool.add(out["depth"], out["valid"], gt, out.get("confidence"),
                                    flow if s.previous is not None else None)
                    if s.previous is not None and flow is not None:
                        s.flow_pool.add(s.previous, depth, gt_previous, gt, flow)
                    s.previous = depth
                    outputs[m.name] = out
                    if keep:
                        kept_depth[m.name].append(depth)
                if keep:
                    kept_gt.append(np.asarray(gt, np.float32))
                gt_previous = gt
                if on_frame is not None:
                    on_frame(s_index, t, frame, outputs)
            if keep and kept_gt:
                first = FirstSequence(sequence.name, np.stack(kept_gt),
                                      {k: np.stack(v) for k, v in kept_depth.items()})
            if progress is not None:
                progress(1)
    finally:
        for m in opened:
            m.close()
    rows = []
    for m in chosen:
        s = scores[m.name]
        average = metrics.average(s.frame_rows)
        rows.append({"method": m.name, "model": m.model, "reference": m.reference,
                     "sensor": sensor, "frames": len(s.frame_rows),
                     **{k: average[k] for k in (*RELEASE_METRICS, "TEPE_nocc", "TEPE_valid")},
                     **s.pool.result(), **s.tepe_pool.result(),
                     "TEPE_by_flow": s.flow_pool.result(),
                     "ms_per_frame": float(np.median(s.seconds) * 1000) if s.seconds else None})
    return Evaluation(rows, first)


# ----------------------------------------------------------------------------- reports
def _number(value, digits=4) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.{digits}f}"


def _percent(value, digits=2) -> str:
    return "-" if value is None else f"{100 * value:.{digits}f}%"


# (heading, width, cell) of the terminal table
_COLUMNS = (
    ("method", -14, lambda r: r["method"]),    # at least: format_table widens it
    ("frames", 7, lambda r: str(r["frames"])),
    ("MAE", 8, lambda r: _number(r["MAE"])),
    ("RMSE", 8, lambda r: _number(r["RMSE"])),
    ("AbsRel", 8, lambda r: _number(r["AbsRel"])),
    ("delta1", 8, lambda r: _number(r["delta1"])),
    ("TEPE", 8, lambda r: _number(r["TEPE"])),
    ("TEPE_nocc", 10, lambda r: _number(r["TEPE_nocc"])),
    ("TEPE_valid", 11, lambda r: _number(r.get("TEPE_valid"))),
    ("coverage", 9, lambda r: _percent(r["coverage"])),
    ("outliers", 9, lambda r: _percent(r["outliers"], 3)),
    ("MAE@95", 8, lambda r: _number(r["MAE_at_95"])),
    *((f"TEPE@{round(100 * c)}", 8, lambda r, k=key: _number(r.get(k)))
      for c, key in zip(metrics.TEPE_COVERAGES, metrics.TEPE_COVERAGE_METRICS)),
    ("MAE_valid", 10, lambda r: _number(r["MAE_valid"])),
    ("RMSE_valid", 11, lambda r: _number(r["RMSE_valid"])),
    ("ms/frame", 9, lambda r: _number(r["ms_per_frame"], 1)),
    ("model", -1, lambda r: r["model"] or "-"),
)


def format_table(rows) -> str:
    """The rows as a fixed-width text table (one line per method); '-': no value."""
    name_width = max([-_COLUMNS[0][1]] + [len(r["method"]) for r in rows])
    widths = [-name_width] + [w for _, w, _ in _COLUMNS[1:]]

    def line(cells):     # right-aligned numbers; a left-aligned column starts 2 apart
        return "".join(f"  {c:<{-w}}" if w < 0 else f"{c:>{w}}"
                       for c, w in zip(cells, widths)).strip()

    head = line([h for h, _, _ in _COLUMNS])
    return "\n".join([head] + [line([cell(r) for _, _, cell in _COLUMNS]) for r in rows])


def markdown_table(rows) -> str:
    """The rows as a Markdown table (release and equal-coverage columns)."""
    lines = [("| method | MAE (m) | RMSE (m) | AbsRel | delta1 | TEPE (m) | TEPE valid (m) "
              "| coverage | outliers | MAE@95 (m) | MAE valid (m) | RMSE valid (m) | ms/frame |"),
             "|---|" + "---:|" * 12]
    for r in rows:
        lines.append(f"| {r['method']} | " + " | ".join(
            [_number(r[k]) for k in RELEASE_METRICS] + [_number(r.get("TEPE_valid")),
                                                        _percent(r["coverage"]),
             _percent(r["outliers"], 3)] + [_number(r[k]) for k in ("MAE_at_95", "MAE_valid",
                                                                    "RMSE_valid")]
            + [_number(r["ms_per_frame"], 1)]) + " |")
    return "\n".join(lines)


def write_sequence_figures(folder, first: FirstSequence) -> list:
    """PNGs in `folder` of a kept sequence (evaluate(keep_first=True)): its middle frame's
    depth and error maps of every method (paper Fig. 4 layout) and its x-t slice along the
    middle row (paper Fig. 6). Returns the paths written."""
    from giga_tof_train import figures

    folder = Path(folder)
    t, row = len(first.gt) // 2, first.gt.shape[1] // 2
    frame_png = folder / f"{first.name}_frame{t:05d}.png"
    figures.depth_error_figure(first.gt[t], {m: d[t] for m, d in first.depth.items()},
                               frame_png, title=f"{first.name} frame {t}")
    slice_png = folder / f"{first.name}_xt_row{row}.png"
    figures.xt_slice_figure(first.gt, first.depth, row, slice_png,
                            title=f"{first.name}: x-t slice at row {row}")
    return [frame_png, slice_png]


def write_figures(folder, evaluation: Evaluation) -> list:
    """The figures of `write_sequence_figures` (when the evaluation kept its first
    sequence) and sparsification.png: MAE against coverage of every row. Returns the
    paths written."""
    from giga_tof_train import figures

    paths = [] if evaluation.first is None else write_sequence_figures(folder, evaluation.first)
    paths.append(Path(folder) / "sparsification.png")
    figures.sparsification_figure({"": {r["method"]: r["sparsification"]
                                        for r in evaluation.rows}}, paths[-1])
    return paths
