"""Torch CPU time per frame of the reference networks (one frequency, one call, batch 1).

GIGA forms are timed as the module computes a stream step: the encoder runs on both the
current and the reference frame (no cached reference state). Weights are random
(He-scaled), checked free of subnormals. Prints medians and the ratio to glrun measured
in the same run (architectures timed round-robin); writes bench/results/torch_reference.json.

    .venv/bin/python bench/torch_reference.py [--threads 2] [--runs 7]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from giga_tof_train.models import build_model, parameter_count, to_tensors

SIZES = [(240, 320), (424, 512)]  # (H, W)
ARCHS = ["glrun", "giga-tof", "giga-tof-paper"]


def random_model(arch, seed=0):
    torch.manual_seed(seed)
    model = build_model(arch).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0, (2.0 / p[0].numel()) ** 0.5 if p.dim() > 1 else 0.05)
    tiny = np.finfo(np.float32).tiny
    assert not any(((a != 0) & (np.abs(a) < tiny)).any() for a in to_tensors(model).values())
    return model


def make_call(model, x, ref):
    if model.architecture == "glrun":
        return lambda: model(x)
    return lambda: model(x, ref)  # a stream step: encoder on both frames


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "torch_reference.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(1)
    models = {arch: random_model(arch) for arch in ARCHS}
    results = {"threads": args.threads, "runs": args.runs, "torch": torch.__version__,
               "machine": platform.processor() or platform.machine(),
               "load_average_before": os.getloadavg(),
               "models": {arch: {"parameters": parameter_count(m), "median_s": {}, "min_s": {},
                                 "all_s": {}} for arch, m in models.items()}}
    for h, w in SIZES:
        size = f"{w}x{h}"
        x = torch.randn(1, 2, h, w, generator=gen) * 0.5
        ref = torch.randn(1, 2, h, w, generator=gen) * 0.5
        calls = {arch: make_call(m, x, ref) for arch, m in models.items()}
        times = {arch: [] for arch in ARCHS}
        with torch.inference_mode():
            for call in calls.values():   # warm-up
                call()
            # round-robin so that all architectures see the same machine load
            for _ in range(args.runs):
                for arch, call in calls.items():
                    t0 = time.perf_counter()
                    call()
                    times[arch].append(time.perf_counter() - t0)
        for arch in ARCHS:
            entry = results["models"][arch]
            entry["median_s"][size] = statistics.median(times[arch])
            entry["min_s"][size] = min(times[arch])
            entry["all_s"][size] = times[arch]
    results["load_average_after"] = os.getloadavg()
    base = results["models"]["glrun"]["median_s"]
    print(f"torch {torch.__version__}, {args.threads} threads, median (min) of {args.runs} "
          f"round-robin runs; load average {results['load_average_before'][0]:.1f} -> "
          f"{results['load_average_after'][0]:.1f}")
    for arch, entry in results["models"].items():
        cells = "  ".join(f"{size} {t * 1e3:7.1f} ({entry['min_s'][size] * 1e3:6.1f}) ms "
                          f"= {t / base[size]:.2f}x glrun"
                          for size, t in entry["median_s"].items())
        print(f"{arch:15s} {entry['parameters']:>8,d} params  {cells}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
