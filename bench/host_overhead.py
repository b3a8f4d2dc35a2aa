"""The engine's host overhead per frame: wall time of `Engine.denoise_iq` minus the device
time of its kernels (profiling events, as `giga-tof profile` counts it), split into the
head (call to the first kernel's start: checks, upload, first launch), the gaps between
kernels and the tail (last kernel's end to the return: download, wake-up; head and tail
"n/a" where the device's timestamps are on another clock than the host's). Medians and
minima over frames, a 20 ms sleep before each (as the other benches); the models are
sampled round robin, each its own engine.

    .venv/bin/python bench/host_overhead.py [--models glrun-dvtof,giga-tof-dvtof]
        [--size 320x240] [--frames 40] [--device D] [--out F]

To compare two versions of the code, run it from a checkout of each, alternating
processes (bench/README.md). Writes bench/results/host_overhead.json.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np

from giga_tof_cl import Engine

RESULTS = Path(__file__).parent / "results"
PARTS = ("wall", "device", "host", "head", "gaps", "tail")


def now_ns() -> int:
    # PoCL's event timestamps count CLOCK_MONOTONIC_RAW (perf_counter's clock is offset)
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC_RAW)


def frame_parts(engine, x) -> dict:
    rt = engine.rt
    rt.trace = []
    t0 = now_ns()
    engine.denoise_iq(x)
    t1 = now_ns()
    events = [(e.profile.start, e.profile.end) for _, e, _ in rt.trace]
    rt.trace = None
    device = sum(end - start for start, end in events)
    gaps = sum(events[k + 1][0] - events[k][1] for k in range(len(events) - 1))
    return {"wall": t1 - t0, "device": device, "host": t1 - t0 - device, "gaps": gaps,
            "head": events[0][0] - t0, "tail": t1 - events[-1][1], "launches": len(events)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="glrun-dvtof,giga-tof-dvtof")
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--device", default=None)
    ap.add_argument("--out", default=str(RESULTS / "host_overhead.json"))
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.lower().split("x"))
    rng = np.random.default_rng(0)
    frames = [(0.3 * rng.standard_normal((2, h, w))).astype(np.float32) for _ in range(4)]
    engines = {m: Engine(m, device=args.device) for m in args.models.split(",")}
    for engine in engines.values():
        for x in frames[:3]:
            engine.denoise_iq(x)
    samples = {m: [] for m in engines}
    load = [os.getloadavg()[0]]
    for i in range(args.frames):
        for m, engine in engines.items():
            time.sleep(0.02)
            samples[m].append(frame_parts(engine, frames[i % 4]))
    load.append(os.getloadavg()[0])
    rows = []
    for m, parts in samples.items():
        row = {"model": m, "size": args.size, "frames": args.frames,
               "launches": parts[0]["launches"]}
        # head and tail need the device's timestamps on the host's clock; where they are not
        # (Intel's CPU runtime counts from another origin) one of the two comes out negative
        shown = [p for p in PARTS if p not in ("head", "tail")
                 or all(s["head"] >= 0 and s["tail"] >= 0 for s in parts)]
        row.update({f"{p}_ms": statistics.median(s[p] for s in parts) / 1e6 for p in shown})
        # the least a frame took: load only ever adds (on a busy machine the closer figure)
        row.update({f"{p}_min_ms": min(s[p] for s in parts) / 1e6 for p in shown})
        rows.append(row)
        print(f"{m:22s} {args.size} launches {row['launches']:2d}  " + "  ".join(
            f"{p} {row[p + '_ms']:.2f}" if p in shown else f"{p} n/a" for p in PARTS)
            + " ms (medians); host min " f"{row['host_min_ms']:.2f}", flush=True)
        engines[m].close()
    print(f"load average {load[0]:.2f} -> {load[1]:.2f}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"load_average": load, "rows": rows}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
