"""What the reference frame contributes to each shipped GIGA model, on one held-out sequence:
the network-space output with the previous frame (streaming), frame t-LAG or the frame
itself (restarted) as the reference, against the denoising change |out - in|; and the
per-frame time of a stream against one restarted before every frame, glrun beside them.

    .venv/bin/python bench/stream_reference.py [--data data/dvtof-test/test] [--sequence 0]
        [--models giga-tof-dvtof,giga-tof-paper-dvtof] [--lag 10] [--reps 2] [--device D]

Changes are mean |a - b| over every value of frames t >= LAG (so that every reference
exists) in network space, each frequency its own stream; their ratios to the denoising
change say how much of what the network does depends on the reference. Timing runs
Engine.denoise (sensor space, depth stage included), the streaming, restarted and glrun
engines interleaved frame by frame. Prints the ratios and writes
bench/results/stream_reference.json (docs/RESULTS.md quotes the rows whose model weights
are still the shipped ones).
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
from giga_tof_train.evaluation import read_sequence, sequence_folders
from giga_tof_train.results import weights_hash

from giga_tof_cl import Engine, tof
from giga_tof_cl.engine import sensor_input
from giga_tof_cl.modelfile import resolve_model

RESULTS = Path(__file__).parent / "results"
BASELINE = "glrun-dvtof"


def network_frames(engine, frames) -> list[np.ndarray]:
    space = engine.input_space
    return [tof.to_network(sensor_input(f)[0], space["scale"], space["companding"])
            for f in frames]


def output_changes(engine, x, lag: int) -> dict:
    """Mean |a - b| over frames t >= lag of the outputs with reference t-1 (streaming),
    t-lag and t (restarted), and of the denoising change."""
    engine.reset()
    streamed = [engine.denoise_iq(frame) for frame in x]
    own = [engine.denoise_pair(frame) for frame in x]
    lagged = {t: engine.denoise_pair(x[t], x[t - lag]) for t in range(lag, len(x))}

    def mean_change(a, b):
        return float(np.mean([np.abs(a[t] - b[t]).mean() for t in range(lag, len(x))]))

    change = {"denoising": mean_change(streamed, x),
              "previous_vs_self": mean_change(streamed, own),
              "lag_vs_self": mean_change(lagged, own),
              "previous_vs_lag": mean_change(streamed, lagged)}
    for key in ("previous_vs_self", "lag_vs_self", "previous_vs_lag"):
        change[f"{key}_over_denoising"] = change[key] / change["denoising"]
    return change


def stream_times(model, frames, device, reps: int) -> dict:
    """Median ms per frame of Engine.denoise: streaming, restarted before every frame, and
    glrun, interleaved frame by frame (the first frame of each pass is left out)."""
    engines = {"streaming": Engine(model, device), "restarted": Engine(model, device),
               "glrun": Engine(BASELINE, device)}
    times = {k: [] for k in engines}
    try:
        for e in engines.values():
            e.denoise(frames[0])          # builds programs and buffers
        for _ in range(reps):
            engines["streaming"].reset()
            for t, frame in enumerate(frames):
                for name, e in engines.items():
                    if name == "restarted":
                        e.reset()
                    start = time.perf_counter()
                    e.denoise(frame)
                    if t > 0:
                        times[name].append(time.perf_counter() - start)
    finally:
        for e in engines.values():
            e.close()
    ms = {k: 1e3 * statistics.median(v) for k, v in times.items()}
    return {"ms_streaming": ms["streaming"], "ms_restarted": ms["restarted"],
            "ms_glrun": ms["glrun"], "restarted_over_streaming": ms["restarted"] / ms["streaming"],
            "streaming_over_glrun": ms["streaming"] / ms["glrun"],
            "frames_timed": len(times["streaming"])}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/dvtof-test/test")
    ap.add_argument("--sequence", type=int, default=0, help="index of the sequence folder")
    ap.add_argument("--models", default="giga-tof-dvtof,giga-tof-paper-dvtof")
    ap.add_argument("--lag", type=int, default=10)
    ap.add_argument("--reps", type=int, default=2, help="timed passes over the sequence")
    ap.add_argument("--device", default=None)
    ap.add_argument("--out", default=str(RESULTS / "stream_reference.json"))
    args = ap.parse_args()
    folder = sequence_folders(args.data)[args.sequence]
    frames = list(read_sequence(folder).frames)
    if len(frames) <= args.lag:
        raise SystemExit(f"{folder}: {len(frames)} frames, more than --lag {args.lag} needed")
    rows = []
    for model in args.models.split(","):
        with Engine(model, args.device) as engine:
            device = engine.rt.device.name
            change = output_changes(engine, network_frames(engine, frames), args.lag)
        timing = stream_times(model, frames, args.device, args.reps)
        rows.append({"model": model, "weights_sha256": weights_hash(resolve_model(model)),
                     "data": str(folder), "frames": len(frames), "lag": args.lag,
                     "device": device, **{f"change_{k}": v for k, v in change.items()},
                     **timing})
        r = rows[-1]
        print(f"{model:22s} |out-in| {r['change_denoising']:.5f}  "
              f"ref t-1 vs t {r['change_previous_vs_self']:.6f} "
              f"({r['change_previous_vs_self_over_denoising']:.4f} x |out-in|)  "
              f"ref t-{args.lag} vs t {r['change_lag_vs_self']:.6f} "
              f"({r['change_lag_vs_self_over_denoising']:.4f})", flush=True)
        print(f"{'':22s} ms/frame streaming {r['ms_streaming']:.1f}, restarted "
              f"{r['ms_restarted']:.1f} (x {r['restarted_over_streaming']:.2f}), glrun "
              f"{r['ms_glrun']:.1f} (streaming x glrun {r['streaming_over_glrun']:.2f})",
              flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"rows": rows}, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
