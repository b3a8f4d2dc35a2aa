"""Ground truth from real captures, and folders of (noisy, ground-truth) pairs; numpy only.

`make_ground_truth(frames)`: N >= 2 frames of a static capture (camera and scene still)
averaged into one ground-truth frame. Per pixel and frequency, each frame's phasor
z = I + jQ is kept when |z - median| <= CLIP_SIGMAS robust standard deviations (1.4826
times the median absolute deviation of the |z - median|); the kept ones are averaged.
With independent noise the average's error falls like 1 / sqrt(N). Its depth is the
averaged I/Q unwrapped per pixel (sensors.unwrap_iq, within the sensor's range); a pixel
is valid where it decodes and at least half of the frames were kept there.

A capture in which the scene or camera moved is refused: the median phasor of the first
third of the frames and that of the last third are compared, in units of the noise that
the frame-to-frame differences show (a slow drift barely changes those); where more than
MOVING_SHARE of the lit pixels differ by more than MOVING_SIGMAS, it moved.

A pairs folder (docs/DATA.md, "Your own data") holds `noisy/` and `gt/`, frame files in
any frame format the readers know (io.read_frame; the noisy ones in a named format, e.g. the
authors' giga9, with `fmt`). A noisy frame's ground truth is the gt
frame of the same name without its suffix (noisy/a.raw -> gt/a.exr); a `gt/` of a single
frame is the ground truth of every noisy frame (one static scene). The noisy frames are
one stream in natural order. Ground-truth frames are I/Q frames; their depth and validity
come from channels gt.depth / gt.valid where present (make-gt writes both), else from
their I/Q as above. A folder of pairs folders holds several sequences.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from giga_tof_cl import io, sensors
from giga_tof_cl.errors import InputError

MIN_FRAMES = 2
CLIP_SIGMAS = 3.0
MOVING_SIGMAS = 6.0
MOVING_SHARE = 0.02
MAD_TO_SIGMA = 1.4826          # standard deviation per median absolute deviation (normal)
NOISY, GT = "noisy", "gt"


def _median_phasor(z: np.ndarray) -> np.ndarray:
    """The per-component median over axis 0 of complex phasors (an outlier frame does not
    move it)."""
    return np.median(z.real, axis=0) + 1j * np.median(z.imag, axis=0)


def robust_mean(iq: np.ndarray, clip: float = CLIP_SIGMAS):
    """iq (N, F, 2, H, W) -> (mean (F, 2, H, W) of the phasors within `clip` robust standard
    deviations of their median, kept (F, H, W): how many frames each mean holds)."""
    z = iq[:, :, 0].astype(np.float64) + 1j * iq[:, :, 1].astype(np.float64)
    centre = _median_phasor(z)
    distance = np.abs(z - centre)
    spread = MAD_TO_SIGMA * np.median(distance, axis=0)
    # all frames equal at a pixel (a spread of 0): nothing there is an outlier
    keep = (distance <= clip * spread) | (spread == 0)
    kept = keep.sum(axis=0)
    mean = np.where(keep, z, 0).sum(axis=0) / np.maximum(kept, 1)
    return np.stack([mean.real, mean.imag], axis=1).astype(np.float32), kept


def moved_share(iq: np.ndarray) -> float:
    """The share of the lit pixels whose median phasor changed between the first and the last
    third of the frames by more than MOVING_SIGMAS noise units (module docstring); 0 for
    fewer than 6 frames (the thirds are too short to tell)."""
    n = iq.shape[0]
    if n < 6:
        return 0.0
    z = iq[:, :, 0].astype(np.float64) + 1j * iq[:, :, 1].astype(np.float64)
    third = n // 3
    change = np.abs(_median_phasor(z[:third]) - _median_phasor(z[-third:]))
    # noise per frame from consecutive differences (each holds the noise twice); a median
    # of m samples scatters sqrt(pi / 2) times as much as their mean
    noise = MAD_TO_SIGMA * np.median(np.abs(np.diff(z, axis=0)), axis=0) / math.sqrt(2)
    expected = noise * math.sqrt(math.pi / 2 * 2.0 / third)
    amplitude = np.abs(z).mean(axis=0)
    lit = amplitude > 3 * noise
    moved = (change > MOVING_SIGMAS * expected) & lit
    lit_pixels = np.count_nonzero(lit.all(axis=0))
    return float(np.count_nonzero(moved.any(axis=0) & lit.all(axis=0)) / max(lit_pixels, 1))


def check_alike(frame: io.Frame, other: io.Frame, where: str, other_name: str) -> None:
    """InputError unless `frame` has the I/Q shape and frequencies of `other`."""
    if frame.iq.shape != other.iq.shape:
        raise InputError(f"{where} has I/Q of shape {frame.iq.shape}, but {other_name} "
                         f"{other.iq.shape}")
    if frame.frequencies_hz != other.frequencies_hz:
        raise InputError(f"{where} has frequencies {frame.frequencies_hz}, but {other_name} "
                         f"{other.frequencies_hz}")


def make_ground_truth(frames, max_range=None, clip: float = CLIP_SIGMAS,
                      where: str = "capture") -> io.Frame:
    """A ground-truth Frame (I/Q; channels gt.depth, gt.valid, gt.frames) from the Frames
    of a static capture (module docstring); InputError for fewer than MIN_FRAMES frames,
    frames that differ in size or frequencies, and a scene that moved."""
    frames = list(frames)
    if len(frames) < MIN_FRAMES:
        raise InputError(f"{where}: {len(frames)} frame(s); averaging needs at least "
                         f"{MIN_FRAMES} frames of a static capture (16 or more pay)")
    first = frames[0]
    for n, f in enumerate(frames[1:], 1):
        check_alike(f, first, f"{where}: frame {n}", "frame 0")
    stack = np.stack([f.iq for f in frames])
    if not np.all(np.isfinite(stack)):
        raise InputError(f"{where}: the frames hold non-finite I/Q values (NaN/Inf)")
    share = moved_share(stack)
    if share > MOVING_SHARE:
        raise InputError(f"{where}: the scene moved: {100 * share:.0f} % of the lit pixels "
                         f"changed between the first and the last third of the frames; "
                         f"ground truth needs a static capture (camera and scene still)")
    iq, kept = robust_mean(stack, clip)
    depth, _, valid = sensors.unwrap_iq(iq, first.frequencies_hz, max_range)
    valid = valid & np.all(2 * kept >= len(frames), axis=0)
    return io.Frame(iq, first.frequencies_hz,
                    {"gt.depth": np.where(valid, depth, 0).astype(np.float32),
                     "gt.valid": valid.astype(np.float32),
                     "gt.frames": kept.min(axis=0).astype(np.float32)})


# --- pairs folders -------------------------------------------------------------------------

def is_pairs_folder(path) -> bool:
    path = Path(path)
    return (path / NOISY).is_dir() and (path / GT).is_dir()


def pairs_folders(root, fmt=None) -> list[Path]:
    """The pairs folders of `root`: itself, else its sub-folders that are (sorted); [] when
    there are none: the caller then reads generated sequences, and `fmt` (the format of
    pairs folders' noisy frames) is an error. The one choice of data kind of every reader
    of a data folder."""
    root = Path(root)
    if is_pairs_folder(root):
        return [root]
    if (root / NOISY).is_dir() or (root / GT).is_dir():
        pair_files(root)           # half a pairs folder: say which half is missing
    found = [] if not root.is_dir() else sorted(
        p for p in root.iterdir() if not p.name.startswith(".") and is_pairs_folder(p))
    if not found and fmt is not None:
        raise InputError(f"{root}: --format {fmt} reads the noisy frames of pairs folders "
                         f"({NOISY}/ and {GT}/), and there are none here")
    return found


def _stem(path: Path) -> str:
    return path.name[:-len(path.suffix)] if path.suffix else path.name


def pair_files(folder, fmt=None) -> list[tuple[Path, Path]]:
    """[(noisy file, gt file)] of a pairs folder, the noisy frames in natural order; `fmt`
    names the noisy frames' format (io.FRAME_FORMATS; None: by suffix)."""
    folder = Path(folder)
    if not is_pairs_folder(folder):
        missing = NOISY if not (folder / NOISY).is_dir() else GT
        raise InputError(f"{folder}: not a pairs folder (no {missing}/ folder beside "
                         f"{GT if missing == NOISY else NOISY}/)")
    noisy, _ = io.list_frames(folder / NOISY, fmt)
    gt, _ = io.list_frames(folder / GT)
    if len(gt) == 1:
        return [(n, gt[0]) for n in noisy]
    by_stem = {}
    for g in gt:
        if _stem(g) in by_stem:
            raise InputError(f"{folder / GT}: {by_stem[_stem(g)].name} and {g.name} are both "
                             f"the ground truth of '{_stem(g)}'")
        by_stem[_stem(g)] = g
    lacking = [n.name for n in noisy if _stem(n) not in by_stem]
    if lacking:
        raise InputError(f"{folder}: noisy frame {lacking[0]} has no ground truth in {GT}/ "
                         f"(a frame of the same name; {len(lacking)} lack one)")
    stems = {_stem(n) for n in noisy}
    unused = [g.name for g in gt if _stem(g) not in stems]
    if unused:
        raise InputError(f"{folder}: ground-truth frame {unused[0]} has no noisy frame in "
                         f"{NOISY}/ ({len(unused)} without one)")
    return [(n, by_stem[_stem(n)]) for n in noisy]


def read_pair(noisy_path, gt_path, frequencies_hz=None, max_range=None, fmt=None) -> io.Frame:
    """The noisy Frame with its ground truth as channels gt.f{k}.I / gt.f{k}.Q, gt.depth and
    gt.valid (the channels the synthetic sequences' readers add)."""
    noisy = io.read_frame(noisy_path, frequencies_hz, fmt=fmt)
    gt = io.read_frame(gt_path, frequencies_hz if frequencies_hz is not None
                       else noisy.frequencies_hz)
    check_alike(gt, noisy, f"{gt_path}: the ground truth", str(noisy_path))
    if "gt.depth" in gt.channels:
        depth = np.asarray(gt.channels["gt.depth"], np.float32)
        valid = np.asarray(gt.channels.get("gt.valid", depth > 0), np.float32) > 0.5
    else:
        depth, _, valid = sensors.unwrap_iq(gt.iq, gt.frequencies_hz, max_range)
    channels = {"gt.depth": np.where(valid, depth, 0).astype(np.float32),
                "gt.valid": valid.astype(np.float32)}
    for k in range(gt.iq.shape[0]):
        channels[f"gt.f{k}.I"], channels[f"gt.f{k}.Q"] = gt.iq[k, 0], gt.iq[k, 1]
    return io.Frame(noisy.iq, noisy.frequencies_hz, channels)
