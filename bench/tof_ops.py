"""ToF kernels (kernels/tof.cl) at sensor sizes: device time per launch (profiling events,
median after warm-up) of the depth stage (hypotheses, KDE vote, confidence; giga-tof-st's
temporal confidence beside it) against the per-pixel unwrapping, and the numpy reference's
time in the same run.

    .venv/bin/python bench/tof_ops.py [--repeats 20]

Writes bench/results/tof_ops.json."""
from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np

from giga_tof_cl import depth, tof, tof_ops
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
    true_depth = rng.uniform(0.3, max_range, (h, w))
    iq = tof.depth_amplitude_to_frame_iq(true_depth, 1000.0, freqs)
    iq += rng.normal(0, 10, iq.shape).astype(np.float32)
    nf = len(freqs)
    g = tof_ops.DepthGeometry(h, w)
    iq_buf = rt.upload(np.concatenate([iq.reshape(-1), np.zeros(g.vw, np.float32)]))
    hyp_depth, hyp_residual = (rt.alloc(2 * g.padded_floats * 4, zero=True) for _ in range(2))
    amp, kde_depth, margin, residual = (rt.alloc(g.padded_floats * 4, zero=True) for _ in range(4))
    dep, conf, valid = (rt.alloc(g.output_floats * 4) for _ in range(3))
    usable = rt.upload(np.ones(h * w + g.vw, np.float32))
    calib = rt.upload(tof_ops.calibration_array(depth.DEFAULT_CALIBRATION))
    # the temporal confidence's planes: two states, a region motion of up to 8 px
    states = [rt.upload(rng.uniform(-4, 16, g.output_floats).astype(np.float32)) for _ in range(2)]
    regions = (-(-h // 64), -(-w // 64))
    motion = rt.upload(rng.uniform(-8, 8, (2, *regions)).astype(np.float32))
    row = {"preset": preset, "width": w, "height": h, "max_range_m": max_range,
           "candidates": plan.num_candidates, "device": rt.device.name.strip()}
    launches = {
        "phase_unwrap_iq": tof_ops.launch_phase_unwrap_iq(rt, iq_buf, usable, dep, conf, valid, plan, g),
        "unwrap_hypotheses": tof_ops.launch_unwrap_hypotheses(rt, iq_buf, usable, hyp_depth,
                                                              hyp_residual, amp, plan, g),
        "unwrap_kde": tof_ops.launch_unwrap_kde(rt, hyp_depth, hyp_residual, amp, kde_depth,
                                                margin, residual, g),
        "depth_confidence": tof_ops.launch_depth_confidence(
            rt, kde_depth, margin, residual, amp, calib, dep, conf, valid, 0.99, g),
        "temporal_confidence": tof_ops.launch_temporal_confidence(
            rt, conf, states[0], motion, states[1], dep, conf, valid, regions, 64.0,
            (depth.TEMPORAL_BETA, 0.98), 0.99, True, g),
        # in place; the last use of iq_buf
        "to_network": tof_ops.launch_to_network(rt, iq_buf, iq_buf, 0.002, "sqrt", nf, h, w),
    }
    for name, launch in launches.items():
        row[f"{name}_ms"], row[f"{name}_min_ms"] = device_ms(
            rt, lambda launch=launch: launch.enqueue(rt.queue), repeats)
    row["kde_stage_ms"] = sum(row[f"{k}_ms"] for k in
                              ("unwrap_hypotheses", "unwrap_kde", "depth_confidence"))
    row["kde_over_pixel"] = row["kde_stage_ms"] / row["phase_unwrap_iq_ms"]
    row["numpy_kde_stage_ms"] = host_ms(lambda: depth.trusted_depth(iq, freqs, depth.DepthSettings(
        max_range=max_range)), 2)
    for b in [iq_buf, usable, hyp_depth, hyp_residual, amp, kde_depth, margin, residual, dep, conf,
              valid, calib, *states, motion]:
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
              f"  kde stage {row['kde_stage_ms']:.3f} ms (hypotheses "
              f"{row['unwrap_hypotheses_ms']:.3f}, vote {row['unwrap_kde_ms']:.3f}, confidence "
              f"{row['depth_confidence_ms']:.3f}; min {row['unwrap_hypotheses_min_ms']:.3f} + "
              f"{row['unwrap_kde_min_ms']:.3f} + {row['depth_confidence_min_ms']:.3f})"
              f"  pixel {row['phase_unwrap_iq_ms']:.3f} (x{row['kde_over_pixel']:.1f})"
              f"  temporal confidence {row['temporal_confidence_ms']:.3f}"
              f"  to_network {row['to_network_ms']:.3f}"
              f"  numpy kde stage {row['numpy_kde_stage_ms']:.0f}")
    out_dir = Path(__file__).parent / "results"
    out_dir.mkdir(exist_ok=True)
    (out_dir / "tof_ops.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
