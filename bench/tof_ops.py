"""ToF kernels (kernels/tof.cl) at sensor sizes: device time per launch (profiling events,
median after warm-up) and the numpy reference's time in the same run.

    .venv/bin/python bench/tof_ops.py [--repeats 20]

Writes bench/results/tof_ops.json."""
from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np

from giga_tof_cl import tof, tof_ops
from giga_tof_cl.runtime import Runtime

CASES = [("dvtof", 320, 240, 10.0), ("dvtof", 512, 424, 10.0),
         ("kinect-v2", 512, 424, tof.unambiguous_range(tof.PRESETS["kinect-v2"].frequencies_hz))]


def device_ms(rt, launch, repeats):
    for _ in range(3):
        launch().wait()
    times = []
    for _ in range(repeats):
        ev = launch()
        ev.wait()
        times.append((ev.profile.end - ev.profile.start) * 1e-6)
    # the minimum too: on a shared 2-core machine the median mostly measures the neighbours
    return statistics.median(times), min(times)


def host_ms(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def bench_case(rt, rng, preset, w, h, max_range, repeats):
    freqs = tof.PRESETS[preset].frequencies_hz
    plan = tof.unwrap_plan(freqs, max_range)
    depth = rng.uniform(0.3, max_range, (h, w))
    iq = np.stack([np.stack(tof.depth_amplitude_to_iq(depth, 1000.0, f)) for f in freqs])
    iq += rng.normal(0, 10, iq.shape).astype(np.float32)
    nf = len(freqs)
    iq_buf = rt.upload(iq)
    phase, amp, dep = (rt.alloc(iq.nbytes // 2) for _ in range(3))
    out = [rt.alloc(h * w * 4) for _ in range(3)]
    tof_ops.enqueue_iq_to_phase_depth_amplitude(rt, iq_buf, phase, dep, amp, freqs, h, w).wait()
    row = {"preset": preset, "width": w, "height": h, "max_range_m": max_range,
           "candidates": plan.num_candidates, "device": rt.device.name.strip()}
    launches = {
        "unwrap": lambda: tof_ops.enqueue_unwrap(rt, phase, amp, *out, plan, h, w),
        "unwrap_iq": lambda: tof_ops.enqueue_unwrap_iq(rt, iq_buf, *out, plan, h, w),
        "iq_to_phase_depth_amplitude": lambda: tof_ops.enqueue_iq_to_phase_depth_amplitude(
            rt, iq_buf, phase, dep, amp, freqs, h, w),
        # in place; the last use of iq_buf
        "to_network": lambda: tof_ops.enqueue_to_network(rt, iq_buf, iq_buf, 0.002, "sqrt", nf,
                                                         h, w),
    }
    for name, launch in launches.items():
        row[f"{name}_ms"], row[f"{name}_min_ms"] = device_ms(rt, launch, repeats)
    ph_np, amp_np = rt.download(phase, (nf, h, w)), rt.download(amp, (nf, h, w))
    row["numpy_unwrap_ms"] = host_ms(
        lambda: tof.unwrap(ph_np, amp_np, freqs, max_range=max_range), 3)
    row["numpy_over_kernel"] = row["numpy_unwrap_ms"] / row["unwrap_ms"]
    for b in [iq_buf, phase, amp, dep, *out]:
        rt.free(b)
    return row


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    rt = Runtime()
    rng = np.random.default_rng(0)
    results = []
    for preset, w, h, max_range in CASES:
        row = bench_case(rt, rng, preset, w, h, max_range, args.repeats)
        results.append(row)
        print(f"{preset:10s} {w}x{h} K={row['candidates']:2d}"
              f"  unwrap {row['unwrap_ms']:.3f} ms (min {row['unwrap_min_ms']:.3f})"
              f"  unwrap_iq {row['unwrap_iq_ms']:.3f} (min {row['unwrap_iq_min_ms']:.3f})"
              f"  iq->phase {row['iq_to_phase_depth_amplitude_ms']:.3f}"
              f"  to_network {row['to_network_ms']:.3f}"
              f"  numpy unwrap {row['numpy_unwrap_ms']:.1f} (x{row['numpy_over_kernel']:.1f})")
    out_dir = Path(__file__).parent / "results"
    out_dir.mkdir(exist_ok=True)
    (out_dir / "tof_ops.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
