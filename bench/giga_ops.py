"""Device time of the GIGA-ToF kernels at H/8 (giga_tof_cl.giga_ops), from profiling events,
with the torch reference's mapped graph (giga_tof_train.graph.sparse_mapped_graph, 2 threads)
timed in the same run as a baseline.

    .venv/bin/python bench/giga_ops.py [--sizes 30x40,53x64] [--reps 25] [--no-torch]

Sizes are h x w at H/8 (30x40 = 240x320 input, 53x64 = 424x512). Prints medians in µs and
writes bench/results/giga_ops.json.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np

from giga_tof_cl import giga_ops, ops
from giga_tof_cl.runtime import Runtime

RESULTS = Path(__file__).parent / "results"


def device_us(rt, launches, reps: int) -> float:
    """Median device time of one op, its launches built once and enqueued every rep, from
    its first kernel's start to its last one's end (an op may be several kernels: a
    padding pass, then the main kernel)."""
    launches = launches if isinstance(launches, list) else [launches]

    def enqueue():
        events = [launch.enqueue(rt.queue) for launch in launches]
        events[-1].wait()
        return events

    enqueue()  # warm-up
    times = []
    for _ in range(reps):
        events = enqueue()
        times.append((events[-1].profile.end - events[0].profile.start) / 1e3)
    return statistics.median(times)


def torch_mapped_graph_us(a, wc, form, reps: int) -> float | None:
    try:
        import torch
        from giga_tof_train.graph import sparse_mapped_graph
    except ImportError:
        return None
    torch.set_num_threads(2)
    h, w = a.shape[1:]
    ta = torch.from_numpy(a)[None]
    tw = torch.from_numpy(wc).reshape(1, 2, 9, h, w)
    sparse_mapped_graph(ta, tw, form)
    times = []
    with torch.no_grad():
        for _ in range(reps):
            t0 = time.perf_counter()
            sparse_mapped_graph(ta, tw, form)
            times.append((time.perf_counter() - t0) * 1e6)
    return statistics.median(times)


def bench_size(rt, h: int, w: int, reps: int, torch_baseline: bool = True) -> dict:
    rng = np.random.default_rng(0)
    f32 = np.float32
    e3 = rt.upload(ops.to_blk(rng.standard_normal((64, h, w)).astype(f32)))
    r = rt.upload(ops.to_blk(rng.standard_normal((18, h, w)).astype(f32)))
    weight = rt.upload(giga_ops.project_weight(rng.standard_normal((64, 64)).astype(f32) / 8))
    bias = rt.upload(np.zeros(64, f32))
    la_w, la_b = rt.upload(rng.standard_normal(49).astype(f32) / 7), rt.upload(np.zeros(1, f32))
    q, k = rt.alloc(64 * h * w * 4), rt.alloc(64 * h * w * 4)
    attn, conf = rt.alloc(49 * h * w * 4), rt.alloc(h * w * 4)
    wc, mapped = rt.alloc(18 * h * w * 4), rt.alloc(18 * h * w * 4)
    k_padded = rt.alloc(giga_ops.attention_scratch_nbytes(h, w), zero=True)
    pe, qe = (rt.alloc(n, zero=True) for n in giga_ops.mapped_graph_scratch_nbytes(h, w))
    project_q = giga_ops.project(rt, e3, weight, bias, q, h, w)
    for launch in (project_q, giga_ops.project(rt, e3, weight, bias, k, h, w)):
        launch.enqueue(rt.queue)
    row = {
        "project": device_us(rt, project_q, reps),
        "attention": device_us(rt, giga_ops.attention(rt, q, k, k_padded, la_w, la_b, attn,
                                                      conf, h, w, True), reps),
        "reference_graph_softmax": device_us(
            rt, giga_ops.reference_graph_softmax(rt, r, wc, h, w), reps),
    }
    for form in giga_ops.FORMS:
        row[f"mapped_graph[{form}]"] = device_us(
            rt, giga_ops.mapped_graph(rt, attn, wc, pe, qe, mapped, h, w, form), reps)
    # a streaming giga-tof frame enqueues all of these once, project twice (q of frame t,
    # k of frame t kept as the next frame's reference); summed device times
    row["frame total[giga-tof]"] = (2 * row["project"] + row["reference_graph_softmax"]
                                    + row["attention"] + row["mapped_graph[giga-tof]"])
    a_np = rt.download(attn, (49, h, w)) - np.eye(49, dtype=f32)[24][:, None, None]
    torch_us = (torch_mapped_graph_us(a_np, rt.download(wc, (18, h, w)), "giga-tof", reps)
                if torch_baseline else None)
    if torch_us is not None:
        row["torch sparse_mapped_graph[giga-tof]"] = torch_us
    rt.release()
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="30x40,53x64", help="h x w at H/8, comma-separated")
    ap.add_argument("--reps", type=int, default=25)
    ap.add_argument("--no-torch", action="store_true", help="skip the torch baseline")
    args = ap.parse_args()
    rt = Runtime()
    results = {"device": rt.device.name.strip(), "local_size": giga_ops.VECTOR_LOCAL,
               "sizes": {}}
    for size in args.sizes.split(","):
        h, w = (int(v) for v in size.lower().split("x"))
        row = bench_size(rt, h, w, args.reps, not args.no_torch)
        results["sizes"][f"{h}x{w}"] = {"vector_width": giga_ops.giga_vector_width(w), **row}
        print(f"h x w = {h} x {w} (median µs over {args.reps})")
        for name, us in row.items():
            print(f"  {name:40s} {us:9.1f}")
        base = row.get("torch sparse_mapped_graph[giga-tof]")
        if base:
            print(f"  mapped_graph[giga-tof] / torch = {row['mapped_graph[giga-tof]'] / base:.3f}")
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "giga_ops.json").write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
