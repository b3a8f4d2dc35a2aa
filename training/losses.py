"""Training losses, computed in network space (MODEL.md §1) per sample.

Every loss returns one value per sample of the batch (a sample = one frame pair at one
modulation frequency, one crop). The trainer averages them over the global batch; keeping
the per-sample normalisation makes data-parallel training (each process averages its share,
DDP averages the gradients) equal to one process with the same global batch.

- `l1`: the paper's eq. (17): sum over the I and Q channels of |out - gt|, averaged over
  the valid ground-truth pixels V of the sample.
- `release`: the composite loss of the authors' code (MODEL.md §4):
      e = min(|out - gt|, 0.15) on valid pixels (gt depth in (0, 10) m)
      0.7 mean(e) + 0.3 mean(conf * e)          conf upsampled, not back-propagated through
      + 0.1 mean(min(|phi(out) - phi(gt)|, 1))  phi(iq) = (atan2(I, Q) mod 2 pi) / 2 pi
      + 0.001 (mean(conf) - 0.5)^2
      + 0.001 (-entropy of the attention a)
  For glrun, and for GIGA ablations without a confidence or an attention map, the terms that
  need them are dropped (the conf-weighted term falls back to mean(e), so the data term keeps
  its weight 1).
"""
from __future__ import annotations

import math

import torch

LOSSES = ("l1", "release")
# MODEL.md §4, the release's constants.
ERROR_CLIP = 0.15
PHASE_WEIGHT = 0.1
CONF_TARGET = 0.5
CONF_REG_WEIGHT = 1e-3
ENTROPY_WEIGHT = 1e-3


def _valid_mean(values, mask):
    """Mean of values (B, C, H, W) over the mask (B, 1, H, W) and channels, per sample -> (B,)."""
    count = (mask.sum(dim=(1, 2, 3)) * values.shape[1]).clamp_min(1)
    return (values * mask).sum(dim=(1, 2, 3)) / count


def l1_loss(out, gt, mask):
    """Paper eq. (17) per sample: (1/|V|) sum_{v in V} sum_{i,q} |out - gt|.

    out, gt (B, 2, H, W); mask (B, 1, H, W) float {0, 1} of valid gt pixels -> (B,).
    """
    count = mask.sum(dim=(1, 2, 3)).clamp_min(1)
    return ((out - gt).abs() * mask).sum(dim=(1, 2, 3)) / count


def phase_fraction(iq):
    """phi(iq) = (atan2(I, Q) mod 2 pi) / 2 pi, as the release's loss writes it (I first)."""
    return torch.remainder(torch.atan2(iq[:, 0:1], iq[:, 1:2]), 2 * math.pi) / (2 * math.pi)


def release_loss(out, gt, mask, aux=None):
    """MODEL.md §4 composite loss per sample -> (B,). aux: forward_aux's dict (or None)."""
    aux = aux or {}
    h, w = out.shape[-2:]
    e = (out - gt).abs().clamp_max(ERROR_CLIP)
    conf = aux.get("conf")
    if conf is not None:
        conf_full = conf[..., :h, :w].detach()
        data = 0.7 * _valid_mean(e, mask) + 0.3 * _valid_mean(conf_full * e, mask)
    else:
        data = _valid_mean(e, mask)
    phase = (phase_fraction(out) - phase_fraction(gt)).abs().clamp_max(1.0)
    loss = data + PHASE_WEIGHT * _valid_mean(phase, mask)
    conf_h8 = aux.get("conf_h8")
    if conf_h8 is not None:
        loss = loss + CONF_REG_WEIGHT * (conf_h8.mean(dim=(1, 2, 3)) - CONF_TARGET) ** 2
    a = aux.get("attention")
    if a is not None and a.requires_grad:
        # -entropy = sum_j a log a, averaged over the H/8 pixels (xlogy: 0 log 0 = 0)
        neg_entropy = torch.special.xlogy(a, a).sum(dim=1).mean(dim=(1, 2))
        loss = loss + ENTROPY_WEIGHT * neg_entropy
    return loss


def compute_loss(name, out, gt, mask, aux=None):
    if name == "l1":
        return l1_loss(out, gt, mask)
    if name == "release":
        return release_loss(out, gt, mask, aux)
    raise ValueError(f"unknown loss {name!r} (known: {', '.join(LOSSES)})")
