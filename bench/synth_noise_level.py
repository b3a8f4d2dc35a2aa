"""Noise level of the default synthetic test split: Table 1 metrics of the `noisy` and
`bilateral` baselines on frames sampled from the test (and test-edge) sequences of
`giga-tof synth-dataset` with its defaults (5 scenes x 10 paths x 250 frames, seed 0),
generated on the fly (the same frames the files hold, up to the flow's half precision).

Frames t-1 and t are taken at every `--every`-th t so TEPE has its predecessor. Writes
bench/results/synth_noise_level.json.

    .venv/bin/python bench/synth_noise_level.py [--every 25]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from giga_tof_train import baselines, metrics
from giga_tof_train.synth import camera, dataset
from giga_tof_train.synth.render import Renderer


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--every", type=int, default=25)
    ap.add_argument("--scenes", type=int, default=5)
    ap.add_argument("--paths", type=int, default=10)
    ap.add_argument("--frames", type=int, default=250)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    plan = [p for p in dataset.dataset_plan(args.scenes, args.paths, args.frames, args.seed)
            if p[0] == "test"]
    spec0 = plan[0][2].resolved()
    renderer = Renderer(camera.intrinsics_for(spec0.width, spec0.height))
    picks = [u for t in range(args.every // 2, args.frames, args.every) for u in (t - 1, t)]
    rows = {(split, m): [] for split in ("test", "test-edge") for m in baselines.BASELINES}
    start = time.perf_counter()
    for _, name, spec in plan:
        got = {False: [], True: []}
        for _, variants in dataset.generate(spec, variants=(False, True), renderer=renderer,
                                            frames=picks):
            for edge, fr in variants.items():
                got[edge].append(fr)
        for edge, frames in got.items():
            split = "test-edge" if edge else "test"
            for m, fn in baselines.BASELINES.items():
                for a, b in zip(frames[0::2], frames[1::2]):  # (t-1, t) pairs
                    pa, pb = (metrics.delivered_depth(**{k: o[k] for k in ("depth", "valid")})
                              for o in (fn(a.iq, a.frequencies_hz), fn(b.iq, b.frequencies_hz)))
                    row = metrics.frame_metrics(pb, b.channels["gt.depth"])
                    flow = np.stack([b.channels["gt.flow.u"], b.channels["gt.flow.v"]])
                    row["TEPE"] = metrics.tepe(pa, pb, a.channels["gt.depth"], b.channels["gt.depth"], flow)
                    row["TEPE_nocc"] = metrics.tepe(pa, pb, a.channels["gt.depth"], b.channels["gt.depth"],
                                                    flow, b.channels["gt.occluded"] > 0.5)
                    rows[split, m].append(row)
        print(f"{name} done ({time.perf_counter() - start:.0f} s)", flush=True)
    renderer.close()
    result = {"plan": vars(args), "bilateral_params": baselines.load_params(), "rows": []}
    for (split, m), r in rows.items():
        avg = metrics.average(r)
        result["rows"].append({"split": split, "method": m, "frames": len(r), **avg})
        print(f"{split:<10}{m:<10} frames {len(r):4d}  " +
              "  ".join(f"{k} {avg[k]:.4f}" for k in metrics.METRICS))
    path = Path(__file__).parent / "results" / "synth_noise_level.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
