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
- `l1+phase`, `release+phase`: the base loss plus a depth-space phase term that a dark pixel
  cannot hide from (`phase_depth_loss`):
      L = L_base + lambda_phase * (1/|V|) sum_{v in V} w_v * r_f * chord_v
      chord_v = | u(out_v) - u(gt_v) |,   u(z) = z / sqrt(|z|^2 + eps^2)
              = 2 sin(|dphi_v| / 2) where both amplitudes >> eps
      r_f = c / (4 pi f)    metres of depth per radian of phase at the sample's frequency f
      w_v = 1 + beta * E_v * min(A_max,v / A_v - 1, ratio_cap)
  chord is the wrapped phase error of out against gt, measured on unit vectors: it does not
  depend on the amplitude, so a dark pixel's depth error counts as much as a bright one's,
  where in network-space I/Q (eq. 17) it is scaled down by the pixel's amplitude. It equals
  |dphi| within 4 % up to 1 rad and saturates at 2 for opposite phase (a wrap-ambiguous
  error is not penalised without bound). r_f * chord is the depth error in metres at this
  frequency (0.6 m per radian at 40 MHz), so lambda_phase = 1 weights a metre of depth
  error like one unit of network-space error. w_v adds amplitude-aware weight at depth
  edges: E_v = 1 where the ground-truth depth spans more than EDGE_JUMP_M within EDGE_RADIUS
  pixels, A the ground-truth network-space amplitude and A_max its maximum over the same
  window: a dark pixel beside a bright surface, the pixel the networks blend into a flying
  pixel, gets up to 1 + beta * ratio_cap times the weight; bright and flat pixels keep 1.
  eps keeps the gradient finite at zero amplitude (it is at most r_f / eps per pixel).
"""
from __future__ import annotations

import math

import torch

BASE_LOSSES = ("l1", "release")
LOSSES = ("l1", "release", "l1+phase", "release+phase")
SPEED_OF_LIGHT = 299_792_458.0
# MODEL.md §4, the release's constants.
ERROR_CLIP = 0.15
PHASE_WEIGHT = 0.1
CONF_TARGET = 0.5
CONF_REG_WEIGHT = 1e-3
ENTROPY_WEIGHT = 1e-3
# Depth-space phase term (our addition; see the module docstring).
PHASE_DEPTH_WEIGHT = 0.5        # lambda_phase: default of --phase-weight
EDGE_WEIGHT = 2.0               # beta: default of --edge-weight
UNIT_EPS = 1e-3                 # network-space amplitude below which u(z) shrinks to 0
CHORD_DELTA = 1e-4              # Charbonnier delta: a finite gradient at zero error
EDGE_RADIUS = 2                 # pixels: the flying pixels lie within 2 px of a depth edge
EDGE_JUMP_M = 0.2               # gt depth span (m) in the window that makes it an edge
RATIO_CAP = 4.0                 # bound on A_max / A - 1 (a bound on any pixel's weight)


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


def unit_phasor(iq, eps=UNIT_EPS):
    """iq (B, 2, H, W) -> iq / sqrt(|iq|^2 + eps^2): the unit phasor where |iq| >> eps,
    shrinking smoothly to 0 at zero amplitude (so its gradient stays finite, <= 1/eps)."""
    return iq * torch.rsqrt(iq.square().sum(dim=1, keepdim=True) + eps * eps)


def phase_chord(out, gt):
    """|u(out) - u(gt)| per pixel (B, 1, H, W): 2 sin(|dphi| / 2) for the wrapped phase error
    dphi, independent of amplitude; Charbonnier-smoothed so the gradient is finite at 0."""
    d2 = (unit_phasor(out) - unit_phasor(gt)).square().sum(dim=1, keepdim=True)
    return torch.sqrt(d2 + CHORD_DELTA * CHORD_DELTA) - CHORD_DELTA


def metres_per_radian(freq_hz):
    """r_f = c / (4 pi f): depth change per radian of phase at modulation frequency f (Hz)."""
    return SPEED_OF_LIGHT / (4 * math.pi * freq_hz)


def edge_pixel_weight(gt, depth, mask, beta=EDGE_WEIGHT, radius=EDGE_RADIUS, jump_m=EDGE_JUMP_M,
                ratio_cap=RATIO_CAP):
    """w = 1 + beta * E * min(A_max / A - 1, ratio_cap), (B, 1, H, W), no gradient.

    E: the valid gt depth spans more than jump_m within the (2 radius + 1)^2 window;
    A: gt network-space amplitude, A_max: its maximum over the window's valid pixels."""
    if beta == 0:
        return torch.ones_like(mask)
    k = 2 * radius + 1
    pool = lambda x: torch.nn.functional.max_pool2d(x, k, stride=1, padding=radius)
    valid = mask > 0.5
    big = torch.finfo(depth.dtype).max
    d_max = pool(torch.where(valid, depth, -big))
    d_min = -pool(torch.where(valid, -depth, -big))
    edge = (d_max - d_min > jump_m) & valid
    amp = gt.square().sum(dim=1, keepdim=True).sqrt()
    a_max = pool(torch.where(valid, amp, torch.zeros_like(amp)))
    excess = (a_max / amp.clamp_min(UNIT_EPS) - 1).clamp(0, ratio_cap)
    return (1 + beta * edge * excess).detach()


def phase_depth_error(out, gt, freq_hz):
    """r_f * chord per pixel (B, 1, H, W), metres: the depth-space phase error at each
    sample's frequency freq_hz (B,)."""
    r = metres_per_radian(freq_hz.to(out.dtype)).view(-1, 1, 1, 1)
    return r * phase_chord(out, gt)


def phase_depth_loss(out, gt, mask, depth, freq_hz, beta=EDGE_WEIGHT):
    """(1/|V|) sum_V w * r_f * chord per sample -> (B,) (module docstring)."""
    if depth is None or freq_hz is None:
        raise ValueError("the phase losses need each sample's gt depth and frequency")
    w = edge_pixel_weight(gt, depth, mask, beta)
    return _valid_mean(w * phase_depth_error(out, gt, freq_hz), mask)


def compute_loss(name, out, gt, mask, aux=None, *, depth=None, freq_hz=None,
                 phase_weight=PHASE_DEPTH_WEIGHT, edge_weight=EDGE_WEIGHT):
    """Per-sample loss `name` (LOSSES) -> (B,). depth (B, 1, H, W) gt depth in metres and
    freq_hz (B,) are needed by the +phase losses only."""
    base, _, extra = name.partition("+")
    if name not in LOSSES:
        raise ValueError(f"unknown loss {name!r} (known: {', '.join(LOSSES)})")
    loss = (l1_loss(out, gt, mask) if base == "l1"
            else release_loss(out, gt, mask, aux))
    if extra == "phase":
        loss = loss + phase_weight * phase_depth_loss(out, gt, mask, depth, freq_hz, edge_weight)
    return loss
