"""Per-layer GFLOP/s of the engine's conv kernel (kernels/conv.cl: 3x3 conv + bias +
LeakyReLU, BLK layout) against torch.nn.functional.conv2d (+ leaky_relu) on the same
shapes, interleaved in one process (A B A B ...), torch on 2 threads.

    .venv/bin/python bench/conv_gflops.py [--size 320x240] [--reps 15] [--sweep]

Layers are the networks' (MODEL.md §2) at the padded input size: e0-e3, d0, the fused
guide+mu heads (96 -> 22, 22 -> 22) and giga-tof's reference graph head. Each sample
times `--calls` back-to-back launches and one wait (a frame's chain never waits between
launches). --sweep also times register-tile variants (NB, XT) and work-group widths per
layer, interleaved with the default, and reports the best (what ops.conv_tile should
pick on this device). Writes bench/results/conv_gflops.json.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from giga_tof_cl import ops
from giga_tof_cl.padding import padded_size
from giga_tof_cl.runtime import get_runtime

RESULTS = Path(__file__).parent / "results"
# name, cin_a, cin_b, cout, level (H >> level), LeakyReLU
LAYERS = [
    ("e0.0", 2, 0, 16, 0, True), ("e0.1", 16, 0, 16, 0, True),
    ("e1.0", 16, 0, 32, 1, True), ("e1.1", 32, 0, 32, 1, True),
    ("e2.0", 32, 0, 64, 2, True), ("e2.1", 64, 0, 64, 2, True),
    ("e3.0", 64, 0, 64, 3, True), ("e3.1", 64, 0, 64, 3, True),
    ("d0.0", 64, 64, 64, 2, True), ("d0.1", 64, 0, 64, 2, True),
    ("heads.0", 64, 32, 22, 1, True), ("heads.1", 22, 0, 22, 1, False),
    ("ref_graph.0", 64, 0, 18, 3, True), ("ref_graph.1", 18, 0, 18, 3, False),
]


def timed(fn, calls):
    # Let the previous sample's worker threads go idle first: torch's OpenMP threads spin
    # after a call and slowed whichever sample ran next by 1.2-1.5x here (two identical
    # launch variants, timed one after the other, differed by that much without this).
    time.sleep(0.02)
    t0 = time.perf_counter()
    fn(calls)
    return (time.perf_counter() - t0) / calls


def bench_layer(rt, layer, H, W, reps, calls, variants):
    name, cin_a, cin_b, cout, level, lrelu = layer
    h, w = H >> level, W >> level
    rng = np.random.default_rng(0)
    a = rng.standard_normal((cin_a, h, w)).astype(np.float32)
    b = rng.standard_normal((cin_b, h, w)).astype(np.float32) if cin_b else None
    weight = (rng.standard_normal((cout, cin_a + cin_b, 3, 3)) * 0.1).astype(np.float32)
    bias = rng.standard_normal(cout).astype(np.float32)
    a_buf = rt.upload(ops.to_blk(a))
    b_buf = rt.upload(ops.to_blk(b)) if b is not None else None
    out = ops.alloc_blk(rt, cout, h, w)
    x = torch.from_numpy(a)[None] if b is None else torch.cat(
        [torch.from_numpy(a)[None], torch.from_numpy(b)[None]], 1)
    tw, tb = torch.from_numpy(weight), torch.from_numpy(bias)

    def torch_calls(n):
        with torch.inference_mode():
            for _ in range(n):
                y = F.conv2d(x, tw, tb, padding=1)
                if lrelu:
                    F.leaky_relu(y, 0.01)

    launches = {}
    for tile, group in variants(cout, w):
        cw = ops.ConvWeights(rt, weight, bias, w, tile=tile)
        launches[(cw.nb, cw.xt, group)] = (cw, ops.conv3x3(rt, a_buf, b_buf, cw, out, cin_a, cin_b,
                                                         h, w, lrelu, group_tiles=group))

    def engine_calls(launch):
        def run(n):
            for _ in range(n):
                launch.enqueue(rt.queue)
            rt.queue.finish()
        return run

    # correctness of every variant against torch (1e-5 of max|ref|)
    want = F.conv2d(x, tw, tb, padding=1)
    want = (F.leaky_relu(want, 0.01) if lrelu else want)[0].numpy()
    for key, (_, launch) in launches.items():
        engine_calls(launch)(1)
        got = ops.from_blk(rt.download(out, (ops.blk_nbytes(cout, h, w) // 4,)), cout, h, w)
        err = float(np.abs(got - want).max() / np.abs(want).max())
        assert err < 1e-5, f"{name} variant {key}: rel err {err:.2e}"

    flops = 2 * 9 * (cin_a + cin_b) * cout * h * w
    times = {key: [] for key in launches}
    t_torch = []
    torch_calls(1)
    for _ in range(reps):
        t_torch.append(timed(torch_calls, calls))
        for key, (_, launch) in launches.items():
            times[key].append(timed(engine_calls(launch), calls))
    # the machine is shared: medians for the report, minima (the least disturbed sample)
    # to pick variants
    med = {key: statistics.median(v) for key, v in times.items()}
    low = {key: min(v) for key, v in times.items()}
    default = next(iter(launches))
    best = min(low, key=low.get)
    tt = statistics.median(t_torch)
    for cw, _ in launches.values():
        rt.free(cw.weight), rt.free(cw.bias)
    for buf in (a_buf, b_buf, out):
        if buf is not None:
            rt.free(buf)
    row = {"layer": name, "shape": f"{cin_a + cin_b}->{cout} at {w}x{h}", "gflop": flops / 1e9,
           "torch_ms": 1e3 * tt, "torch_gflops": flops / tt / 1e9,
           "engine_ms": 1e3 * med[default], "engine_gflops": flops / med[default] / 1e9,
           "ratio": med[default] / tt, "tile": list(default),
           "torch_min_ms": 1e3 * min(t_torch), "engine_min_ms": 1e3 * low[default],
           "min_ratio": low[default] / min(t_torch)}
    if len(launches) > 1:
        row.update(best_tile=list(best), best_min_ms=1e3 * low[best],
                   best_gflops=flops / low[best] / 1e9,
                   default_min_gflops=flops / low[default] / 1e9,
                   variants={f"NB{k[0]} XT{k[1]} L{k[2]}": [1e3 * med[k], 1e3 * low[k]]
                             for k in med})
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--calls", type=int, default=3)
    ap.add_argument("--layers", default=None, help="comma-separated layer names")
    ap.add_argument("--sweep", action="store_true")
    ap.add_argument("--device", default=None)
    ap.add_argument("--out", default=str(RESULTS / "conv_gflops.json"))
    args = ap.parse_args()
    torch.set_num_threads(2)
    w, h = (int(v) for v in args.size.split("x"))
    H, W = padded_size(h), padded_size(w)
    rt = get_runtime(args.device)

    def variants(cout, width):
        found = [(None, 16)]
        if args.sweep:
            nblk = ops.blocks(cout)
            for nb in sorted({1, 2 if nblk % 2 == 0 else 1, 4 if nblk % 4 == 0 else 1}):
                for xt in ((8, 10, 12, 16) if nb == 1 else (4, 5, 6, 8, 10) if nb == 2 else (3, 4, 5)):
                    if xt <= width:
                        found.append(((nb, xt), 16))
            found += [(None, 4), (None, 64)]
        return found

    rows = []
    names = set(args.layers.split(",")) if args.layers else None
    for layer in LAYERS:
        if names and layer[0] not in names:
            continue
        r = bench_layer(rt, layer, H, W, args.reps, args.calls, variants)
        rows.append(r)
        line = (f"{r['layer']:12s} {r['shape']:>22s}  torch {r['torch_ms']:7.3f} ms "
                f"{r['torch_gflops']:6.1f} GF/s  engine {r['engine_ms']:7.3f} ms "
                f"{r['engine_gflops']:6.1f} GF/s  engine/torch {r['ratio']:.2f}  tile {r['tile']}")
        line += f"  (min: engine/torch {r['min_ratio']:.2f})"
        if "best_tile" in r:
            line += (f"  by min: default {r['default_min_gflops']:.1f} GF/s, best "
                     f"{r['best_tile']} {r['best_gflops']:.1f} GF/s")
        print(line, flush=True)
    tot_f = sum(r["gflop"] for r in rows)
    tot_e = sum(r["engine_ms"] for r in rows)
    tot_t = sum(r["torch_ms"] for r in rows)
    print(f"{'all':12s} {tot_f:6.2f} GFLOP   torch {tot_t:7.2f} ms  engine {tot_e:7.2f} ms "
          f"{tot_f / tot_e * 1e3:6.1f} GF/s  engine/torch {tot_e / tot_t:.2f}")
    min_e = sum(r["engine_min_ms"] for r in rows)
    min_t = sum(r["torch_min_ms"] for r in rows)
    print(f"{'all (minima)':12s}              torch {min_t:7.2f} ms  engine {min_e:7.2f} ms "
          f"{tot_f / min_e * 1e3:6.1f} GF/s  engine/torch {min_e / min_t:.2f}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"size": args.size, "torch_threads": 2,
                                          "device": rt.device.name.strip(), "rows": rows}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
