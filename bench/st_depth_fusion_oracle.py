"""How much MAE a temporal filter of the delivered depth could win, given the true motion.

Streams training sequences (never the test sets) through the engine, one model at a time,
and filters each frame's delivered depth d_t recursively along the ground-truth flow:

    e_t = d_t + a g (D - G(D))     (high: the filter sees only the high frequencies)
    e_t = d_t + a g D              (full)
    D = W(e_{t-1}) - d_t,  g = exp(-(D - G(D))^2 / (2 s^2))  (the gate, on what it adds)

W warps by the true flow (giga_tof_cl.depth.warp), G is a Gaussian of width sigma
normalised over the pixels valid in both frames (camera motion changes depth smoothly, so
`high` leaves that change to the current frame). Prints the MAE over the pixels the model
keeps (and the ground truth holds), frames t >= 1, without and with the filter. First it
prints the correlation of the input noise (frequency 0, I) between consecutive frames at
the same scene point, which says whether the frames' noise could average out at all, and
per model how the error splits between depth edges and the rest.

    python bench/st_depth_fusion_oracle.py [--data data/dvtof-train/train] [--models glrun-dvtof,giga-tof-st-dvtof]
"""
from __future__ import annotations

import argparse
import itertools
import warnings

import numpy as np
from giga_tof_train.losses import EDGE_JUMP_M, EDGE_RADIUS
from giga_tof_train.synth.dataset import find_sequences, load_sequence

from giga_tof_cl import Engine
from giga_tof_cl.depth import warp


def gaussian(x, sigma):
    r = int(np.ceil(3 * sigma))
    k = np.exp(-np.arange(-r, r + 1) ** 2 / (2 * sigma * sigma))
    k /= k.sum()
    p = np.pad(x, r, mode="edge")
    rows = sum(k[i] * p[:, i:i + x.shape[1]] for i in range(2 * r + 1))
    return sum(k[i] * rows[i:i + x.shape[0], :] for i in range(2 * r + 1))


def delivered(model, sequences):
    """[(depth, valid, gt depth, gt valid, flow) per frame] per sequence."""
    out = []
    with Engine(model) as engine:
        for directory in sequences:
            frames, _ = load_sequence(directory)
            engine.reset()
            seq = []
            for f in frames:
                r = engine.denoise(f)
                flow = np.stack([f.channels["gt.flow.u"], f.channels["gt.flow.v"]])
                seq.append((np.where(r["valid"], r["depth"], 0.0).astype(np.float64),
                            r["valid"] > 0, f.channels["gt.depth"],
                            f.channels["gt.valid"] > 0.5, flow))
            out.append(seq)
    return out


def filtered_mae(streams, mode, a, sigma, gate):
    before, after = [], []
    for seq in streams:
        prev = prev_valid = None
        for t, (d, valid, gt, gt_valid, flow) in enumerate(seq):
            e = d
            if prev is not None:
                both = (valid & (warp(prev_valid.astype(float), flow) > 0.999)).astype(float)
                diff = (warp(prev, flow) - d) * both
                high = diff - gaussian(diff, sigma) / np.maximum(gaussian(both, sigma), 1e-6)
                add = (high if mode == "high" else diff) * both
                e = d + a * np.exp(-high ** 2 / (2 * gate ** 2)) * add
            if t >= 1:
                keep = valid & gt_valid
                before.append(np.abs(d - gt)[keep].mean())
                after.append(np.abs(e - gt)[keep].mean())
            prev, prev_valid = e, valid
    return float(np.mean(before)), float(np.mean(after))


def noise_correlation(sequences):
    """Correlation of the I noise of frequency 0 between frames t-1 (moved by the true flow)
    and t, over the valid, unoccluded pixels of every consecutive pair."""
    a, b = [], []
    for directory in sequences:
        frames, _ = load_sequence(directory)
        for prev, cur in itertools.pairwise(frames):
            flow = np.stack([cur.channels["gt.flow.u"], cur.channels["gt.flow.v"]])
            keep = (cur.channels["gt.valid"] > 0.5) & (cur.channels["gt.occluded"] < 0.5)
            a.append(warp(prev.iq[0, 0] - prev.channels["gt.f0.I"], flow)[keep])
            b.append((cur.iq[0, 0] - cur.channels["gt.f0.I"])[keep])
    return float(np.corrcoef(np.concatenate(a), np.concatenate(b))[0, 1])


def edge_split(streams, radius=EDGE_RADIUS, jump=EDGE_JUMP_M):
    """(share of the kept pixels, share of the absolute error, MAE) at depth edges (the
    valid gt depth spans more than `jump` m within `radius` px: the training loss's edge
    rule, losses.edge_pixel_weight) and elsewhere, over all frames."""
    from numpy.lib.stride_tricks import sliding_window_view
    err_sum, count = np.zeros(2), np.zeros(2)
    for seq in streams:
        for d, valid, gt, gt_valid, _ in seq:
            k = 2 * radius + 1
            padded = np.pad(np.where(gt_valid, gt, np.nan), radius, constant_values=np.nan)
            win = sliding_window_view(padded, (k, k))
            with np.errstate(invalid="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)    # all-invalid windows
                edge = np.nanmax(win, axis=(-1, -2)) - np.nanmin(win, axis=(-1, -2)) > jump
            keep = valid & gt_valid
            err = np.abs(d - gt)
            for i, where in enumerate((keep & edge, keep & ~edge)):
                err_sum[i] += err[where].sum()
                count[i] += where.sum()
    return count / count.sum(), err_sum / err_sum.sum(), err_sum / count


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="data/dvtof-train/train")
    ap.add_argument("--models", default="glrun-dvtof,giga-tof-st-dvtof")
    args = ap.parse_args()
    sequences = find_sequences(args.data)
    print(f"input noise, frames t-1 (moved) and t: correlation {noise_correlation(sequences):+.4f}")
    for model in args.models.split(","):
        streams = delivered(model, sequences)
        pixels, error, mae = edge_split(streams)
        print(f"{model:20s} depth edges: {pixels[0]:.1%} of the kept pixels, {error[0]:.1%} "
              f"of the error; MAE at edges {mae[0]:.5f} m, elsewhere {mae[1]:.5f} m", flush=True)
        for mode, a, sigma, gate in itertools.product(("high", "full"), (0.3, 0.5), (1.5, 3.0),
                                                      (0.01, 0.03)):
            if mode == "full" and sigma != 1.5:
                continue        # sigma plays no part there
            b, f = filtered_mae(streams, mode, a, sigma, gate)
            print(f"{model:20s} {mode:4s} a={a} sigma={sigma} gate={gate} m: "
                  f"MAE {b:.5f} -> {f:.5f} ({f / b:.3f}x)", flush=True)


if __name__ == "__main__":
    main()
