"""Reduced precision for the conv on one OpenCL device: the inner loop of kernels/conv.cl in
float, with half storage (float arithmetic) and with half arithmetic (bench/conv_half.cl),
launched alternating in one run on the engine's 320x240 layer shapes; device time per
launch (profiling events, median) and each variant's error against the float one on the
same random data (max|diff| / max|float|).

    OCL_ICD_VENDORS=$PWD/.opencl/vendors/intel-cpu .venv/bin/python bench/conv_half.py
        [--device intel] [--reps 9] [--out F]

Needs a device with cl_khr_fp16 for the half arithmetic (Intel's CPU runtime here: `make
test-opencl` installs it into .opencl/; the pip PoCL has no fp16, and then only the half
storage variant runs). Writes bench/results/conv_half.json.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).parent / "results"
# (name, cin, cout, h, w, NB, XT): the engine's layers at 320x240 with conv.cl's default tiles
LAYERS = [("e0.1", 16, 16, 240, 320, 1, 16), ("e1.1", 32, 32, 120, 160, 2, 10),
          ("e2.1", 64, 64, 60, 80, 2, 10), ("d0.0", 128, 64, 60, 80, 2, 10),
          ("heads.0", 96, 32, 120, 160, 2, 10)]
VARIANTS = {"float": (0, 0), "half storage": (1, 0), "half math": (1, 1)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="intel", help="platform or device name substring")
    ap.add_argument("--reps", type=int, default=9)
    ap.add_argument("--out", default=str(RESULTS / "conv_half.json"))
    args = ap.parse_args()
    import pyopencl as cl

    from giga_tof_cl.ops import F32, blk_nbytes, conv_weights, from_blk, to_blk

    devices = [d for p in cl.get_platforms() for d in p.get_devices()
               if args.device.lower() in f"{p.name} {d.name}".lower()]
    if not devices:
        sys.exit(f"error: no OpenCL device matches {args.device!r}")
    dev = devices[0]
    fp16 = "cl_khr_fp16" in dev.extensions
    ctx = cl.Context([dev])
    queue = cl.CommandQueue(ctx, properties=cl.command_queue_properties.PROFILING_ENABLE)
    source = (Path(__file__).parent / "conv_half.cl").read_text()
    variants = {k: v for k, v in VARIANTS.items() if fp16 or not v[1]}
    rng = np.random.default_rng(0)
    rows = []
    for name, cin, cout, h, w, nb, xt in LAYERS:
        x = rng.standard_normal((cin, h, w)).astype(np.float32)
        weight = (rng.standard_normal((cout, cin, 3, 3)) / np.sqrt(9 * cin)).astype(np.float32)
        wk, bias = conv_weights(weight, 0.1 * rng.standard_normal(cout).astype(np.float32), nb)
        launches, outs = {}, {}
        for variant, (store, math) in variants.items():
            dtype = np.float16 if store else np.float32
            mf = cl.mem_flags
            a = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=to_blk(x).astype(dtype))
            wb = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=wk.astype(dtype))
            bb = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR,
                           hostbuf=bias.astype(np.float16 if math else np.float32))
            out_host = np.zeros(blk_nbytes(cout, h, w) // F32, dtype)
            ob = cl.Buffer(ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=out_host)
            options = [f"-DHALF_STORE={store}", f"-DHALF_MATH={math}", f"-DCIN={cin}",
                       f"-DNB={nb}", f"-DXT={xt}", "-cl-denorms-are-zero", "-cl-mad-enable"]
            kernel = cl.Program(ctx, source).build(options=options).conv3x3
            kernel.set_args(a, wb, bb, ob, np.int32(h), np.int32(w))
            tiles = -(-w // xt)
            lx = max(d for d in range(1, 17) if tiles % d == 0)
            launches[variant] = (kernel, (tiles, h, cout // 16 // nb), (lx, 1, 1), [])
            # the buffers live as long as the kernel (set_args keeps no reference to them)
            outs[variant] = (ob, out_host, (a, wb, bb))
        for _ in range(args.reps + 1):          # the first round warms up
            for variant, (kernel, gsize, lsize, times) in launches.items():
                event = cl.enqueue_nd_range_kernel(queue, kernel, gsize, lsize)
                event.wait()
                times.append((event.profile.end - event.profile.start) / 1e6)
        results = {}
        for variant, (ob, host, _) in outs.items():
            cl.enqueue_copy(queue, host, ob)
            results[variant] = from_blk(host.astype(np.float32), cout, h, w)
        ref = results["float"]
        row = {"layer": name, "shape": f"{cin}->{cout} at {w}x{h}", "tile": [nb, xt]}
        base = statistics.median(launches["float"][3][1:])
        for variant, (_, _, _, times) in launches.items():
            ms = statistics.median(times[1:])
            err = float(np.abs(results[variant] - ref).max() / np.abs(ref).max())
            row[variant] = {"ms": ms, "x_float": ms / base, "rel_err": err}
        rows.append(row)
        print(f"{name:8s} {row['shape']:22s} " + "  ".join(
            f"{v} {row[v]['ms']:7.3f} ms ({row[v]['x_float']:5.2f}x, err {row[v]['rel_err']:.1e})"
            for v in launches), flush=True)
    out = {"device": dev.name.strip(), "platform": dev.platform.name.strip(),
           "driver": dev.driver_version, "cl_khr_fp16": fp16, "reps": args.reps,
           "load_average": os.getloadavg(), "layers": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
