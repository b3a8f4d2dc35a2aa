"""Training of glrun, giga-tof, giga-tof-paper and giga-tof-st on (reference, current)
frame pairs.

The recipe is the paper's (§6.1): Adam, initial learning rate 1e-3, decayed x0.7 at 25, 50
and 75 % of the epochs (its 15/30/45 of 60), trained from scratch; loss `l1` (eq. (17)) or
`release` (MODEL.md §4, giga_tof_train.losses).

Samples. One sample is a (reference, current) frame pair of one sequence at one modulation
frequency (the frequencies are separate network calls with shared weights, MODEL.md §1),
the reference being `time_step` frames earlier (paper: 1; its supplementary Table 3 tries
larger steps), cut to a random `crop` x `crop` window (a multiple of 8). Inputs and targets
are network-space I/Q: `giga_tof_cl.tof.to_network` with the releases' input space
(scale 1/500, sqrt companding), which the shipped model files record.

Determinism. Every random choice of step s of epoch e (which samples, which crops) is drawn
from a generator seeded with (seed, e[, s]); nothing else is random after the seeded model
initialisation. A checkpoint therefore only needs (epoch, step), the weights and the Adam
state, and `--resume` continues the run exactly as if it had not stopped.

Data parallel. Under `torchrun` (WORLD_SIZE > 1) each process takes an equal slice of every
global batch and DDP averages the gradients (gloo on CPU, nccl on GPU). Losses are means per
sample, so the result equals one process with the same global batch, up to float rounding.

Outputs in the run folder: `log.jsonl` (one JSON object a line: start / train / val /
resume records), `last.safetensors` and `best.safetensors` (our model files; best = lowest
validation L1), `state.pt` (weights + Adam state + position, for --resume; plain tensors and
primitives, read with torch.load(weights_only=True)).
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from giga_tof_train.losses import (
    EDGE_WEIGHT,
    LOSSES,
    PHASE_DEPTH_WEIGHT,
    compute_loss,
    l1_loss,
    metres_per_radian,
    phase_chord,
)
from giga_tof_train.models import build_model, model_metadata
from torch import nn

from giga_tof_cl.errors import InputError, ModelFileError
from giga_tof_cl.layers import TEMPORAL_ARCHITECTURES
from giga_tof_cl.modelfile import (
    ARCHITECTURES,
    RELEASE_INPUT,
    check_ablation,
    normalize_ablation,
    save_model,
)

STATE_FORMAT = 1
# Config fields that must match for --resume (the rest, e.g. threads, may change).
RESUME_KEYS = ("arch", "loss", "ablation", "epochs", "steps_per_epoch", "crop", "batch",
               "time_step", "seed", "lr", "lr_decay", "weight_decay", "val_frames",
               "val_crop", "val_samples", "phase_weight", "edge_weight", "init", "select")
MAX_DEPTH_M = 10.0         # gt depth range of a valid training pixel (MODEL.md §4)
OUTLIER_M = 0.3            # a pixel whose depth is off by more than this is an outlier
MOTION_CLIP_PX = 24.0      # validation's motion error: a pixel off by more counts as 24 px
SELECT_METRICS = ("val_l1", "val_loss", "val_depth")


@dataclass
class TrainConfig:
    arch: str
    loss: str = "l1"
    ablation: str | None = None
    epochs: int = 60
    steps_per_epoch: int | None = None   # None: one pass over the training samples
    crop: int = 64
    batch: int = 8                       # global batch (all processes together)
    time_step: int = 1
    seed: int = 0
    lr: float = 1e-3
    lr_decay: float = 0.7
    weight_decay: float = 0.0
    val_frames: int = 4                  # frames held out at the end of each sequence
    val_crop: int = 128
    val_samples: int = 24
    phase_weight: float = PHASE_DEPTH_WEIGHT   # lambda_phase of the +phase losses
    edge_weight: float = EDGE_WEIGHT     # beta of the +phase losses (0: no edge weighting)
    init: str | None = None              # model file to start from (fine-tuning)
    select: str = "val_l1"               # validation figure that picks best.safetensors
    log_every: int = 10                  # steps per train record (checkpoints fall on these)
    checkpoint_every_s: float = 120.0
    threads: int | None = None

    def check(self):
        if self.arch not in ARCHITECTURES:
            raise InputError(f"unknown architecture {self.arch!r} (known: {', '.join(ARCHITECTURES)})")
        if self.loss not in LOSSES:
            raise InputError(f"unknown loss {self.loss!r} (known: {', '.join(LOSSES)})")
        self.ablation = "+".join(normalize_ablation(self.ablation) or []) or None
        if self.ablation and self.arch in ("glrun", *TEMPORAL_ARCHITECTURES):
            # giga-tof-st's switches are evaluation-only (models.GigaToFST)
            raise InputError("ablations apply to giga-tof and giga-tof-paper only")
        try:
            check_ablation(self.arch, self.ablation)
        except ModelFileError as e:
            raise InputError(str(e)) from None
        for name in ("epochs", "crop", "batch", "time_step", "val_crop", "val_samples",
                     "log_every"):
            if getattr(self, name) < 1:
                raise InputError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.steps_per_epoch is not None and self.steps_per_epoch < 1:
            raise InputError(f"--steps-per-epoch must be >= 1, got {self.steps_per_epoch}")
        if self.crop % 8 or self.val_crop % 8:
            raise InputError(f"crop sizes must be multiples of 8 (the network's H/8 grid), "
                             f"got --crop {self.crop}, val crop {self.val_crop}")
        if self.val_frames < 0:
            raise InputError(f"val_frames must be >= 0, got {self.val_frames}")
        for name in ("phase_weight", "edge_weight"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise InputError(f"--{name.replace('_', '-')} must be a finite number >= 0, got {value}")
        if self.select not in SELECT_METRICS:
            raise InputError(f"unknown selection figure {self.select!r} "
                             f"(known: {', '.join(SELECT_METRICS)})")
        if self.init is not None:
            self.init = str(Path(self.init).resolve())

    @property
    def needs_depth(self) -> bool:
        """Whether the loss needs each sample's gt depth and frequency (the +phase losses)."""
        return self.loss.endswith("+phase")

    def milestones(self) -> list[int]:
        """Epochs at which the learning rate is multiplied by lr_decay (paper: 15/30/45 of 60)."""
        return [max(1, math.floor(self.epochs * f + 0.5)) for f in (0.25, 0.5, 0.75)]

    def lr_at(self, epoch: int) -> float:
        return self.lr * self.lr_decay ** sum(epoch >= m for m in self.milestones())


# ----------------------------------------------------------------------------- data
@dataclass
class Sequence:
    """One camera path in network space. noisy, gt (T, F, 2, H, W) float32; mask (T, H, W).

    depth (T, H, W): ground-truth radial depth in metres (0 where invalid), and
    frequencies_hz (F,): the modulation frequency of each frequency index. The depth-space
    losses need both; the eq. (17) and release losses need neither.

    motion (T, 3, H, W): the ground-truth backward flow to frame t-1 (u, v in pixels) and its
    weight (1 on valid pixels with a counterpart in frame t-1, 0 elsewhere and in frame 0);
    generated data has it, a user's pairs folder has not. Validation scores giga-tof-st's
    motion with it."""
    name: str
    noisy: np.ndarray
    gt: np.ndarray
    mask: np.ndarray
    depth: np.ndarray | None = None
    frequencies_hz: tuple | None = None
    motion: np.ndarray | None = None


def sequence_from_sensor(name, noisy_iq, gt_iq, gt_depth, gt_valid, input_space=RELEASE_INPUT,
                         frequencies_hz=None):
    """Sensor-space arrays (T, F, 2, H, W), (T, H, W) -> a network-space Sequence.

    Valid training pixels: gt valid and 0 < gt depth < 10 m (the release's rule)."""
    from giga_tof_cl.tof import to_network

    scale, companding = input_space["scale"], input_space["companding"]
    mask = (np.asarray(gt_valid) > 0.5) & (gt_depth > 0) & (gt_depth < MAX_DEPTH_M)
    return Sequence(name,
                    np.ascontiguousarray(to_network(noisy_iq, scale, companding), np.float32),
                    np.ascontiguousarray(to_network(gt_iq, scale, companding), np.float32),
                    mask.astype(np.float32),
                    np.ascontiguousarray(np.where(mask, gt_depth, 0.0), np.float32),
                    None if frequencies_hz is None else tuple(float(f) for f in frequencies_hz))


def sequence_dirs(data_dir) -> list[Path]:
    """The sequence folders of a split (a folder of sequences, or one sequence).

    DATA may also be a dataset root holding train/ (then train/ is used)."""
    root = Path(data_dir)
    if not root.is_dir():
        raise InputError(f"training data {str(root)!r} is not a folder")
    if (root / "train").is_dir() and not (root / "manifest.json").is_file():
        root = root / "train"
    if (root / "manifest.json").is_file():
        return [root]
    dirs = sorted(p for p in root.iterdir() if (p / "manifest.json").is_file())
    if not dirs:
        raise InputError(f"{root}: no sequences (folders with manifest.json) found")
    return dirs


CACHE_DIR = ".train-cache"     # inside a sequence folder: its network-space arrays as .npy
CACHE_ARRAYS = ("noisy", "gt", "mask", "depth", "motion")


def motion_from_frames(frames, mask):
    """Sequence.motion from generated frames' gt.flow.u/v and gt.occluded channels, or None
    where a frame lacks them. mask (T, H, W): the valid training pixels."""
    try:
        flow = np.stack([np.stack([f.channels["gt.flow.u"], f.channels["gt.flow.v"]])
                         for f in frames]).astype(np.float32)
        occluded = np.stack([f.channels["gt.occluded"] for f in frames]) > 0.5
    except KeyError:
        return None
    weight = (mask > 0.5) & ~occluded
    weight[0] = False              # frame 0 has no predecessor
    return np.ascontiguousarray(np.concatenate([flow, weight[:, None].astype(np.float32)], 1))


def load_sequence(seq_dir, input_space=RELEASE_INPUT, cache=True) -> Sequence:
    """Read one generated sequence (giga-tof synth; clean I/Q added by its loader).

    With `cache`, the network-space arrays are kept as .npy files in SEQ/.train-cache/ and
    memory-mapped on later loads: concurrent runs then share one copy in the page cache
    and start in seconds instead of decoding every EXR again."""
    seq_dir = Path(seq_dir)
    # The key names the arrays: a cache written without one of them is rebuilt.
    key = {"input": dict(input_space), "arrays": list(CACHE_ARRAYS),
           "manifest_mtime_ns": (seq_dir / "manifest.json").stat().st_mtime_ns}
    cdir = seq_dir / CACHE_DIR
    if cache and (cdir / "key.json").is_file():
        stored = json.loads((cdir / "key.json").read_text())
        present = stored.pop("present", CACHE_ARRAYS)     # arrays the sequence has
        if stored == key:
            arrays = {n: np.load(cdir / f"{n}.npy", mmap_mode="r", allow_pickle=False)
                      for n in present}
            return Sequence(seq_dir.name, **arrays, frequencies_hz=_manifest_frequencies(seq_dir))
    from giga_tof_train.synth.dataset import load_sequence as load_frames

    frames, manifest = load_frames(seq_dir)
    if not frames:
        raise InputError(f"{seq_dir}: sequence has no frames")
    n_freq = frames[0].iq.shape[0]
    try:
        gt = np.stack([[np.stack([fr.channels[f"gt.f{k}.I"], fr.channels[f"gt.f{k}.Q"]])
                        for k in range(n_freq)] for fr in frames])
        depth = np.stack([fr.channels["gt.depth"] for fr in frames])
        valid = np.stack([fr.channels["gt.valid"] for fr in frames])
    except KeyError as e:
        raise InputError(f"{seq_dir}: frames have no ground-truth channel {e.args[0]!r}; "
                         f"training needs synthetic data with ground truth") from None
    noisy = np.stack([fr.iq for fr in frames])
    seq = sequence_from_sensor(seq_dir.name, noisy, gt, depth, valid, input_space,
                               manifest.get("frequencies_hz"))
    seq.motion = motion_from_frames(frames, seq.mask)
    if cache:
        present = [n for n in CACHE_ARRAYS if getattr(seq, n) is not None]
        try:
            cdir.mkdir(exist_ok=True)
            for name in present:
                tmp = cdir / f".{name}.{os.getpid()}.npy"
                np.save(tmp, getattr(seq, name))
                os.replace(tmp, cdir / f"{name}.npy")
            _atomic_write_text(cdir / "key.json", json.dumps({**key, "present": present}))
        except OSError:
            pass       # a read-only data folder: no cache, nothing else changes
    return seq


def load_pairs_sequence(folder, input_space=RELEASE_INPUT, frequencies_hz=None,
                        max_range=None, fmt=None) -> Sequence:
    """One pairs folder (giga_tof_cl.groundtruth: noisy/ and gt/, the user's own captures)
    as a network-space Sequence; `frequencies_hz` for frames that store none, `fmt` the
    noisy frames' format (None: by suffix)."""
    from giga_tof_train.evaluation import read_pairs_sequence

    folder = Path(folder)
    frames = list(read_pairs_sequence(folder, None, frequencies_hz, max_range, fmt).frames)
    shapes = {f.iq.shape for f in frames}
    if len(shapes) > 1:
        raise InputError(f"{folder}: frames of different shapes {sorted(shapes)}; one pairs "
                         f"folder is one sequence of one size")
    n_freq = frames[0].iq.shape[0]
    gt = np.stack([[np.stack([f.channels[f"gt.f{k}.I"], f.channels[f"gt.f{k}.Q"]])
                    for k in range(n_freq)] for f in frames])
    return sequence_from_sensor(folder.name, np.stack([f.iq for f in frames]), gt,
                                np.stack([f.channels["gt.depth"] for f in frames]),
                                np.stack([f.channels["gt.valid"] for f in frames]),
                                input_space, frames[0].frequencies_hz)


def load_training_data(data_dir, cache=True, frequencies_hz=None, max_range=None,
                       fmt=None) -> list:
    """The Sequences of DATA: the pairs folders in it (the user's captures, read afresh
    each run), else its generated sequences (sequence_dirs, cached as load_sequence)."""
    from giga_tof_cl import groundtruth

    pairs = groundtruth.pairs_folders(data_dir, fmt)
    if pairs:
        return [load_pairs_sequence(p, frequencies_hz=frequencies_hz, max_range=max_range,
                                    fmt=fmt) for p in pairs]
    return [load_sequence(d, cache=cache) for d in sequence_dirs(data_dir)]


def _manifest_frequencies(seq_dir):
    freqs = json.loads((Path(seq_dir) / "manifest.json").read_text()).get("frequencies_hz")
    return None if freqs is None else tuple(float(f) for f in freqs)


def data_spec(data_dir, sequences) -> dict:
    """What the model was trained on, for the model file's provenance."""
    spec = {"path": str(data_dir), "sequences": len(sequences),
            "frames": int(sum(s.noisy.shape[0] for s in sequences)),
            "frequencies": int(sequences[0].noisy.shape[1]),
            "size": [int(sequences[0].noisy.shape[-1]), int(sequences[0].noisy.shape[-2])]}
    if sequences[0].frequencies_hz is not None:
        spec["frequencies_hz"] = list(sequences[0].frequencies_hz)
    try:
        manifest = json.loads((sequence_dirs(data_dir)[0] / "manifest.json").read_text())
        for key in ("preset", "frequencies_hz", "generator_version", "noise", "edge_noise"):
            if key in manifest:
                spec[key] = manifest[key]
        spec["seeds"] = [json.loads((d / "manifest.json").read_text()).get("seed")
                         for d in sequence_dirs(data_dir)]
    except (InputError, OSError, ValueError):
        pass
    return spec


class PairSampler:
    """Training and validation samples (sequence, frame t, frequency) and their batches.

    The last `val_frames` frames of every sequence are held out: no training sample uses
    them as current or reference frame. Training current frames t start at `time_step`
    (the reference t - time_step must exist)."""

    def __init__(self, sequences, cfg: TrainConfig):
        self.sequences = sequences
        self.cfg = cfg
        h, w = sequences[0].noisy.shape[-2:]
        for s in sequences:
            if s.noisy.shape[1:] != sequences[0].noisy.shape[1:]:
                raise InputError(f"sequence {s.name} has frames of shape {s.noisy.shape[1:]}, "
                                 f"expected {sequences[0].noisy.shape[1:]} like the others")
        # gt depth and frequencies ride along with every batch where all sequences have them
        self.with_depth = all(s.depth is not None and s.frequencies_hz is not None
                              for s in sequences)
        if cfg.needs_depth and not self.with_depth:
            missing = next(s.name for s in sequences if s.depth is None or s.frequencies_hz is None)
            raise InputError(f"--loss {cfg.loss} needs gt depth and the modulation frequencies; "
                             f"sequence {missing} has none")
        # the ground-truth motion rides along where every sequence has it (to the previous
        # frame: it scores giga-tof-st's motion when the reference is that frame)
        self.with_motion = (cfg.time_step == 1
                            and all(s.motion is not None for s in sequences))
        for s in sequences:
            if s.frequencies_hz is not None and len(s.frequencies_hz) != s.noisy.shape[1]:
                raise InputError(f"sequence {s.name}: {len(s.frequencies_hz)} frequencies listed "
                                 f"for {s.noisy.shape[1]} frequency channels")
        if cfg.crop > min(h, w):
            raise InputError(f"--crop {cfg.crop} is larger than the frames ({w}x{h})")
        self.val_crop = min(cfg.val_crop, (min(h, w) // 8) * 8)
        n_freq = sequences[0].noisy.shape[1]
        train, val = [], []
        for si, s in enumerate(sequences):
            n_train = s.noisy.shape[0] - cfg.val_frames
            for t in range(cfg.time_step, s.noisy.shape[0]):
                # A held-out current frame may take a training frame as its reference input.
                (train if t < n_train else val).extend((si, t, f) for f in range(n_freq))
        if not train:
            raise InputError(f"no training pairs: sequences too short for time step "
                             f"{cfg.time_step} and {cfg.val_frames} held-out frames")
        self.train = np.array(train, dtype=np.int64)
        if val:
            pick = np.linspace(0, len(val) - 1, min(cfg.val_samples, len(val))).round().astype(int)
            self.val = np.array(val, dtype=np.int64)[np.unique(pick)]
        else:
            self.val = np.zeros((0, 3), dtype=np.int64)
        self.steps_per_epoch = cfg.steps_per_epoch or max(1, len(self.train) // cfg.batch)
        self._order_epoch, self._order = None, None

    def _epoch_order(self, epoch):
        """Sample indices of one epoch: concatenated permutations seeded by (seed, epoch)."""
        if self._order_epoch != epoch:
            rng = np.random.default_rng([self.cfg.seed, epoch])
            need = self.steps_per_epoch * self.cfg.batch
            reps = math.ceil(need / len(self.train))
            self._order = np.concatenate([rng.permutation(len(self.train)) for _ in range(reps)])
            self._order_epoch = epoch
        return self._order

    def train_batch(self, epoch, step, rank=0, world=1):
        """This process's slice of global batch `step` of `epoch`: (x_t, x_ref, gt, mask,
        depth, freq_hz, motion); depth (B, 1, c, c), freq_hz (B,) and motion (B, 3, c, c)
        are None without them."""
        gb = self.cfg.batch
        idx = self._epoch_order(epoch)[step * gb:(step + 1) * gb]
        rng = np.random.default_rng([self.cfg.seed, epoch, step])
        h, w = self.sequences[0].noisy.shape[-2:]
        c = self.cfg.crop
        ys = rng.integers(0, h - c + 1, size=gb)
        xs = rng.integers(0, w - c + 1, size=gb)
        part = slice(rank * gb // world, (rank + 1) * gb // world)
        return self._gather(self.train[idx[part]], ys[part], xs[part], c)

    def val_batches(self, batch, rank=0, world=1):
        """This process's share of the fixed validation samples (centre crops), in batches."""
        h, w = self.sequences[0].noisy.shape[-2:]
        c = self.val_crop
        mine = self.val[rank::world]
        for i in range(0, len(mine), batch):
            chunk = mine[i:i + batch]
            n = len(chunk)
            yield self._gather(chunk, np.full(n, (h - c) // 2), np.full(n, (w - c) // 2), c)

    def _gather(self, samples, ys, xs, c):
        cur, ref, gt, mask, depth, freq, motion = [], [], [], [], [], [], []
        dt = self.cfg.time_step
        for (si, t, f), y, x in zip(samples, ys, xs):
            s = self.sequences[si]
            win = (slice(y, y + c), slice(x, x + c))
            cur.append(s.noisy[t, f][(slice(None),) + win])
            ref.append(s.noisy[t - dt, f][(slice(None),) + win])
            gt.append(s.gt[t, f][(slice(None),) + win])
            mask.append(s.mask[t][win][None])
            if self.with_depth:
                depth.append(s.depth[t][win][None])
                freq.append(s.frequencies_hz[f])
            if self.with_motion:
                motion.append(s.motion[t][(slice(None),) + win])
        as_tensor = lambda arrs: torch.from_numpy(np.ascontiguousarray(np.stack(arrs)))
        return (as_tensor(cur), as_tensor(ref), as_tensor(gt), as_tensor(mask),
                as_tensor(depth) if self.with_depth else None,
                torch.tensor(freq, dtype=torch.float64) if self.with_depth else None,
                as_tensor(motion) if self.with_motion else None)


# ----------------------------------------------------------------------------- model + loss
class LossModel(nn.Module):
    """The network and its loss in one module, so DDP wraps the whole training forward
    (forward_aux gives the loss its auxiliary maps). Returns per-sample losses (B,)."""

    def __init__(self, model, loss, phase_weight=PHASE_DEPTH_WEIGHT, edge_weight=EDGE_WEIGHT):
        super().__init__()
        self.model = model
        self.loss = loss
        self.phase_weight, self.edge_weight = phase_weight, edge_weight

    def forward(self, x_t, x_ref, gt, mask, depth=None, freq_hz=None):
        return self.losses(x_t, x_ref, gt, mask, depth, freq_hz)[0]

    def losses(self, x_t, x_ref, gt, mask, depth=None, freq_hz=None):
        """-> (training loss per sample, L1 of eq. (17) per sample, network output, aux).

        giga-tof-st (MODEL.md §8): the reference frame is first denoised as a restart frame
        (its own reference, no previous output; no gradient), and that output is the
        current frame's previous output, as in a stream's second frame."""
        arch = self.model.architecture
        if arch == "glrun":
            aux = self.model.forward_aux(x_t)
        elif arch in TEMPORAL_ARCHITECTURES:
            with torch.no_grad():
                ref_out = self.model(x_ref)
            aux = self.model.forward_aux(x_t, x_ref, ref_out)
        else:
            aux = self.model.forward_aux(x_t, x_ref)
        out = aux["out"]
        loss = compute_loss(self.loss, out, gt, mask, aux, depth=depth, freq_hz=freq_hz,
                            phase_weight=self.phase_weight, edge_weight=self.edge_weight)
        return loss, l1_loss(out, gt, mask), out, aux


def motion_error_px(flow, motion):
    """End-point error |flow - gt flow| in pixels, (B, 1, H, W): flow (B, 2, H', W') a
    full-resolution motion (x first; cropped to motion's size), motion (B, 3, H, W) a
    batch's ground-truth backward flow (u, v) and its weight (Sequence.motion)."""
    h, w = motion.shape[-2:]
    return (flow[:, :, :h, :w] - motion[:, :2]).norm(dim=1, keepdim=True)


def depth_figures(out, gt, mask, freq_hz):
    """Per sample (B,) x 2: the mean depth-space phase error r_f * chord (m) over the valid
    pixels, and the fraction of valid pixels whose wrapped phase error is a depth error
    above OUTLIER_M at the sample's frequency (r_f * |dphi|, dphi from atan2: exact)."""
    count = mask.sum(dim=(1, 2, 3)).clamp_min(1)
    r = metres_per_radian(freq_hz.to(out.dtype)).view(-1, 1, 1, 1)
    depth_err = (r * phase_chord(out, gt) * mask).sum(dim=(1, 2, 3)) / count
    cross = out[:, 0:1] * gt[:, 1:2] - out[:, 1:2] * gt[:, 0:1]
    dot = (out * gt).sum(dim=1, keepdim=True)
    outlier = (r * torch.atan2(cross, dot).abs() > OUTLIER_M).to(out.dtype)
    return depth_err, (outlier * mask).sum(dim=(1, 2, 3)) / count


# ----------------------------------------------------------------------------- files
def _atomic_torch_save(obj, path: Path):
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _atomic_write_text(path: Path, text: str):
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def read_log(path) -> list[dict]:
    path = Path(path)
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _before(record, epoch, step) -> bool:
    """Whether a log record was written before the checkpoint at (epoch, step)."""
    if record["type"] == "train":
        return (record["epoch"], record["step"]) <= (epoch, step)
    if record["type"] == "val":            # written when its epoch ended
        return record["epoch"] < epoch
    return True


# ----------------------------------------------------------------------------- trainer
class Trainer:
    def __init__(self, cfg: TrainConfig, sequences, out_dir, *, data_info=None, command=None,
                 resume=False):
        cfg.check()
        self.cfg = cfg
        self.out = Path(out_dir)
        self.data_info = data_info or {}
        self.command = command or " ".join(sys.argv)
        self.rank, self.world, self.device = _distributed_setup()
        if cfg.batch % self.world:
            raise InputError(f"--batch {cfg.batch} is not divisible by the {self.world} processes")
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        self.sampler = PairSampler(sequences, cfg)
        self.state_path = self.out / "state.pt"
        self.log_path = self.out / "log.jsonl"
        if self.state_path.exists() and not resume:
            raise InputError(f"{self.out} already holds a run (state.pt); pass --resume to "
                             f"continue it or choose another --out")
        if resume and not self.state_path.exists():
            raise InputError(f"--resume: {self.state_path} does not exist")

        torch.manual_seed(cfg.seed)
        self.model = build_model(cfg.arch, ablation=cfg.ablation)
        self.init_info = _load_init(self.model, cfg) if cfg.init else None
        if cfg.arch in TEMPORAL_ARCHITECTURES and not resume and (
                self.init_info is None or self.init_info["architecture"] != cfg.arch):
            sigma = residual_sigma(self.model, self.sampler)
            init_temporal(self.model, sigma)
            self.init_info = {**(self.init_info or {}), "temporal": {"sigma": sigma}}
        self.model = self.model.to(self.device)
        self.loss_model = LossModel(self.model, cfg.loss, cfg.phase_weight, cfg.edge_weight)
        if self.world > 1:
            self.step_model = nn.parallel.DistributedDataParallel(
                self.loss_model, device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=bool(cfg.ablation))
        else:
            self.step_model = self.loss_model
        self.optimizer = torch.optim.Adam(parameter_groups(self.model), lr=cfg.lr,
                                          weight_decay=cfg.weight_decay)
        self.epoch, self.step, self.best_val, self.elapsed = 0, 0, math.inf, 0.0
        self.best_epoch = None
        self._val_flow = None     # validate: the motion's figures, scored once
        if resume:
            self._load_state()
        else:
            if self.rank == 0:
                self.out.mkdir(parents=True, exist_ok=True)
                self.log_path.unlink(missing_ok=True)
                self._log({"type": "start", "config": dataclasses.asdict(cfg),
                           "data": self.data_info, "command": self.command,
                           "world_size": self.world, "init": self.init_info,
                           "train_samples": len(self.sampler.train),
                           "val_samples": len(self.sampler.val),
                           "steps_per_epoch": self.sampler.steps_per_epoch})
            if self.init_info is not None:
                # The starting point's validation figures: what the fine-tune must beat.
                self._log({"type": "init_val", **self.validate()})

    # --- state
    def _state(self) -> dict:
        return {"format": STATE_FORMAT, "config": dataclasses.asdict(self.cfg),
                "epoch": self.epoch, "step": self.step, "best_val": self.best_val,
                "best_epoch": self.best_epoch, "elapsed_s": self.elapsed,
                "model": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
                "optimizer": self.optimizer.state_dict(), "torch_rng": torch.get_rng_state()}

    def _load_state(self):
        state = torch.load(self.state_path, map_location="cpu", weights_only=True)
        if state.get("format") != STATE_FORMAT:
            raise InputError(f"{self.state_path}: unsupported state format {state.get('format')!r}")
        saved = state["config"]
        now = dataclasses.asdict(self.cfg)
        defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
        for key in RESUME_KEYS:
            # a run saved before a setting existed ran with its default
            if saved.get(key, defaults[key]) != now[key]:
                raise InputError(f"--resume: {key} was {saved.get(key)!r} in the run, "
                                 f"now {now[key]!r}; resume with the run's settings")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["torch_rng"])
        self.epoch, self.step = state["epoch"], state["step"]
        self.best_val, self.best_epoch = state["best_val"], state["best_epoch"]
        self.elapsed = state["elapsed_s"]
        if self.rank == 0:
            # Drop log records written after the checkpoint: the resumed run rewrites them.
            keep = [r for r in read_log(self.log_path) if _before(r, self.epoch, self.step)]
            _atomic_write_text(self.log_path, "".join(json.dumps(r) + "\n" for r in keep))
            self._log({"type": "resume", "epoch": self.epoch, "step": self.step,
                       "command": self.command, "world_size": self.world})

    def _save_state(self):
        if self.rank == 0:
            _atomic_torch_save(self._state(), self.state_path)
            self._save_model(self.out / "last.safetensors")

    def _save_model(self, path, val=None):
        provenance = {"source": "fine-tuned" if self.cfg.init else "trained",
                      "command": self.command, "data": self.data_info,
                      "config": dataclasses.asdict(self.cfg), "epoch": self.epoch,
                      "step": self.step}
        if self.init_info is not None:
            provenance["init"] = self.init_info
        if val is not None:
            provenance["validation"] = val
        model = self.model
        from giga_tof_train.models import to_tensors
        save_model(path, to_tensors(model), model_metadata(model, provenance))

    def _log(self, record):
        if self.rank == 0:
            with open(self.log_path, "a") as f:
                f.write(json.dumps(record) + "\n")

    # --- loop
    def _global_mean(self, value: torch.Tensor) -> float:
        if self.world > 1:
            value = value.detach().clone()
            dist.all_reduce(value)
            value /= self.world
        return float(value.detach())

    def validate(self) -> dict:
        """On the fixed held-out samples: L1 (eq. 17), the training loss and, where the data
        has gt depth and frequencies, the depth-space figures of `depth_figures`
        (val_depth in metres, val_outliers a fraction of the valid pixels); for giga-tof-st
        on data with ground-truth motion, the motion's mean end-point error val_flow_px and
        that of no motion at all, val_flow_zero_px (pixels, each clipped at MOTION_CLIP_PX,
        over the weighted pixels of motion_error_px). The motion (the region motion of the
        two input frames) has no parameters, so on these fixed samples its figures are the
        same every epoch: they are scored on the first call and kept."""
        sums = torch.zeros(8, dtype=torch.float64)
        with_flow = self.sampler.with_motion and self.cfg.arch in TEMPORAL_ARCHITECTURES
        score_flow = with_flow and self._val_flow is None
        self.model.eval()
        with torch.no_grad():
            for batch in self.sampler.val_batches(self.cfg.batch, self.rank, self.world):
                x_t, x_ref, gt, mask, depth, freq, motion = (
                    None if v is None else v.to(self.device) for v in batch)
                loss, l1, out, aux = self.loss_model.losses(x_t, x_ref, gt, mask, depth, freq)
                if freq is not None:
                    depth_err, outliers = (v.sum() for v in depth_figures(out, gt, mask, freq))
                else:
                    depth_err = outliers = torch.tensor(math.nan)
                flow = torch.zeros(3, dtype=torch.float64)
                if score_flow:
                    weight = motion[:, 2:3]
                    errors = [motion_error_px(f, motion).clamp_max(MOTION_CLIP_PX) * weight
                              for f in (aux["flow"], torch.zeros_like(motion[:, :2]))]
                    flow = torch.stack([e.sum() for e in errors] + [weight.sum()]).double().cpu()
                sums += torch.cat([torch.stack([l1.sum().double().cpu(), loss.sum().double().cpu(),
                                                depth_err.double().cpu(), outliers.double().cpu(),
                                                torch.tensor(float(len(x_t)), dtype=torch.float64)]),
                                   flow])
        self.model.train()
        if self.world > 1:
            dist.all_reduce(sums)
        n = max(float(sums[4]), 1.0)
        val = {"val_l1": float(sums[0]) / n, "val_loss": float(sums[1]) / n}
        if self.sampler.with_depth:
            val.update(val_depth=float(sums[2]) / n, val_outliers=float(sums[3]) / n)
        if score_flow:
            pixels = max(float(sums[7]), 1.0)
            self._val_flow = {"val_flow_px": float(sums[5]) / pixels,
                              "val_flow_zero_px": float(sums[6]) / pixels}
        if with_flow:
            val.update(self._val_flow)
        return {**val, "val_samples": int(sums[4])}

    def fit(self, stop_after_steps: int | None = None, progress: bool = True) -> list[dict]:
        """Train until cfg.epochs (or `stop_after_steps` more steps: a simulated kill).
        Returns the log records."""
        cfg, spe = self.cfg, self.sampler.steps_per_epoch
        total = cfg.epochs * spe
        done = self.epoch * spe + self.step
        bar = None
        if progress and self.rank == 0:
            from tqdm import tqdm
            bar = tqdm(total=total, initial=done, unit="step", dynamic_ncols=True,
                       mininterval=1.0 if sys.stderr.isatty() else 30.0,
                       desc=f"{cfg.arch}{'/' + cfg.ablation if cfg.ablation else ''}")
        steps_run, window = 0, []
        t_last_ckpt = time.monotonic()
        self.model.train()
        while self.epoch < cfg.epochs:
            lr = cfg.lr_at(self.epoch)
            for group in self.optimizer.param_groups:
                group["lr"] = lr * group.get("lr_scale", 1.0)   # states saved before groups had one
            while self.step < spe:
                t0 = time.monotonic()
                batch = self.sampler.train_batch(self.epoch, self.step, self.rank, self.world)
                # the ground-truth motion (last) only scores validation
                inputs = [None if v is None else v.to(self.device) for v in batch[:-1]]
                self.optimizer.zero_grad(set_to_none=True)
                loss = self.step_model(*inputs).mean()
                loss.backward()
                self.optimizer.step()
                window.append(self._global_mean(loss))
                self.step += 1
                steps_run += 1
                self.elapsed += time.monotonic() - t0
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(epoch=self.epoch, loss=f"{window[-1]:.4f}", lr=f"{lr:.2e}",
                                    refresh=False)
                if self.step % cfg.log_every == 0 or self.step == spe:
                    self._log({"type": "train", "epoch": self.epoch, "step": self.step,
                               "global_step": self.epoch * spe + self.step,
                               "loss": float(np.mean(window)), "lr": lr,
                               "elapsed_s": round(self.elapsed, 2)})
                    window = []
                    if self.step < spe and time.monotonic() - t_last_ckpt > cfg.checkpoint_every_s:
                        self._save_state()
                        t_last_ckpt = time.monotonic()
                if stop_after_steps is not None and steps_run >= stop_after_steps:
                    if window:   # keep checkpoints on record boundaries
                        raise ValueError("stop_after_steps must end on a log_every boundary")
                    self._save_state()
                    if bar is not None:
                        bar.close()
                    return read_log(self.log_path) if self.rank == 0 else []
            val = self.validate()
            self.epoch, self.step = self.epoch + 1, 0
            if cfg.select not in val:
                raise InputError(f"--select {cfg.select}: the validation data gives no such figure")
            improved = val[cfg.select] < self.best_val
            if improved:
                self.best_val, self.best_epoch = val[cfg.select], self.epoch
                if self.rank == 0:
                    self._save_model(self.out / "best.safetensors", val)
            self._log({"type": "val", "epoch": self.epoch - 1, **val, "best": improved,
                       "elapsed_s": round(self.elapsed, 2)})
            if bar is not None:
                bar.write(f"epoch {self.epoch}/{cfg.epochs}: val L1 {val['val_l1']:.5f}"
                          f"{' (best)' if improved else ''}")
            self._save_state()
            t_last_ckpt = time.monotonic()
        if bar is not None:
            bar.close()
        return read_log(self.log_path) if self.rank == 0 else []


def _file_sha256(path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# giga-tof-st's temporal tensors learn at this multiple of the learning rate: they start
# far from where they end (measured at 2e-4: tau's head bias moved 0.02 in 600 steps).
TEMPORAL_LR_SCALE = 10.0


def parameter_groups(model) -> list[dict]:
    """Adam's parameter groups, each with its multiple of the learning rate (lr_scale):
    one group, or for giga-tof-st the temporal tensors apart at TEMPORAL_LR_SCALE."""
    named = list(model.named_parameters())
    temporal = [p for n, p in named if n.startswith("temporal.")]
    rest = [p for n, p in named if not n.startswith("temporal.")]
    groups = [{"params": rest, "lr_scale": 1.0}]
    if temporal:
        groups.append({"params": temporal, "lr_scale": TEMPORAL_LR_SCALE})
    return groups


def residual_sigma(model, sampler: PairSampler, frames: int = 8) -> float:
    """The gate width the temporal term starts from (MODEL.md §8.2): sqrt(2) x the robust
    standard deviation (1.4826 x MAD) of out - gt of `model` run as a restart frame on
    `frames` training frames spread over the sequences (frequency 0), i.e. the spread of
    the difference of two such outputs of one unmoved point."""
    diffs = []
    with torch.no_grad():
        for i in range(frames):
            s = sampler.sequences[i * len(sampler.sequences) // frames]
            t = (i * 7) % (s.noisy.shape[0] - sampler.cfg.val_frames)
            x = torch.from_numpy(np.array(s.noisy[t, 0]))[None]
            out = model(x)[0].numpy()
            valid = np.asarray(s.mask[t]) > 0.5
            diffs.append((out - np.asarray(s.gt[t, 0]))[:, valid].ravel())
    d = np.concatenate(diffs)
    return float(math.sqrt(2) * 1.4826 * np.median(np.abs(d - np.median(d))))


TEMPORAL_BIAS_INIT = -math.log(7.0)     # sigmoid = 1/8: tau starts at conf / 8


def init_temporal(model, sigma: float) -> None:
    """MODEL.md §8.2: the starting point of the temporal term: the gate width `sigma`,
    tau = conf / 8 (head bias) with small head weights, a term that starts weak and
    uniform (measured: it then neither helps nor harms) and that training shapes."""
    with torch.no_grad():
        model.temporal.log_sigma.fill_(math.log(sigma))
        model.temporal[1].weight.mul_(0.1)
        model.temporal[1].bias.fill_(TEMPORAL_BIAS_INIT)


def _load_init(model, cfg: TrainConfig) -> dict:
    """Load the weights of model file cfg.init into `model` (the fine-tuning start) after
    checking that it is the same network: architecture, ablation (or none: an ablated run
    may start from the whole model), constants, input space.
    giga-tof-st may start from a giga-tof file: its tensors, and the temporal ones of the
    fresh model (then set by init_temporal).
    -> its provenance record: path, sha256, architecture and the file's own provenance."""
    from giga_tof_train.models import from_tensors

    from giga_tof_cl.errors import GigaTofError
    from giga_tof_cl.modelfile import load_model as read_model_file

    path = Path(cfg.init)
    if not path.is_file():
        raise InputError(f"--init {cfg.init}: no such model file")
    try:
        tensors, metadata = read_model_file(path)
    except GigaTofError as e:
        raise InputError(f"--init {cfg.init}: {e}") from None
    arch = metadata.get("architecture")
    extends = cfg.arch in TEMPORAL_ARCHITECTURES and arch == "giga-tof"
    if arch != cfg.arch and not extends:
        raise InputError(f"--init {cfg.init} holds a {arch} model, not --arch {cfg.arch}")
    # An ablated run may start from the whole model (ablated models keep its full tensor
    # set): Table 2's equal-schedule fine-tunes.
    if (metadata.get("ablation") or None) not in (None, model.ablation or None):
        raise InputError(f"--init {cfg.init} has ablation {metadata.get('ablation')!r}, "
                         f"the run {model.ablation!r}")
    if dict(metadata.get("input", {})) != dict(RELEASE_INPUT):
        raise InputError(f"--init {cfg.init} expects input space {metadata.get('input')}, "
                         f"the trainer feeds {RELEASE_INPUT}")
    from giga_tof_cl.modelfile import DEFAULT_CONSTANTS

    constants = {**DEFAULT_CONSTANTS, **(metadata.get("constants") or {})}
    if constants != dict(model.constants):
        raise InputError(f"--init {cfg.init} has constants {constants}, "
                         f"the trainer builds {model.constants}")
    if extends:
        fresh = {k: v.detach().numpy().copy() for k, v in model.state_dict().items()
                 if k.startswith("temporal.")}
        tensors = {**tensors, **fresh}
    from_tensors(model, tensors)
    prov = metadata.get("provenance") or {}
    return {"path": str(path), "sha256": _file_sha256(path), "architecture": arch,
            "provenance": {k: prov[k] for k in ("source", "command", "config", "epoch", "step",
                                                "validation") if k in prov}}


def _distributed_setup():
    """(rank, world, device). Initialises the process group under torchrun (WORLD_SIZE > 1)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    use_cuda = torch.cuda.is_available()
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if use_cuda else "gloo")
    rank = dist.get_rank() if world > 1 else 0
    if use_cuda:
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        device = torch.device("cuda", local)
    else:
        device = torch.device("cpu")
    return rank, world, device


def train(data_dir, out_dir, cfg: TrainConfig, *, resume=False, command=None, progress=True,
          cache=True, frequencies_hz=None, max_range=None, fmt=None):
    """Load DATA (a split folder of generated sequences, or pairs folders of the user's own
    captures: load_training_data), train, return the log records."""
    cfg.check()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    sequences = load_training_data(data_dir, cache, frequencies_hz, max_range, fmt)
    trainer = Trainer(cfg, sequences, out_dir, data_info=data_spec(data_dir, sequences),
                      command=command, resume=resume)
    try:
        return trainer.fit(progress=progress)
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
