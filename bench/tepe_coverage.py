"""TEPE at equal coverage: every method's validity threshold moved so that it keeps the same
share of the ground-truth-valid pixels, so that no method's TEPE gains from a mask that
keeps more or fewer pixels (docs/DEPTH.md §4). Evaluation only: nothing here is shipped.

Each model streams every sequence of DATA through the OpenCL engine with min_confidence 0
(every usable pixel keeps its depth and confidence); per coverage c, the threshold is the
confidence that c of the pooled ground-truth-valid pixels reach (ties broken by order), and
TEPE is the release metric (training/metrics.py) of the depth delivered at that threshold,
averaged over the frames with a predecessor.

    python bench/tepe_coverage.py data/dvtof-test/test -m glrun-dvtof -m giga-tof-st-dvtof
"""
from __future__ import annotations

import argparse

import numpy as np
from giga_tof_train import evaluation, metrics

from giga_tof_cl import Engine


def stream(model, sequences):
    """Per frame (depth, confidence, gt, flow or None, first-of-sequence)."""
    frames = []
    with Engine(model, min_confidence=0.0) as engine:
        for seq in sequences:
            engine.reset()
            for t, frame in enumerate(seq.frames):
                gt, flow, _ = evaluation.ground_truth(frame, seq.name)
                out = engine.denoise(frame)
                frames.append((out["depth"], out["confidence"], gt, flow, t == 0))
    return frames


def tepe_at(frames, coverage: float) -> tuple[float, float]:
    """(threshold, TEPE) at the given coverage of the pooled gt-valid pixels."""
    pooled = np.concatenate([c[metrics.gt_valid(g) & (d > 0)] for d, c, g, _, _ in frames])
    gt_pixels = sum(int(metrics.gt_valid(g).sum()) for _, _, g, _, _ in frames)
    keep = round(coverage * gt_pixels)
    threshold = float(np.sort(pooled)[::-1][min(keep, pooled.size) - 1])
    tepes, previous = [], None
    for d, c, g, flow, first in frames:
        delivered = np.where(c >= threshold, d, 0.0)
        if not first and flow is not None:
            value = metrics.tepe(previous[0], delivered, previous[1], g, flow)
            if np.isfinite(value):
                tepes.append(value)
        previous = (delivered, g)
    return threshold, float(np.mean(tepes))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data", help="a split folder of synthetic sequences (with flow)")
    ap.add_argument("-m", "--model", action="append", required=True)
    ap.add_argument("--coverage", type=float, action="append",
                    help="coverages to compare at [0.97, 0.975, 0.98, 0.985]")
    ap.add_argument("--frames", type=int, default=None, help="at most this many a sequence")
    args = ap.parse_args()
    coverages = args.coverage or [0.97, 0.975, 0.98, 0.985]
    sequences = evaluation.read_sequences(args.data, args.frames)
    print(f"TEPE (m) at equal coverage, {args.data}, {len(sequences)} sequences")
    print(f"{'model':24s}" + "".join(f"{100 * c:>10.1f} %" for c in coverages))
    for model in args.model:
        frames = stream(model, sequences)
        print(f"{model:24s}" + "".join(f"{tepe_at(frames, c)[1]:>12.5f}" for c in coverages),
              flush=True)


if __name__ == "__main__":
    main()
