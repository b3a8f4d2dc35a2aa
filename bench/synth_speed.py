"""Speed and size of the synthetic generator at 320x240 (issue 5 targets: >= 50 frames/s for
render + simulation + writing in one process, <= 1 MB a frame on disk).

Prints, per stage, the median milliseconds per frame (wall clock and process CPU time; the
CPU time is the fairer number on a shared machine), the end-to-end frames/s of
`write_sequence`, the bytes per frame, the machine's load average, and the ratio of
end-to-end to render-only speed. Writes bench/results/synth_speed.json.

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
from giga_tof_train.synth import dataset, tofsim
from giga_tof_train.synth.render import Renderer

from giga_tof_cl import tof


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    w, h = dataset.parse_size(args.size)
    spec = dataset.SequenceSpec(width=w, height=h, frames=args.frames, seed=args.seed).resolved()
    scene, poses, intrinsics = dataset.plan_sequence(spec)
    preset = tof.get_preset(spec.preset)
    renderer = Renderer(intrinsics)
    renderer.set_scene(scene)
    load_before = os.getloadavg()

    stages = {k: ([], []) for k in ("render", "flow", "simulate", "write")}
    tmp = Path(tempfile.mkdtemp(prefix="synth_speed_"))
    previous = None
    frames = list(dataset.generate(spec, renderer=renderer, plan=(scene, poses, intrinsics)))[:1]
    for t, pose in enumerate(poses):
        def timed(name, fn, *a):
            w0, c0 = time.perf_counter(), time.process_time()
            out = fn(*a)
            stages[name][0].append(time.perf_counter() - w0)
            stages[name][1].append(time.process_time() - c0)
            return out

        geom = timed("render", renderer.render, pose)
        if previous is not None:
            timed("flow", tofsim.backward_flow, geom, previous, intrinsics)
        rng = np.random.default_rng(t)
        timed("simulate", tofsim.simulate, geom, preset.frequencies_hz, preset.thetas, spec.noise, rng)
        timed("write", dataset.write_frame, tmp / "f.exr", frames[0][1][False])
        previous = geom

    out = tmp / "seq"
    w0, c0 = time.perf_counter(), time.process_time()
    dataset.write_sequence(out, spec, renderer=renderer)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    sizes = [p.stat().st_size for p in out.glob("*.exr")]
    renderer.close()
    shutil.rmtree(tmp)

    result = {
        "size": [w, h], "frames": args.frames, "triangles": scene.triangle_count,
        "stages_ms_median": {k: {"wall": 1e3 * float(np.median(v[0])), "cpu": 1e3 * float(np.median(v[1]))}
                             for k, v in stages.items()},
        "synth_frames_per_s": args.frames / wall, "synth_cpu_ms_per_frame": 1e3 * cpu / args.frames,
        "bytes_per_frame": float(np.mean(sizes)),
        "loadavg_before_after": [load_before[0], os.getloadavg()[0]], "cpu_count": os.cpu_count(),
    }
    render_fps = 1.0 / np.median(stages["render"][0])
    result["synth_vs_render_only"] = result["synth_frames_per_s"] / render_fps
    for k, v in result["stages_ms_median"].items():
        print(f"{k:<9} {v['wall']:7.2f} ms wall {v['cpu']:7.2f} ms cpu (median per frame)")
    print(f"synth end to end: {result['synth_frames_per_s']:.1f} frames/s "
          f"({result['synth_cpu_ms_per_frame']:.1f} ms CPU a frame, all threads), "
          f"{result['synth_vs_render_only']:.2f} x render-only speed; "
          f"{result['bytes_per_frame'] / 1e6:.3f} MB a frame; load average {load_before[0]:.1f}")
    path = Path(__file__).parent / "results" / "synth_speed.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
