"""Speed and size of the synthetic generator at 320x240 (goals: >= 50 frames/s for
render + simulation + writing in one process, <= 1 MB a frame on disk).

Prints, per stage (run one after another in this thread), the median milliseconds per frame
(wall clock and process CPU time; the CPU time is the fairer number on a shared machine),
the end-to-end frames/s and CPU ms a frame of `write_sequence` (the renderer in this thread,
simulation + EXR writing in dataset.PIPELINE_THREADS worker threads), the bytes per frame,
the machine's load average, and what the CPU time means for an idle machine (one core:
1000 / CPU ms frames/s; the pipeline can use two). Also the precision of storing the noisy
I/Q as half: the noisy baseline's MAE with float32 I/Q and with half-rounded I/Q.
Writes bench/results/synth_speed.json.

    .venv/bin/python bench/synth_speed.py [--frames 100] [--size 320x240]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from giga_tof_train import baselines, metrics
from giga_tof_train.synth import dataset, tofsim
from giga_tof_train.synth.render import Renderer

from giga_tof_cl import tof


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--precision-frames", type=int, default=10,
                    help="frames for the half-vs-float32 I/Q check (0: skip)")
    args = ap.parse_args()
    w, h = dataset.parse_size(args.size)
    spec = dataset.SequenceSpec(width=w, height=h, frames=args.frames, seed=args.seed).resolved()
    scene, poses, intrinsics = dataset.plan_sequence(spec)
    preset = tof.get_preset(spec.preset)
    renderer = Renderer(intrinsics)
    renderer.set_scene(scene)
    load_before = os.getloadavg()

    stages = {k: ([], []) for k in ("render", "simulate", "write")}
    tmp = Path(tempfile.mkdtemp(prefix="synth_speed_"))

    def timed(name, fn, *a):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn(*a)
        stages[name][0].append(time.perf_counter() - w0)
        stages[name][1].append(time.process_time() - c0)
        return out

    dataset._keep_freed_memory()  # as write_sequence does
    previous = None
    for t, pose in enumerate(poses):
        geom = timed("render", renderer.render, pose, previous)  # with flow and occlusion
        rng = np.random.default_rng(t)
        iq, amp = timed("simulate", tofsim.simulate, geom, preset.frequencies_hz, preset.thetas,
                        spec.noise, rng)
        amp[~geom.valid] = 0
        frame = dataset.io.Frame(iq, preset.frequencies_hz, {  # the channels write_sequence writes
            "gt.depth": dataset.round_significand(np.where(geom.valid, geom.radial, 0),
                                                  dataset.DEPTH_SIGNIFICANT_BITS),
            "gt.amplitude": amp, "gt.flow.u": geom.flow[0], "gt.flow.v": geom.flow[1],
            "gt.occluded": geom.occluded.astype(np.float32)})
        timed("write", dataset.write_frame, tmp / "f.exr", frame)
        previous = geom

    out = tmp / "seq"
    w0, c0 = time.perf_counter(), time.process_time()
    dataset.write_sequence(out, spec, renderer=renderer)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    sizes = [p.stat().st_size for p in out.glob("*.exr")]

    precision = None
    if args.precision_frames:
        picks = list(range(0, args.frames, max(1, args.frames // args.precision_frames)))
        maes = {"float32": [], "half": []}
        for fr in dataset.generate_frames(spec, renderer=renderer, frames=picks):
            gt = fr.channels["gt.depth"]
            for name, iq in (("float32", fr.iq), ("half", fr.iq.astype(np.float16).astype(np.float32))):
                maes[name].append(metrics.frame_metrics(baselines.noisy_depth(iq, fr.frequencies_hz), gt)["MAE"])
        precision = {"frames": len(picks), "noisy_MAE_float32_iq": float(np.mean(maes["float32"])),
                     "noisy_MAE_half_iq": float(np.mean(maes["half"])),
                     "max_abs_change_per_frame": float(np.max(np.abs(np.subtract(maes["half"], maes["float32"]))))}
    renderer.close()
    shutil.rmtree(tmp)

    cpu_ms = 1e3 * cpu / args.frames
    result = {
        "size": [w, h], "frames": args.frames, "triangles": scene.triangle_count,
        "exr_compression": dataset.EXR_COMPRESSION, "pipeline_threads": dataset.PIPELINE_THREADS,
        "stages_ms_median": {k: {"wall": 1e3 * float(np.median(v[0])), "cpu": 1e3 * float(np.median(v[1]))}
                             for k, v in stages.items()},
        "synth_frames_per_s": args.frames / wall, "synth_cpu_ms_per_frame": cpu_ms,
        "idle_estimate_frames_per_s_one_core": 1e3 / cpu_ms,
        "bytes_per_frame": float(np.mean(sizes)), "half_iq_precision": precision,
        "loadavg_before_after": [load_before[0], os.getloadavg()[0]], "cpu_count": os.cpu_count(),
    }
    render_fps = 1.0 / np.median(stages["render"][0])
    result["synth_vs_render_only"] = result["synth_frames_per_s"] / render_fps
    for k, v in result["stages_ms_median"].items():
        print(f"{k:<9} {v['wall']:7.2f} ms wall {v['cpu']:7.2f} ms cpu (median per frame)")
    print(f"stages' CPU sum {sum(v['cpu'] for v in result['stages_ms_median'].values()):.1f} ms")
    print(f"synth end to end: {result['synth_frames_per_s']:.1f} frames/s "
          f"({cpu_ms:.1f} ms CPU a frame, all threads: {1e3 / cpu_ms:.0f} frames/s on one idle "
          f"core), {result['synth_vs_render_only']:.2f} x render-only speed; "
          f"{result['bytes_per_frame'] / 1e6:.3f} MB a frame ({dataset.EXR_COMPRESSION}); "
          f"load average {load_before[0]:.1f} -> {result['loadavg_before_after'][1]:.1f}")
    if precision:
        print(f"noisy MAE over {precision['frames']} frames: float32 I/Q {precision['noisy_MAE_float32_iq']:.5f} m, "
              f"half I/Q {precision['noisy_MAE_half_iq']:.5f} m "
              f"(largest per-frame change {precision['max_abs_change_per_frame']:.2e} m)")
    path = Path(__file__).parent / "results" / "synth_speed.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
