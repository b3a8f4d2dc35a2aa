"""TEPE at equal coverage: every method's validity threshold moved so that it keeps the same
share of the ground-truth-valid pixels, so that no method's TEPE gains from a mask that
keeps more or fewer pixels (docs/DEPTH.md §4). Evaluation only: nothing here is shipped.

Each model streams every sequence of DATA through the OpenCL engine with min_confidence 0
(every usable pixel keeps its depth and confidence, so any coverage up to the usable pixels'
can be asked for, above the model's own too); `metrics.TepeCoveragePool` then keeps, per
coverage c, the pixels at or above the confidence that c of the pooled ground-truth-valid
pixels reach, and averages TEPE (the release metric) of that delivered depth over the
frames with a predecessor.

    python bench/tepe_coverage.py data/dvtof-test/test -m glrun-dvtof -m giga-tof-st-dvtof
"""
from __future__ import annotations

import argparse

from giga_tof_train import evaluation, metrics

from giga_tof_cl import Engine


def pool(model, sequences, coverages) -> metrics.TepeCoveragePool:
    """Every frame of `sequences` streamed through the model's engine, pooled."""
    frames = metrics.TepeCoveragePool(coverages)
    with Engine(model, min_confidence=0.0) as engine:
        for seq in sequences:
            engine.reset()
            for t, frame in enumerate(seq.frames):
                gt, flow, _ = evaluation.ground_truth(frame, seq.name)
                out = engine.denoise(frame)
                frames.add(out["depth"], out["valid"], gt, out["confidence"],
                           flow if t else None)
    return frames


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
        frames = pool(model, sequences, coverages)
        print(f"{model:24s}" + "".join(f"{frames.tepe_at(c):>12.5f}" for c in coverages),
              flush=True)


if __name__ == "__main__":
    main()
