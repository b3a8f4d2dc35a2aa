"""How much giga-tof-st's temporal term gives with better motion (docs/TRAINING.md).

Streams training sequences (never the test sets) through a giga-tof-st model on the torch
reference four ways, each frequency-0 plane its own stream, and prints, per way, the
network-space MAE over the valid pixels and the temporal error |(gt_t - W gt_{t-1}) -
(out_t - W out_{t-1})| over the valid, unoccluded pixels (W: warp by the ground-truth
flow; TEPE's form in network space), averaged over the frames t >= 2:

- restart: no temporal term (every frame giga-tof's output for the model's tensors);
- model: the model as it is, its region motion (MODEL.md §8);
- zero motion: the previous output unmoved;
- true motion: the previous output warped by the ground-truth flow instead.

    python bench/st_motion_oracle.py [--model giga-tof-st-dvtof] [--data data/dvtof-train/train]
"""
from __future__ import annotations

import argparse

import numpy as np
import torch
from giga_tof_train import load_model
from giga_tof_train.models import glr_temporal, warp_reference
from giga_tof_train.synth.dataset import load_sequence as load_frames
from giga_tof_train.trainer import load_sequence, sequence_dirs

WAYS = ("restart", "model", "zero motion", "true motion")


def tensor(a):
    return torch.from_numpy(np.array(a, dtype=np.float32))[None]


def stream(model, seq, frames, flows, occluded, n):
    """{way: (mean MAE, mean temporal error)} over frames 2 .. n-1 of one sequence."""
    sigma = torch.exp(model.temporal.log_sigma)
    prev = dict.fromkeys(WAYS)
    scores = {w: ([], []) for w in WAYS}
    for t in range(n):
        x, gt = tensor(seq.noisy[t, 0]), tensor(seq.gt[t, 0])
        ref = tensor(seq.noisy[max(t - 1, 0), 0])
        outs = {"restart": model(x)}
        for way in WAYS[1:]:
            if prev[way] is None:
                outs[way] = outs["restart"]
                continue
            aux = model.forward_aux(x, ref, prev[way])
            if way == "model":
                outs[way] = aux["out"]
                continue
            moved = prev[way] if way == "zero motion" else warp_reference(prev[way], flows[t])
            outs[way] = glr_temporal(x, aux["kernel"], aux["mu"], aux["bias"],
                                     moved - aux["bias"], aux["tau"], sigma)
        valid = (tensor(seq.mask[t])[:, None] > 0.5).expand_as(x)
        if t >= 2:
            still = valid & (occluded[t][:, None] < 0.5)
            d_gt = gt - warp_reference(tensor(seq.gt[t - 1, 0]), flows[t])
            for way, out in outs.items():
                d_out = out - warp_reference(prev[way], flows[t])
                scores[way][0].append(float((out - gt).abs()[valid].mean()))
                scores[way][1].append(float((d_gt - d_out).abs()[still].mean()))
        prev = outs
    return {w: (np.mean(a), np.mean(b)) for w, (a, b) in scores.items()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="giga-tof-st-dvtof")
    ap.add_argument("--data", default="data/dvtof-train/train")
    ap.add_argument("--sequences", type=int, default=4, help="every k-th of the split's")
    ap.add_argument("--frames", type=int, default=10)
    args = ap.parse_args()
    torch.set_num_threads(1)
    model = load_model(args.model).eval()
    dirs = sequence_dirs(args.data)
    picked = dirs[::max(1, len(dirs) // args.sequences)][:args.sequences]
    results = []
    with torch.no_grad():
        for folder in picked:
            seq = load_sequence(folder)
            frames, _ = load_frames(folder)
            n = min(args.frames, len(frames))
            flows = [tensor(np.stack([f.channels["gt.flow.u"], f.channels["gt.flow.v"]]))
                     for f in frames[:n]]
            occluded = [tensor(f.channels["gt.occluded"]) for f in frames[:n]]
            results.append(stream(model, seq, frames, flows, occluded, n))
    print(f"{args.model} on {len(picked)} sequences of {args.data}, frames 2..{args.frames - 1}, "
          "frequency 0, network space")
    print(f"{'way':12s} {'MAE':>9s} {'x restart':>9s} {'temporal':>9s} {'x restart':>9s}")
    base = [np.mean([r["restart"][i] for r in results]) for i in (0, 1)]
    for way in WAYS:
        mae, temporal = (np.mean([r[way][i] for r in results]) for i in (0, 1))
        print(f"{way:12s} {mae:9.5f} {mae / base[0]:9.3f} {temporal:9.5f} {temporal / base[1]:9.3f}")


if __name__ == "__main__":
    main()
