"""Classical baselines of Table 1 (DATA.md, "Baselines"); numpy, torch-free.

Each baseline is a method like Engine.denoise: sensor I/Q -> dict(depth, valid, confidence).
Neither has a confidence (None): the equal-coverage metrics rank their pixels by the mask.

- `noisy`: the raw input's I/Q unwrapped (giga_tof_cl.tof.unwrap, 0-10 m; a sensor's range
  where one is given, and c / (2 f) for one frequency: giga_tof_cl.sensors.decode_range).
- `bilateral`: the libfreenect2 recipe in two stages:
  1. a 3x3 joint bilateral filter on every frequency's I/Q before unwrapping: neighbour q of
     pixel p gets the weight g(|q - p|; sigma_spatial) * exp(-D^2 / (2 sigma_range^2)) with
     D^2 the mean over frequencies of |z_q - z_p|^2 / |z_p|^2 (the phasor difference relative
     to the centre's amplitude), one weight shared by all frequencies (hence "joint");
  2. after unwrapping, an edge-aware filter that drops (marks invalid) every pixel whose 3x3
     neighbourhood spreads over more than `max_spread_rel` of its depth (max - min of the
     valid neighbours), i.e. the flying pixels between surfaces. The depth stays what
     unwrapping gave; `valid` says which pixels the filter keeps.
  The three parameters are tuned on the training split only (`tune_bilateral`); the tuned
  values and how they were found are in bilateral_params.json beside this module.
"""
from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np

from giga_tof_cl.errors import InputError
from giga_tof_cl.sensors import unwrap_iq  # (depth, confidence, valid) of sensor I/Q

PARAMS_FILE = Path(__file__).with_name("bilateral_params.json")
DEFAULT_PARAMS = {"sigma_spatial": 1.0, "sigma_range": 0.5, "max_spread_rel": 0.05}
# Tuning keeps at least this share of the pixels the noisy baseline keeps: dropping pixels
# always lowers the release's MAE (its mask ignores them), so it must not come for free.
MIN_KEPT_SHARE = 0.97


def noisy_depth(iq, freqs):
    return unwrap_iq(iq, freqs)[0]


def noisy(iq, freqs, max_range=None) -> dict:
    """The `noisy` method: the unwrapped input and its validity."""
    depth, _, valid = unwrap_iq(iq, freqs, max_range)
    return {"depth": depth, "valid": valid, "confidence": None}


def _shifted(a, dy, dx):
    """out[..., y, x] = a[..., y + dy, x + dx] with edge replication."""
    h, w = a.shape[-2:]
    pad = np.pad(a, [(0, 0)] * (a.ndim - 2) + [(1, 1), (1, 1)], mode="edge")
    return pad[..., 1 + dy:1 + dy + h, 1 + dx:1 + dx + w]


def joint_bilateral_iq(iq, sigma_spatial, sigma_range):
    """Stage 1: 3x3 joint bilateral filter of I/Q (F, 2, H, W) -> same shape, float32."""
    iq = np.asarray(iq, np.float64)
    amp2 = np.maximum(iq[:, 0] ** 2 + iq[:, 1] ** 2, 1e-6)  # (F, H, W)
    num = np.zeros_like(iq)
    den = np.zeros(iq.shape[2:])
    for dy, dx in itertools.product((-1, 0, 1), repeat=2):
        q = _shifted(iq, dy, dx)
        d2 = np.mean(((q - iq) ** 2).sum(axis=1) / amp2, axis=0)  # (H, W)
        wgt = np.exp(-(dy * dy + dx * dx) / (2 * sigma_spatial ** 2) - d2 / (2 * sigma_range ** 2))
        num += wgt * q
        den += wgt
    return (num / den).astype(np.float32)


def local_spread(depth, valid):
    """max - min of the valid depths in each 3x3 neighbourhood (0 where none)."""
    hi = np.where(valid, depth, -np.inf)
    lo = np.where(valid, depth, np.inf)
    mx, mn = hi.copy(), lo.copy()
    for dy, dx in itertools.product((-1, 0, 1), repeat=2):
        mx = np.maximum(mx, _shifted(hi, dy, dx))
        mn = np.minimum(mn, _shifted(lo, dy, dx))
    return np.where(valid, mx - mn, 0.0)


def edge_aware_keep(depth, valid, max_spread_rel):
    """Stage 2: the valid pixels whose local spread is at most max_spread_rel of their depth."""
    return valid & (local_spread(depth, valid) <= max_spread_rel * depth)


def edge_aware_drop(depth, valid, max_spread_rel):
    """Stage 2 as a depth map: pixels the filter drops set to 0."""
    return np.where(edge_aware_keep(depth, valid, max_spread_rel), depth, 0).astype(np.float32)


def bilateral(iq, freqs, params=None, max_range=None) -> dict:
    """The `bilateral` method: the filtered, unwrapped depth of every pixel, valid where
    unwrapping succeeded and the edge-aware stage keeps the pixel."""
    params = params or load_params()
    filtered = joint_bilateral_iq(iq, params["sigma_spatial"], params["sigma_range"])
    depth, _, valid = unwrap_iq(filtered, freqs, max_range)
    return {"depth": depth, "valid": edge_aware_keep(depth, valid, params["max_spread_rel"]),
            "confidence": None}


def load_params(path=PARAMS_FILE) -> dict:
    """The tuned bilateral parameters (DEFAULT_PARAMS if the file has not been written)."""
    path = Path(path)
    if not path.is_file():
        return dict(DEFAULT_PARAMS)
    return {k: float(v) for k, v in json.loads(path.read_text())["params"].items()}


# name -> method(iq, freqs) -> dict(depth, valid, confidence)
BASELINES = {"noisy": noisy, "bilateral": bilateral}


# ---------------------------------------------------------------- tuning

# 1e9 stands for "off" (a flat spatial kernel, no range term, no dropping)
GRID = {"sigma_spatial": (0.7, 1.0, 1.5, 3.0, 1e9), "sigma_range": (0.6, 1.2, 2.4, 4.8, 1e9),
        "max_spread_rel": (0.04, 0.08, 0.12, 0.16, 0.24, 1e9)}


def _dataset_info(train_dir):
    """The generating parameters of the dataset the split belongs to (None if unknown)."""
    path = Path(train_dir).parent / "dataset.json"
    if not path.is_file():
        return None
    info = json.loads(path.read_text())
    return {k: info.get(k) for k in ("generator_version", "seed", "scenes", "paths", "frames",
                                     "preset", "width", "height", "scene_seeds")}


def tune_bilateral(train_dir, max_frames=48, grid=GRID, out=PARAMS_FILE):
    """Grid search of the three parameters on frames of the training split only: minimise
    the MAE (DATA.md) subject to keeping >= MIN_KEPT_SHARE of the pixels the noisy baseline
    keeps. Frames are taken evenly from every training sequence. Writes `out` (JSON: params,
    score, how it was tuned) unless out is None; returns the params."""
    from giga_tof_train import metrics
    from giga_tof_train.synth.dataset import find_sequences, load_sequence, read_manifest

    train_dir = Path(train_dir)
    if (train_dir / "train").is_dir():  # a dataset root: its training split
        train_dir = train_dir / "train"
    seqs = find_sequences(train_dir)
    for s in seqs:
        if Path(s).parent.name in ("test", "test-edge") or Path(s).name in ("test", "test-edge"):
            raise InputError(f"{s} is a test sequence; tune on the training split only")
    per_seq = max(1, max_frames // len(seqs))
    frames = []
    for s in seqs:
        n = len(read_manifest(s)["frames"])
        idx = np.unique(np.linspace(0, n - 1, per_seq).round().astype(int))
        frames += load_sequence(s, idx)[0]
    frames = frames[:max_frames]
    gts = [f.channels["gt.depth"] for f in frames]

    def kept(depths):
        return sum(int(((g > 0.01) & (g < 10) & (d > 0) & (d < 10)).sum()) for d, g in zip(depths, gts))

    def mae(depths):
        return metrics.average([metrics.frame_metrics(d, g) for d, g in zip(depths, gts)])["MAE"]

    noisy_depths = [noisy_depth(f.iq, f.frequencies_hz) for f in frames]
    noisy_kept, noisy_mae = kept(noisy_depths), mae(noisy_depths)
    best, results = None, []
    for ss, sr in itertools.product(grid["sigma_spatial"], grid["sigma_range"]):
        unwrapped = [unwrap_iq(joint_bilateral_iq(f.iq, ss, sr), f.frequencies_hz) for f in frames]
        for t in grid["max_spread_rel"]:
            depths = [edge_aware_drop(d, v, t) for d, _, v in unwrapped]
            share, score = kept(depths) / max(noisy_kept, 1), mae(depths)
            results.append((ss, sr, t, score, share))
            if share >= MIN_KEPT_SHARE and (best is None or score < best[3]):
                best = (ss, sr, t, score, share)
    params = dict(zip(("sigma_spatial", "sigma_range", "max_spread_rel"), best[:3]))
    if out is not None:
        record = {
            "params": params,
            "tuned_on": {"train_dir": str(train_dir), "sequences": len(seqs), "frames": len(frames),
                         "dataset": _dataset_info(train_dir)},
            "method": (f"grid search {dict(grid)}; minimise mean per-frame MAE (DATA.md metrics) "
                       f"subject to keeping >= {MIN_KEPT_SHARE} of the pixels the noisy baseline "
                       "keeps"),
            "train_MAE": {"noisy": noisy_mae, "bilateral": best[3]}, "kept_share": best[4],
        }
        out = Path(out)
        tmp = out.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(record, indent=1) + "\n")
        tmp.replace(out)
    return params
