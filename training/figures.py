"""Figures of depth results (matplotlib, Agg backend; torch-free), reused by eval and the demo.

- `depth_error_figure`: one frame's depth maps (ground truth and each method) with one
  colormap and one shared depth scale, and their absolute error maps with one shared error
  scale (paper Fig. 4 layout);
- `xt_slice_figure`: x-t slices (paper Fig. 6): the depth along a fixed image row stacked over
  time, per method, shared scale; flicker shows as horizontal streaks;
- `preview_strip`: a fast per-frame PNG of labelled panels (PIL, no figure layout) in the
  same colormap, for the demo's per-frame previews;
- `sparsification_figure`: MAE against coverage (100 % down to 80 %) per method, the
  equal-coverage comparison of metrics.CoveragePool;
- `training_curves_figure`: training runs' logs (giga_tof_train.trainer's log.jsonl):
  training loss and validation L1 against the global step.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

COLORMAP = "turbo"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def depth_range(gt):
    """(lo, hi) of a depth scale for ground truth `gt`: its 1st and 99th percentile over the
    gt-valid pixels (0-10 m when there are none)."""
    g = np.asarray(gt)
    g = g[(g > 0.01) & (g < 10)]
    if g.size == 0:
        return 0.0, 10.0
    return float(np.percentile(g, 1)), float(np.percentile(g, 99))


def _save(fig, path):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp, dpi=100, bbox_inches="tight")
    tmp.replace(path)


def depth_error_figure(gt, preds: dict, path, title=None, max_error=None):
    """Row 1: GT and every prediction (depth, m); row 2: |pred - gt| where gt is valid (m).
    Zero (dropped) predictions show black."""
    plt = _pyplot()
    gt = np.asarray(gt, np.float64)
    lo, hi = depth_range(gt)
    valid = (gt > 0.01) & (gt < 10)
    errors = {k: np.where(valid & (p > 0), np.abs(p - gt), np.nan) for k, p in preds.items()}
    if max_error is None:
        finite = np.concatenate([e[np.isfinite(e)] for e in errors.values()] or [np.zeros(1)])
        max_error = float(np.percentile(finite, 99)) if finite.size else 0.1
        max_error = max(max_error, 1e-3)
    cols = len(preds) + 1
    fig, axes = plt.subplots(2, cols, figsize=(3.2 * cols, 5.4), squeeze=False)
    cmap = plt.get_cmap(COLORMAP).with_extremes(bad="black")
    im_d = axes[0, 0].imshow(np.where(valid, gt, np.nan), cmap=cmap, vmin=lo, vmax=hi)
    axes[0, 0].set_title("GT")
    axes[1, 0].axis("off")
    for j, (name, p) in enumerate(preds.items(), start=1):
        axes[0, j].imshow(np.where(np.asarray(p) > 0, p, np.nan), cmap=cmap, vmin=lo, vmax=hi)
        axes[0, j].set_title(name)
        im_e = axes[1, j].imshow(errors[name], cmap=cmap, vmin=0, vmax=max_error)
        axes[1, j].set_title(f"|error| {name}")
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(im_d, ax=axes[0].tolist(), shrink=0.8, label="depth (m)")
    if preds:
        fig.colorbar(im_e, ax=axes[1].tolist(), shrink=0.8, label="|error| (m)")
    if title:
        fig.suptitle(title)
    _save(fig, path)
    plt.close(fig)


def xt_slice_figure(gt_seq, preds_seq: dict, row: int, path, title=None):
    """x-t slices along image `row`: (T, W) images of GT and each method, shared scale."""
    plt = _pyplot()
    gt_seq = np.asarray(gt_seq, np.float64)
    lo, hi = depth_range(gt_seq[:, row])
    cols = len(preds_seq) + 1
    fig, axes = plt.subplots(1, cols, figsize=(3.2 * cols, 4.0), squeeze=False)
    cmap = plt.get_cmap(COLORMAP).with_extremes(bad="black")
    items = [("GT", gt_seq)] + list(preds_seq.items())
    for ax, (name, seq) in zip(axes[0], items):
        s = np.asarray(seq, np.float64)[:, row]
        im = ax.imshow(np.where(s > 0, s, np.nan), cmap=cmap, vmin=lo, vmax=hi, aspect="auto",
                       interpolation="nearest")
        ax.set_title(name)
        ax.set_xlabel("x (pixel)")
    axes[0, 0].set_ylabel("t (frame)")
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label=f"depth (m), row {row}")
    if title:
        fig.suptitle(title)
    _save(fig, path)
    plt.close(fig)


def colorize(values, lo: float, hi: float, mask=None) -> np.ndarray:
    """(H, W) values -> (H, W, 3) uint8 in COLORMAP over [lo, hi]; black where `mask` is
    False or the value is not finite. For fast per-frame previews (no figure layout)."""
    from matplotlib import colormaps

    lut = (colormaps[COLORMAP](np.linspace(0, 1, 256))[:, :3] * 255).astype(np.uint8)
    v = np.asarray(values, np.float64)
    good = np.isfinite(v) if mask is None else np.isfinite(v) & np.asarray(mask, bool)
    idx = np.clip((np.where(good, v, lo) - lo) / max(hi - lo, 1e-12) * 255, 0, 255)
    rgb = lut[idx.astype(np.uint8)]
    rgb[~good] = 0
    return rgb


def preview_strip(panels, path, depth_range, max_error):
    """One PNG of labelled panels side by side, all in COLORMAP: `panels` is a list of
    (label, values, kind) with kind 'depth' (shown over depth_range (lo, hi) m, black where
    <= 0) or 'error' (over [0, max_error] m, black where NaN). Callers pass the same
    depth_range and max_error for every frame of a sequence, so frames compare."""
    from PIL import Image, ImageDraw

    lo, hi = depth_range
    images = []
    for label, values, kind in panels:
        values = np.asarray(values, np.float64)
        if kind == "depth":
            rgb = colorize(values, lo, hi, values > 0)
            label = f"{label} [{lo:.2f}-{hi:.2f} m]"
        else:
            rgb = colorize(values, 0.0, max_error)
            label = f"{label} [0-{max_error:.2f} m]"
        image = Image.fromarray(rgb)
        draw = ImageDraw.Draw(image)
        draw.rectangle((0, 0, 8 + 6 * len(label), 13), fill=(0, 0, 0))
        draw.text((3, 1), label, fill=(255, 255, 255))
        images.append(image)
    gap = 4
    width = sum(im.width for im in images) + gap * (len(images) - 1)
    strip = Image.new("RGB", (width, max(im.height for im in images)), (255, 255, 255))
    x = 0
    for im in images:
        strip.paste(im, (x, 0))
        x += im.width + gap
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    strip.save(tmp, format="PNG", compress_level=1)
    tmp.replace(path)


def sparsification_figure(panels: dict, path, title=None):
    """One panel per entry of `panels` (panel title -> {method: curve}), a curve being
    {"coverage": [...], "MAE": [...]} (metrics.CoveragePool.result()["sparsification"]);
    points without a value (coverage above what the method keeps) are left out, and a
    method without any point is named in the legend as such."""
    plt = _pyplot()
    cols = max(len(panels), 1)
    fig, axes = plt.subplots(1, cols, figsize=(5.0 * cols, 3.8), squeeze=False)
    for ax, (name, curves) in zip(axes[0], panels.items()):
        for method, curve in curves.items():
            pts = [(100 * c, m) for c, m in zip(curve["coverage"], curve["MAE"]) if m is not None]
            if pts:
                x, y = zip(*pts)
                ax.plot(x, y, marker="o", markersize=3, label=method)
            else:
                ax.plot([], [], label=f"{method} (keeps < {100 * min(curve['coverage']):.0f} %)")
        ax.set_xlabel("coverage (% of ground-truth-valid pixels)")
        ax.set_ylabel("MAE (m)")
        ax.set_yscale("log")   # the input's MAE is several times the methods'
        ax.invert_xaxis()      # left to right: fewer pixels kept
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        if name:
            ax.set_title(name)
    if title:
        fig.suptitle(title)
    _save(fig, path)
    plt.close(fig)


def reliability_figure(rows_by_model: dict, path, title=None):
    """Per model, the confidence deciles of calibration.reliability: left, the observed
    outlier rate (|error| > 0.3 m) of each decile against its mean predicted outlier
    probability 1 - confidence (a calibrated model lies on the diagonal); right, the outlier
    rate and MAE per decile (lowest confidence first)."""
    plt = _pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(10.0, 3.8))
    floor = 1e-6   # log axes: a decile without outliers is drawn at the floor
    for model, rows in rows_by_model.items():
        predicted = [max(1.0 - r["confidence"], floor) for r in rows]
        observed = [max(r["outliers"], floor) for r in rows]
        (line,) = left.plot(predicted, observed, marker="o", markersize=4, label=model)
        right.plot(range(1, len(rows) + 1), observed, marker="o", markersize=4,
                   color=line.get_color(), label=f"{model} outliers")
        right.plot(range(1, len(rows) + 1), [r["MAE"] for r in rows], marker="s",
                   markersize=3, linestyle="--", color=line.get_color(),
                   label=f"{model} MAE (m)")
    lo = floor
    left.plot([lo, 1], [lo, 1], color="grey", linewidth=0.8)
    left.set_xscale("log")
    left.set_yscale("log")
    left.set_xlabel("predicted outlier probability (1 - mean confidence)")
    left.set_ylabel("observed outlier rate")
    right.set_yscale("log")
    right.set_xlabel("confidence decile (1 = least confident)")
    right.set_ylabel(f"outlier rate / MAE (floor {floor:g})")
    _finish_pair(plt, fig, (left, right), path, title)


def _finish_pair(plt, fig, axes, path, title):
    """Grid and legend on each of a two-panel figure's axes, the title, saved and closed."""
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    _save(fig, path)
    plt.close(fig)


def training_curves_figure(runs: dict, path, title=None):
    """runs: {label: the records of a run's log.jsonl}. Left, the training loss of each
    `train` record (each run's own loss: the panel compares a run with itself over time);
    right, the validation L1 (eq. 17, the same figure for every run) at each epoch's end
    and, as a point at step 0, the starting point's of a fine-tune (`init_val`)."""
    plt = _pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(10.0, 3.8))
    for label, records in runs.items():
        start = next((r for r in records if r["type"] == "start"), None)
        if start is None:
            continue
        per_epoch = start["steps_per_epoch"]
        train = [(r["global_step"], r["loss"]) for r in records if r["type"] == "train"]
        val = [((r["epoch"] + 1) * per_epoch, r["val_l1"]) for r in records
               if r["type"] == "val"]
        val = [(0, r["val_l1"]) for r in records if r["type"] == "init_val"] + val
        (line,) = left.plot(*zip(*train), linewidth=0.8, label=label) if train else (None,)
        if val:
            right.plot(*zip(*val), marker="o", markersize=2, label=label,
                       color=line.get_color() if line is not None else None)
    left.set_ylabel("training loss (the run's own)")
    right.set_ylabel("validation L1 (eq. 17)")
    for ax in (left, right):
        ax.set_xlabel("step")
        ax.set_yscale("log")
    _finish_pair(plt, fig, (left, right), path, title)
