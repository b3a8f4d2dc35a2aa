"""Whole frames with the direct conv kernel everywhere against the engine's default choice of
conv kernel per layer (Winograd F(2x2, 3x3) where ops.default_variant picks it), for the
shipped models, alternating frame by frame in one process, and each model's fp32 FMA floor.

    .venv/bin/python bench/conv_variants_frame.py [--size 320x240] [--reps 21]
        [--models glrun-dvtof,giga-tof-dvtof,giga-tof-paper-dvtof] [--fma-units 2]

The floor is the model's conv FLOPs per frame (the model file's convs at the padded size,
useful channels only: 2 x 9 x Cin x Cout x h x w each) over the device's fp32 FMA rate:
compute units x FMA units per core x 16 lanes (512-bit) x 2 FLOP x the device's clock
(PoCL reports the nominal one; --clock-ghz where a device reports none). Frames are GIGA streams (the reference cached, as a
deployment runs them). No tuned tiles are read (both engines take the defaults). Prints
per model the median ms per frame of each, the ratio, each against the floor, and the
largest difference between the two outputs (of max|out|); writes
bench/results/conv_variants_frame.json.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path
from unittest import mock

import numpy as np

from giga_tof_cl import Engine, ops
from giga_tof_cl.layers import model_convs
from giga_tof_cl.padding import padded_size

RESULTS = Path(__file__).parent / "results"


def conv_flops(architecture: str, h: int, w: int) -> int:
    H, W = padded_size(h), padded_size(w)
    return sum(2 * 9 * c.cin * c.cout * (H >> c.level) * (W >> c.level)
               for c in model_convs(architecture))


def fma_rate(rt, fma_units: int, clock_ghz: float | None) -> float:
    """fp32 FLOP/s of the device at `clock_ghz` (None: its reported clock): 512-bit FMAs
    (16 lanes, 2 FLOP)."""
    d = rt.device
    ghz = clock_ghz if clock_ghz is not None else d.max_clock_frequency / 1e3
    if not ghz > 0:
        raise SystemExit(f"{d.name.strip()} reports no clock: give --clock-ghz")
    return d.max_compute_units * fma_units * 16 * 2 * ghz * 1e9


def frames(h: int, w: int, n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    base = np.stack([np.cos(6 * xx + 3 * yy), np.sin(5 * yy - 2 * xx)]).astype(np.float32) * 0.4
    return [base + 0.03 * rng.standard_normal((2, h, w)).astype(np.float32) for _ in range(n)]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--reps", type=int, default=21)
    ap.add_argument("--models", default="glrun-dvtof,giga-tof-dvtof,giga-tof-paper-dvtof")
    ap.add_argument("--fma-units", type=int, default=2,
                    help="512-bit FMA units per core (2 measured on this machine kind)")
    ap.add_argument("--clock-ghz", type=float, default=None,
                    help="the clock of the floor (default: the device's reported one)")
    ap.add_argument("--device", default=None)
    ap.add_argument("--out", default=str(RESULTS / "conv_variants_frame.json"))
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["GIGA_TOF_CACHE_DIR"] = tmp          # no tuned tiles (kernels rebuilt)
        for name in args.models.split(","):
            xs = frames(h, w, args.reps + 2)
            # the direct kernel everywhere: the engine before the Winograd kernel (the
            # network is built at the first frame, so that frame runs inside the patch)
            with mock.patch.object(ops, "default_variant", return_value=ops.DIRECT):
                direct = Engine(name, device=args.device)
                direct.denoise_iq(xs[0])
            chosen = Engine(name, device=args.device)
            chosen.denoise_iq(xs[0])
            direct.reset()
            chosen.reset()
            arch = chosen.architecture
            rate = fma_rate(chosen.rt, args.fma_units, args.clock_ghz)
            floor = conv_flops(arch, h, w) / rate
            times = {"direct": [], "chosen": []}
            err = 0.0
            for i, x in enumerate(xs):
                outs = {}
                # alternate which engine goes first, so neither always follows the other
                for key in (("direct", "chosen") if i % 2 else ("chosen", "direct")):
                    engine = direct if key == "direct" else chosen
                    time.sleep(0.01)
                    t0 = time.perf_counter()
                    outs[key] = engine.denoise_iq(x)
                    if i >= 2:
                        times[key].append(time.perf_counter() - t0)
                ref = outs["direct"]
                err = max(err, float(np.abs(outs["chosen"] - ref).max() / np.abs(ref).max()))
            direct.close()
            chosen.close()
            d, c = (1e3 * statistics.median(times[k]) for k in ("direct", "chosen"))
            dm, cm = (1e3 * min(times[k]) for k in ("direct", "chosen"))
            r = {"model": name, "architecture": arch, "size": args.size,
                 "conv_gflop": conv_flops(arch, h, w) / 1e9, "fma_gflops": rate / 1e9,
                 "floor_ms": 1e3 * floor, "direct_ms": d, "chosen_ms": c, "ratio": c / d,
                 "direct_min_ms": dm, "chosen_min_ms": cm,
                 "direct_over_floor": d / (1e3 * floor), "chosen_over_floor": c / (1e3 * floor),
                 "max_rel_diff": err, "reps": args.reps, "load": os.getloadavg()}
            rows.append(r)
            print(f"{name:22s} {r['conv_gflop']:.2f} GFLOP, floor {r['floor_ms']:.2f} ms "
                  f"({r['fma_gflops']:.0f} GFLOP/s)  direct {d:7.2f} ms ({r['direct_over_floor']:.2f}x "
                  f"floor)  chosen {c:7.2f} ms ({r['chosen_over_floor']:.2f}x floor)  "
                  f"chosen/direct {c / d:.2f}  (minima {dm:.2f} / {cm:.2f} ms)  "
                  f"max diff {err:.1e}", flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"rows": rows}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
