"""The convs whose last output block is packed (winograd.cl PACK, ops.winograd_pack): F(4x4)
with the packed block against the same kernel without it (PACK 1), alternating in one run.

    .venv/bin/python bench/winograd_pack.py [reps]

Each sample is 10 back-to-back launches of one variant and one wait; reported per layer:
the median over samples of the median launch's device time, and the ratio packed / plain.
Writes bench/results/winograd_pack.json.
"""
import json
import os
import statistics
import sys
from pathlib import Path
from unittest import mock

import numpy as np

from giga_tof_cl import ops
from giga_tof_cl.runtime import get_runtime

RESULTS = Path(__file__).parent / "results"

rt = get_runtime(None)
LAYERS = [("heads.0", 64, 32, 22, 120, 160), ("heads.0 paper", 64, 32, 20, 120, 160),
          ("heads.0 st", 64, 32, 24, 120, 160), ("heads.1", 22, 0, 22, 120, 160),
          ("heads.1 paper", 20, 0, 20, 120, 160), ("ref_graph.0", 64, 0, 18, 30, 40),
          ("ref_graph.1", 18, 0, 18, 30, 40)]
reps = int(sys.argv[1]) if len(sys.argv) > 1 else 9
rng = np.random.default_rng(0)
rows = []
for name, ca, cb, co, h, w in LAYERS:
    a = rt.upload(ops.to_blk(rng.standard_normal((ca, h, w)).astype(np.float32)))
    b = rt.upload(ops.to_blk(rng.standard_normal((cb, h, w)).astype(np.float32))) if cb else None
    out = rt.alloc(ops.blk_nbytes(co, h, w), zero=True)
    wt = (rng.standard_normal((co, ca + cb, 3, 3)) * 0.1).astype(np.float32)
    bias = rng.standard_normal(co).astype(np.float32)
    launches, outs = {}, {}
    for key in ("packed", "plain"):
        ctx = mock.patch.object(ops, "winograd_pack", return_value=1) if key == "plain" else mock.MagicMock()
        with ctx:
            cw = ops.ConvWeights(rt, wt, bias, w, height=h, variant=ops.WINOGRAD4)
            launches[key] = ops.conv3x3(rt, a, b, cw, out, ca, cb, h, w, True, label=name)
    times = {k: [] for k in launches}
    for r in range(reps + 1):
        for key in (("packed", "plain") if r % 2 else ("plain", "packed")):
            evs = [launches[key].enqueue(rt.queue) for _ in range(10)]
            rt.queue.finish()
            if r:
                times[key].append(statistics.median((e.profile.end - e.profile.start) * 1e-6 for e in evs))
    p, q = (statistics.median(times[k]) for k in ("packed", "plain"))
    rows.append({"layer": name, "cin_a": ca, "cin_b": cb, "cout": co, "size": f"{w}x{h}",
                 "pack": ops.winograd_pack(co, ops.blocks(co)),
                 "packed_ms": p, "plain_ms": q, "ratio": p / q, "load": os.getloadavg()})
    print(f"{name:14s} {ca}+{cb}->{co} at {w}x{h}: packed {p:.3f} ms, plain {q:.3f} ms, ratio {p / q:.2f}", flush=True)
RESULTS.mkdir(exist_ok=True)
(RESULTS / "winograd_pack.json").write_text(json.dumps({"rows": rows}, indent=2))
