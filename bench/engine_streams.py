"""Engine per-frame time of giga-tof, giga-tof-paper and giga-tof-st streams against glrun,
interleaved in one process (glrun, giga-tof, giga-tof-paper, giga-tof-st, glrun, ...), same
random-init weights and input stream as bench/engine_vs_torch.py, or (--shipped) the shipped
models (glrun-dvtof, ...) (the goals: giga-tof <= 1.2 x glrun, giga-tof-st <= 1.5 x glrun).

    .venv/bin/python bench/engine_streams.py [--sizes 320x240,512x424] [--reps 15] [--shipped]

Prints median and minimum ms per frame and the ratios to glrun and writes
bench/results/engine_streams.json (device memory per engine: bench/engine_vs_torch.py).
"""
from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from engine_vs_torch import model_file, stream

from giga_tof_cl import Engine

RESULTS = Path(__file__).parent / "results"
ARCHS = ("glrun", "giga-tof", "giga-tof-paper", "giga-tof-st")


def bench_size(h, w, reps, folder, device, shipped=False):
    engines = {a: Engine(f"{a}-dvtof" if shipped else model_file(a, folder)[0], device=device)
               for a in ARCHS}
    frames = stream(h, w, 4)
    for e in engines.values():
        for i in range(3):
            e.denoise_iq(frames[i])
    times = {a: [] for a in ARCHS}
    for r in range(reps):
        for a, e in engines.items():
            time.sleep(0.02)
            t0 = time.perf_counter()
            e.denoise_iq(frames[r % 4])
            times[a].append(time.perf_counter() - t0)
    for e in engines.values():
        e.close()
    g_med, g_min = statistics.median(times["glrun"]), min(times["glrun"])
    return [{"arch": a, "size": f"{w}x{h}", "ms": 1e3 * statistics.median(t),
             "min_ms": 1e3 * min(t), "ratio_to_glrun": statistics.median(t) / g_med,
             "min_ratio_to_glrun": min(t) / g_min, "reps": reps, "shipped": shipped}
            for a, t in times.items()]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="320x240,512x424")
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--device", default=None)
    ap.add_argument("--shipped", action="store_true",
                    help="the shipped models (ARCH-dvtof) instead of random weights")
    ap.add_argument("--out", default=str(RESULTS / "engine_streams.json"))
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes.split(","):
            w, h = (int(v) for v in size.split("x"))
            found = bench_size(h, w, args.reps, Path(tmp), args.device, args.shipped)
            for r in found:
                print(f"{r['arch']:15s} {r['size']:>8s}  {r['ms']:7.2f} ms/frame (min {r['min_ms']:6.2f})"
                      f"  x glrun {r['ratio_to_glrun']:.2f} (min {r['min_ratio_to_glrun']:.2f})",
                      flush=True)
            rows += found
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"rows": rows}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
