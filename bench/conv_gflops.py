"""Per-layer GFLOP/s of the engine's conv kernel (kernels/conv.cl: 3x3 conv + bias +
LeakyReLU, BLK layout) against torch.nn.functional.conv2d (+ leaky_relu) on the same
shapes, interleaved in one process (A B A B ...), torch on 2 threads.

    .venv/bin/python bench/conv_gflops.py [--size 320x240] [--reps 15] [--calls 20] [--sweep]

Layers are the networks' (docs/MODEL.md §2) at the padded input size: e0-e3, d0, the fused
guide+mu heads (96 -> 22, 22 -> 22) and giga-tof's reference graph head. A frame launches
its layers back to back and waits once, so each sample does the same: `--calls`
back-to-back launches of one layer, one wait. Reported per layer: the median device time
of one launch (OpenCL profiling events, what `giga-tof profile` reports in a frame) and
the wall time per launch of the samples (launch gaps and the PoCL workers' wake-up
included: with few calls per sample the wake-up, 15-160 us, dominates the small layers).
torch: the median wall time per call over samples of `--calls` calls. --sweep also times
register-tile variants (NB, XT) and work-group widths per layer, interleaved with the
default, and reports the best (what ops.conv_tile should pick on this device). Writes
bench/results/conv_gflops.json.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from giga_tof_cl import ops
from giga_tof_cl.layers import engine_convs
from giga_tof_cl.padding import padded_size
from giga_tof_cl.runtime import get_runtime

RESULTS = Path(__file__).parent / "results"
# every conv giga-tof runs (the others run a subset, or the same at 20 head channels)
LAYERS = engine_convs("giga-tof")


def variant_name(key) -> str:
    variant, nb, xt, group = key
    return f"{variant} NB{nb} {'XT' if variant == ops.DIRECT else 'TX'}{xt} L{group}"


def timed(fn, calls):
    # Let the previous sample's worker threads go idle first: torch's OpenMP threads spin
    # after a call and slowed whichever sample ran next by 1.2-1.5x here (two identical
    # launch variants, timed one after the other, differed by that much without this).
    time.sleep(0.02)
    t0 = time.perf_counter()
    fn(calls)
    return (time.perf_counter() - t0) / calls


class LayerBench:
    """One layer's inputs, torch reference and engine launches (one per variant); `sample`
    times one sample of each, `row` reports them and frees the buffers."""

    def __init__(self, rt, layer, H, W, calls, variants):
        self.rt, self.calls = rt, calls
        self.name, cin_a, cin_b, cout = layer.name, layer.cin_a, layer.cin_b, layer.cout
        level, lrelu = layer.level, layer.lrelu
        h, w = H >> level, W >> level
        rng = np.random.default_rng(0)
        a = rng.standard_normal((cin_a, h, w)).astype(np.float32)
        b = rng.standard_normal((cin_b, h, w)).astype(np.float32) if cin_b else None
        weight = (rng.standard_normal((cout, cin_a + cin_b, 3, 3)) * 0.1).astype(np.float32)
        bias = rng.standard_normal(cout).astype(np.float32)
        self.buffers = [rt.upload(ops.to_blk(a))]
        a_buf = self.buffers[0]
        b_buf = rt.upload(ops.to_blk(b)) if b is not None else None
        out = ops.alloc_blk(rt, cout, h, w)
        self.buffers += [buf for buf in (b_buf, out) if buf is not None]
        x = torch.from_numpy(a)[None] if b is None else torch.cat(
            [torch.from_numpy(a)[None], torch.from_numpy(b)[None]], 1)
        tw, tb = torch.from_numpy(weight), torch.from_numpy(bias)

        def torch_calls(n):
            with torch.inference_mode():
                for _ in range(n):
                    y = F.conv2d(x, tw, tb, padding=1)
                    if lrelu:
                        F.leaky_relu(y, 0.01)
        self.torch_calls = torch_calls

        self.launches = {}
        for variant, tile, group in variants(cin_a + cin_b, cout, h, w):
            cw = ops.ConvWeights(rt, weight, bias, w, tile=tile, height=h, variant=variant)
            self.buffers += [cw.weight, cw.bias]
            self.launches[(variant, cw.nb, cw.xt, group)] = ops.conv3x3(
                rt, a_buf, b_buf, cw, out, cin_a, cin_b, h, w, lrelu, group_tiles=group)

        # correctness of every variant against torch (1e-5 of max|ref|)
        want = F.conv2d(x, tw, tb, padding=1)
        want = (F.leaky_relu(want, 0.01) if lrelu else want)[0].numpy()
        for key, launch in self.launches.items():
            self.engine_calls(launch)(1)
            got = ops.from_blk(rt.download(out, (ops.blk_nbytes(cout, h, w) // 4,)), cout, h, w)
            err = float(np.abs(got - want).max() / np.abs(want).max())
            assert err < 1e-5, f"{self.name} variant {key}: rel err {err:.2e}"

        self.flops = 2 * 9 * (cin_a + cin_b) * cout * h * w
        self.shape = f"{cin_a + cin_b}->{cout} at {w}x{h}"
        self.wall = {key: [] for key in self.launches}      # wall per launch, per sample
        self.device = {key: [] for key in self.launches}    # device time of every launch
        self.t_torch = []
        torch_calls(1)

    def engine_calls(self, launch, device_times=None):
        def run(n):
            events = [launch.enqueue(self.rt.queue) for _ in range(n)]
            self.rt.queue.finish()
            if device_times is not None:
                device_times.extend(1e-9 * (e.profile.end - e.profile.start) for e in events)
        return run

    def sample(self):
        self.t_torch.append(timed(self.torch_calls, self.calls))
        for key, launch in self.launches.items():
            self.wall[key].append(timed(self.engine_calls(launch, self.device[key]), self.calls))

    def row(self):
        flops, t_torch = self.flops, self.t_torch
        # the machine is shared: medians for the report, minima (the least disturbed
        # sample) to pick variants
        med = {key: statistics.median(v) for key, v in self.device.items()}
        low = {key: min(v) for key, v in self.device.items()}
        wall = {key: statistics.median(v) for key, v in self.wall.items()}
        default = next(iter(self.launches))
        best = min(low, key=low.get)
        tt = statistics.median(t_torch)
        for buf in self.buffers:
            self.rt.free(buf)
        row = {"layer": self.name, "shape": self.shape, "gflop": flops / 1e9,
               "torch_ms": 1e3 * tt, "torch_gflops": flops / tt / 1e9,
               "engine_ms": 1e3 * med[default], "engine_gflops": flops / med[default] / 1e9,
               "ratio": med[default] / tt, "tile": list(default),
               "engine_wall_ms": 1e3 * wall[default],
               "engine_wall_gflops": flops / wall[default] / 1e9,
               "wall_ratio": wall[default] / tt,
               "torch_min_ms": 1e3 * min(t_torch), "engine_min_ms": 1e3 * low[default],
               "min_ratio": low[default] / min(t_torch)}
        if len(self.launches) > 1:
            row.update(best_tile=list(best), best_min_ms=1e3 * low[best],
                       best_gflops=flops / low[best] / 1e9,
                       default_min_gflops=flops / low[default] / 1e9,
                       variants={variant_name(k): [1e3 * med[k], 1e3 * low[k]] for k in med})
            # every variant's median against the first (the direct default), per layer
            row["ratios"] = {variant_name(k): med[k] / med[default] for k in med}
        return row


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--calls", type=int, default=20)
    ap.add_argument("--layers", default=None, help="comma-separated layer names")
    ap.add_argument("--sweep", action="store_true")
    ap.add_argument("--variants", default="direct,winograd,winograd4",
                    help="kernels to time: direct (conv.cl), winograd / winograd4 (winograd.cl "
                         "F(2x2, 3x3) / F(4x4, 3x3): sizes in multiples of 2 / 4)")
    ap.add_argument("--device", default=None)
    ap.add_argument("--out", default=str(RESULTS / "conv_gflops.json"))
    args = ap.parse_args()
    torch.set_num_threads(2)
    w, h = (int(v) for v in args.size.split("x"))
    H, W = padded_size(h), padded_size(w)
    rt = get_runtime(args.device)

    kinds = args.variants.split(",")

    def variants(cin, cout, height, width):
        """(variant, tile or None for its default, work-group width): the direct default
        first (the reference of the ratios)."""
        found = [(ops.DIRECT, None, 16)]
        winograds = [v for v in ops.WINOGRAD_TILE_SIDE
                     if v in kinds and ops.variant_fits(v, height, width)]
        found += [(v, None, 16) for v in winograds]
        if args.sweep:
            nblk = ops.blocks(cout)
            for nb in sorted({1, 2 if nblk % 2 == 0 else 1, 4 if nblk % 4 == 0 else 1}):
                for xt in ((8, 10, 12, 16) if nb == 1 else (4, 5, 6, 8, 10) if nb == 2 else (3, 4, 5)):
                    if xt <= width:
                        found.append((ops.DIRECT, (nb, xt), 16))
                for v in winograds:
                    for tx in ((4, 6, 8, 10) if nb == 1 else (3, 4, 5, 6, 8) if nb == 2 else (2, 3, 4)):
                        if tx <= width // ops.WINOGRAD_TILE_SIDE[v]:
                            found.append((v, (nb, tx), 16))
            found += [(ops.DIRECT, None, 4), (ops.DIRECT, None, 64)]
            found += [(v, None, g) for v in winograds for g in (4, 64)]
        return found

    names = set(args.layers.split(",")) if args.layers else None
    benches = [LayerBench(rt, layer, H, W, args.calls, variants) for layer in LAYERS
               if not names or layer.name in names]
    # Round robin over the layers: a disturbance of the shared machine (seconds long)
    # then spreads over every layer's samples instead of spoiling one layer's median.
    for _ in range(args.reps):
        for bench in benches:
            bench.sample()
    rows = []
    for bench in benches:
        r = bench.row()
        rows.append(r)
        line = (f"{r['layer']:12s} {r['shape']:>22s}  torch {r['torch_ms']:7.3f} ms "
                f"{r['torch_gflops']:6.1f} GF/s  engine {r['engine_ms']:7.3f} ms "
                f"{r['engine_gflops']:6.1f} GF/s (wall {r['engine_wall_gflops']:6.1f})  "
                f"engine/torch {r['ratio']:.2f} (wall {r['wall_ratio']:.2f})  tile {r['tile']}")
        line += f"  (min: engine/torch {r['min_ratio']:.2f})"
        if "best_tile" in r:
            line += (f"  by min: default {r['default_min_gflops']:.1f} GF/s, best "
                     f"{variant_name(r['best_tile'])} {r['best_gflops']:.1f} GF/s")
        print(line, flush=True)
        for name, ratio in r.get("ratios", {}).items():
            ms = r["variants"][name][0]
            print(f"{'':14s}{name:28s} {ms:7.3f} ms {r['gflop'] / ms * 1e3:6.1f} GF/s  "
                  f"x{ratio:.2f} of direct", flush=True)
    tot_f = sum(r["gflop"] for r in rows)
    tot_e = sum(r["engine_ms"] for r in rows)
    tot_t = sum(r["torch_ms"] for r in rows)
    tot_w = sum(r["engine_wall_ms"] for r in rows)
    print(f"{'all':12s} {tot_f:6.2f} GFLOP   torch {tot_t:7.2f} ms  engine {tot_e:7.2f} ms "
          f"{tot_f / tot_e * 1e3:6.1f} GF/s  engine/torch {tot_e / tot_t:.2f}  (wall {tot_w:7.2f} ms "
          f"{tot_f / tot_w * 1e3:6.1f} GF/s, engine/torch {tot_w / tot_t:.2f})")
    min_e = sum(r["engine_min_ms"] for r in rows)
    min_t = sum(r["torch_min_ms"] for r in rows)
    print(f"{'all (minima)':12s}              torch {min_t:7.2f} ms  engine {min_e:7.2f} ms "
          f"{tot_f / min_e * 1e3:6.1f} GF/s  engine/torch {min_e / min_t:.2f}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"size": args.size, "torch_threads": 2, "calls": args.calls,
                                          "reps": args.reps, "load": os.getloadavg(),
                                          "device": rt.device.name.strip(), "rows": rows}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
