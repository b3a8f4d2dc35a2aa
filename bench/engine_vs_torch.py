"""Engine (OpenCL) against the torch reference on the same denormal-free weights and the
same input stream, interleaved in one process (A B A B ...), torch on 2 threads.

    .venv/bin/python bench/engine_vs_torch.py [--sizes 320x240,512x424] [--arch ...] [--reps 7]

Prints the median ms per frame of each and the ratio engine/torch per case and writes
bench/results/engine_vs_torch.json. GIGA-ToF forms run as streams: the engine reuses the
reference frame's cached features; the torch module recomputes them (what it does).
"""
from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from giga_tof_train.models import build_model, model_metadata, to_tensors

from giga_tof_cl import Engine
from giga_tof_cl.modelfile import save_model

RESULTS = Path(__file__).parent / "results"


def model_file(arch: str, folder: Path, model=None) -> tuple[Path, torch.nn.Module]:
    torch.manual_seed(0)
    model = model or build_model(arch)
    path = folder / f"{arch}.safetensors"
    save_model(path, to_tensors(model), model_metadata(model, provenance={"source": "bench"}))
    return path, model.eval()


def stream(h: int, w: int, n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    base = np.stack([np.cos(6 * xx + 3 * yy), np.sin(5 * yy - 2 * xx)]).astype(np.float32) * 0.4
    return [base + 0.03 * rng.standard_normal((2, h, w)).astype(np.float32) for _ in range(n)]


def bench_case(arch, h, w, reps, folder, device):
    path, model = model_file(arch, folder)
    engine = Engine(path, device=device)
    frames = stream(h, w, reps + 2)
    tframes = [torch.from_numpy(f)[None] for f in frames]

    def run_engine(i):
        return engine.denoise_iq(frames[i])

    def run_torch(i):
        with torch.inference_mode():
            if arch == "glrun":
                return model(tframes[i])
            return model(tframes[i], tframes[i - 1] if i else tframes[i])

    run_engine(0), run_torch(0), run_engine(1), run_torch(1)  # warm-up
    t_engine, t_torch = [], []
    for i in range(2, reps + 2):
        # the sleeps let each side's worker threads go idle before the other is timed
        # (torch's OpenMP threads spin after a call and slowed what ran next here)
        time.sleep(0.02)
        t0 = time.perf_counter(); out_e = run_engine(i); t_engine.append(time.perf_counter() - t0)
        time.sleep(0.02)
        t0 = time.perf_counter(); out_t = run_torch(i); t_torch.append(time.perf_counter() - t0)
    err = float(np.abs(out_e - out_t[0].numpy()).max() / max(np.abs(out_t[0].numpy()).max(), 1e-12))
    mem = engine.rt.allocated_bytes / 2**20
    engine.close()
    e, t = 1e3 * statistics.median(t_engine), 1e3 * statistics.median(t_torch)
    return {"arch": arch, "size": f"{w}x{h}", "engine_ms": e, "torch_ms": t, "ratio": e / t,
            "engine_min_ms": 1e3 * min(t_engine), "torch_min_ms": 1e3 * min(t_torch),
            "min_ratio": min(t_engine) / min(t_torch),
            "max_rel_err": err, "engine_device_mb": mem, "reps": reps}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="320x240,512x424")
    ap.add_argument("--arch", default="glrun,giga-tof,giga-tof-paper")
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--device", default=None)
    ap.add_argument("--torch-threads", type=int, default=2,
                    help="torch threads (2 = the issue's setting; 1 = a reference on a loaded machine)")
    ap.add_argument("--out", default=str(RESULTS / "engine_vs_torch.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.torch_threads)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes.split(","):
            w, h = (int(v) for v in size.split("x"))
            for arch in args.arch.split(","):
                r = bench_case(arch, h, w, args.reps, Path(tmp), args.device)
                rows.append(r)
                print(f"{arch:15s} {r['size']:>8s}  engine {r['engine_ms']:8.2f} ms  torch "
                      f"{r['torch_ms']:8.2f} ms  engine/torch {r['ratio']:.2f} "
                      f"(minima {r['engine_min_ms']:.1f} / {r['torch_min_ms']:.1f} ms: "
                      f"{r['min_ratio']:.2f})  "
                      f"(max rel err {r['max_rel_err']:.1e}, {r['engine_device_mb']:.1f} MiB)",
                      flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"torch_threads": args.torch_threads, "rows": rows},
                                         indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
