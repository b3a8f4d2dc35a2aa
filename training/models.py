"""PyTorch reference networks, exactly as docs/MODEL.md defines them.

`GLRUN` (§3), `GigaToF` (§4, the authors' release, default), `GigaToFPaper` (§5, the
paper's equations) and `GigaToFST` (§8, ours: the previous output enters the GLR). All
take network-space I/Q (B, 2, H, W) (MODEL.md §1), pad H and W to multiples of 8 by edge
replication (giga_tof_cl.padding) and crop the output back.
`state_dict()` keys are the canonical tensor names of giga_tof_cl.modelfile, so
`to_tensors(model)` can be saved as a model file and `giga_tof_train.load_model` reads one.
Everything is differentiable; the same modules are used for training.

The pieces the engine mirrors are module-level functions (one place each):
`backbone` pieces, `attention_logits`, `fuse_release` / `fuse_paper`, `glr_release`,
`glr_paper`, `apply_stencil`, `region_motion`, `upsample_regions`, `warp_reference`,
`glr_temporal`; the mapped graph is in `giga_tof_train.graph`.

Ablations (paper Table 2; reference side only, the engine ignores them). A model takes
`ablation` as None, a name, "a+b" or a list; GIGA forms only:

- "no-glr": no unrolled GLR and no reference frame: out_c = x_c + G[:, 10c+9] (the bias
  channel; in the paper form this is the raw pre-sigmoid Lambda0 channel). Table 2 row 1.
- "no-fusion": single frame with GLR: the fused graph is the current-frame graph alone
  (release: K = softmax(G taps); paper: Wt = W^t). Table 2 row 2.
- "feature-fusion": fuse features instead of graphs (Table 2 rows 3-4). Our choice of
  what that means: the decoder input at H/8 becomes
      e3'(m) = e3_t(m) + sum_j a(m, j) e3_{t-1}(m + off_j)   (zero outside the image),
  the attention-weighted aggregation of the reference frame's e3 features over the 7x7
  window (a = the attention softmax, no self-loop); the decoder runs on e3' with frame
  t's skips, and the graph is built from it alone, as in "no-fusion" (no mapped graph,
  no conf, no reference graph R).
- "no-attention": a(m, j) = 1 at the window centre and 0 elsewhere (MODEL.md §5); since
  the confidence comes from the attention logits, it becomes the learned constant
  conf = sigmoid(attn.conf.bias) (La applied to zero logits). Combines with
  "feature-fusion" (then e3' = e3_t + e3_{t-1}).
giga-tof-st takes only its own switches of the temporal term (GigaToFST documents them).
Ablated models keep the full tensor set of their architecture (unused tensors stay in
the file), so one model file format covers all variants.
"""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from giga_tof_train.graph import TAP_OFFSETS, sparse_mapped_graph
from torch import nn

from giga_tof_cl.layers import TEMPORAL_ARCHITECTURES
from giga_tof_cl.modelfile import (
    DEFAULT_CONSTANTS,
    REGION_MOTION,
    check_ablation,
    default_metadata,
    expected_shapes,
    normalize_ablation,
)
from giga_tof_cl.padding import padded_size

LRELU_SLOPE = 0.01
FEATURES_H8 = 64           # e3 channels; the attention scales logits by 1/sqrt(64) = 1/8


# ----------------------------------------------------------------------------- helpers
def lrelu(x):
    return F.leaky_relu(x, LRELU_SLOPE)


def up2(x):
    """Bilinear x2 with align_corners=True (torch.nn.UpsamplingBilinear2d)."""
    return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


def up8(x):
    """up2 three times (differs from a single x8 step)."""
    return up2(up2(up2(x)))


def pad_input(x):
    """MODEL.md §1: edge-replicate bottom/right to multiples of 8. Returns (x, (H, W))."""
    h, w = x.shape[-2:]
    ph, pw = padded_size(h) - h, padded_size(w) - w
    if ph or pw:
        x = F.pad(x, (0, pw, 0, ph), mode="replicate")
    return x, (h, w)


def apply_stencil(x, kernel):
    """out(p) = sum_d kernel[d](p) x(p + off_d), zero outside. x (B,C,H,W), kernel (B,C,9,H,W)."""
    h, w = x.shape[-2:]
    xp = F.pad(x, (1, 1, 1, 1))
    out = 0
    for d, (dy, dx) in enumerate(TAP_OFFSETS):
        out = out + kernel[:, :, d] * xp[:, :, 1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
    return out


def taps_of(g, component):
    """The 9 tap logits of component c (channels 10c..10c+8) of a 20-channel guide."""
    return g[:, 10 * component:10 * component + 9]


def split_guide(G):
    """G (B, 20, H, W) -> (tap logits (B, 2, 9, H, W), bias channel (B, 2, H, W))."""
    b, _, h, w = G.shape
    g = G.reshape(b, 2, 10, h, w)
    return g[:, :, :9], g[:, :, 9]


def stack_components(t):
    """(B, 18, h, w) with 9 channels per component -> (B, 2, 9, h, w)."""
    b, _, h, w = t.shape
    return t.reshape(b, 2, 9, h, w)


class ConvPair(nn.Sequential):
    """conv -> lrelu -> conv [-> lrelu]; keys '<name>.0.*', '<name>.1.*'."""

    def __init__(self, cin, cmid, cout, final_activation=True):
        super().__init__(nn.Conv2d(cin, cmid, 3, padding=1), nn.Conv2d(cmid, cout, 3, padding=1))
        self.final_activation = final_activation

    def forward(self, x):
        x = self[1](lrelu(self[0](x)))
        return lrelu(x) if self.final_activation else x


# ----------------------------------------------------------------------------- backbone
class Backbone(nn.Module):
    """MODEL.md §2: encoder e0..e3, decoder d0, guide g and (optionally) the mu head.

    The models subclass it, so the layers sit at the top of the state dict (e0.0.weight).
    """

    def __init__(self, with_mu: bool):
        super().__init__()
        self.e0 = ConvPair(2, 16, 16)
        self.e1 = ConvPair(16, 32, 32)
        self.e2 = ConvPair(32, 64, 64)
        self.e3 = ConvPair(64, 64, 64)
        self.d0 = ConvPair(128, 64, 64)
        self.guide = ConvPair(96, 20, 20, final_activation=False)
        if with_mu:
            self.mu = ConvPair(96, 2, 2, final_activation=False)

    def encode(self, x):
        e0 = self.e0(x)
        e1 = self.e1(F.avg_pool2d(e0, 2))
        e2 = self.e2(F.avg_pool2d(e1, 2))
        e3 = self.e3(F.avg_pool2d(e2, 2))
        return e1, e2, e3

    def decode(self, e1, e2, e3):
        """-> (G (B,20,H,W) full resolution, mu (B,2,H,W) or None)."""
        return self.heads(self.decoder_features(e1, e2, e3))

    def decoder_features(self, e1, e2, e3):
        """s1 = cat(up2(d0), e1) at H/2, 96 channels: what the heads read."""
        d0 = self.d0(torch.cat([up2(e3), e2], dim=1))
        return torch.cat([up2(d0), e1], dim=1)

    def heads(self, s1):
        """-> (G (B,20,H,W) full resolution, mu (B,2,H,W) or None)."""
        G = up2(self.guide(s1))
        mu = torch.sigmoid(up2(self.mu(s1))) if hasattr(self, "mu") else None
        return G, mu


# ----------------------------------------------------------------------------- GLR
def glr_release(x0, kernel, mu, bias, iterations=5, anchor=0.1):
    """MODEL.md §3: repeat (x = (mu x + anchor x0)/(mu + anchor); x = kernel * x); + bias.

    x0, mu, bias (B, 2, H, W); kernel (B, 2, 9, H, W).
    """
    return _glr_iterations(x0, kernel, mu, bias, iterations, anchor)


def glr_temporal(x0, kernel, mu, bias, ref, tau, sigma, iterations=5, anchor=0.1):
    """MODEL.md §8 (4): the GLR of §3 with a temporal fidelity term toward `ref`, gated by
    how well the iterate matches it:
        w = tau exp(-(x - ref)^2 / (2 sigma^2))          (from the x entering the iteration)
        x = (mu x + anchor x0 + w ref) / (mu + anchor + w);  x = kernel * x;  + bias.

    x0, mu, bias, ref, tau (B, 2, H, W); kernel (B, 2, 9, H, W); sigma (2,) per component.
    """
    two_var = (2 * sigma * sigma).view(1, -1, 1, 1)
    return _glr_iterations(x0, kernel, mu, bias, iterations, anchor, ref,
                           gate=lambda x: tau * torch.exp(-(x - ref) ** 2 / two_var))


def _glr_iterations(x0, kernel, mu, bias, iterations, anchor, ref=None, gate=None):
    """The one GLR loop: glr_release's, or with `ref` glr_temporal's, whose fidelity toward
    ref has the weight w = gate(x) of the iterate x entering the iteration. Each form keeps
    its own expression (w first) so that its gradients, too, stay bitwise what they were."""
    x = x0
    for _ in range(iterations):
        if ref is None:
            x = (mu * x + anchor * x0) / (mu + anchor)
        else:
            w = gate(x)
            x = (mu * x + anchor * x0 + w * ref) / (mu + anchor + w)
        x = apply_stencil(x, kernel)
    return x + bias


def glr_paper(y, weights, lambda0, lam, inner_iterations=3, lambda_max=10.0):
    """MODEL.md §5, eq. (14)-(15): R = 1 + len(lam) stages of P inner iterations.

    y (B, 2, H, W) input; weights (B, 2, 9, H, W) fused graph Wt_c; lambda0 (B, 2, H, W);
    lam (R-1, 2) learned, Lambda of stage r >= 2 from softplus(lam[r-2, c]).
    Per stage the components alternate, I then Q, as the paper's alternating optimisation
    (eq. (11)-(12), Algorithm 1): Q's Lambda is computed with I already updated in this
    stage, i.e. L_Q uses (x^r_I, x^{r-1}_Q) and L_I uses (x^{r-1}_I, x^{r-1}_Q):
        L = min(lambda_max, 2 softplus(lam_c) (xI^2 + xQ^2) / (o^2 + 1e-3)),
    o the other component. (Taking "values from stage r-1" for everything would make
    the alternation a no-op; this is our reading, documented in docs/ too.)
    The inner fixed point anchors at the stage input x^{r-1}_c:
        z = (x^{r-1}_c + L sum_d Wt_c[d] z(p + off_d)) / (1 + L Dt_c),  Dt_c = sum_d Wt_c[d].
    Output x^R, no bias.
    """
    degree = weights.sum(dim=2)                     # (B, 2, H, W)
    x = [y[:, 0:1], y[:, 1:2]]
    stages = 1 + lam.shape[0]
    for r in range(1, stages + 1):
        for c in (0, 1):
            anchor = x[c]
            if r == 1:
                lam_r = lambda0[:, c:c + 1]
            else:
                other = x[1 - c]
                strength = 2 * F.softplus(lam[r - 2, c])
                lam_r = torch.clamp(strength * (x[0] ** 2 + x[1] ** 2) / (other ** 2 + 1e-3),
                                    max=lambda_max)
            w_c, d_c = weights[:, c:c + 1], degree[:, c:c + 1]
            z = anchor
            for _ in range(inner_iterations):
                z = (anchor + lam_r * apply_stencil(z, w_c)) / (1 + lam_r * d_c)
            x[c] = z
    return torch.cat(x, dim=1)


# ----------------------------------------------------------------------------- GIGA pieces
def fuse_release(tap_logits, conf, mapped):
    """MODEL.md §4.4 at full resolution: K = softmax(taps) + conf * mapped, K / max(sum K, 1e-10).

    tap_logits, mapped (B, 2, 9, H, W); conf (B, 1, H, W) (or None: no fusion).
    """
    k = tap_logits.softmax(dim=2)
    if conf is not None:
        k = k + conf[:, :, None] * mapped
    return k / k.sum(dim=2, keepdim=True).clamp_min(1e-10)


def fuse_paper(tap_logits, conf, mapped):
    """MODEL.md §5 eq. (6): Wt = conf * mapped + softmax(taps); no normalisation."""
    w = tap_logits.softmax(dim=2)
    if conf is not None:
        w = w + conf[:, :, None] * mapped
    return w


def unfold_window(feat, window):
    """(B, C, h, w) -> (B, C, J, h*w): feat(m + off_j), zero outside the image."""
    b, c, h, w = feat.shape
    return F.unfold(feat, window, padding=window // 2).reshape(b, c, window * window, h * w)


def attention_logits(q, k, window):
    """l(m, j) = <q(m), k(m + off_j)> / sqrt(C), k = 0 outside. q, k (B, C, h, w) -> (B, J, h, w)."""
    b, c, h, w = q.shape
    kw = unfold_window(k, window)
    logits = torch.einsum("bcn,bcjn->bjn", q.reshape(b, c, h * w), kw) / math.sqrt(c)
    return logits.reshape(b, -1, h, w)


def linear_per_pixel(layer: nn.Linear, feat):
    """Apply an nn.Linear to the channel vector of every pixel of (B, C, h, w)."""
    return torch.einsum("oc,bchw->bohw", layer.weight, feat) + layer.bias.view(1, -1, 1, 1)


class Attention(nn.Module):
    """MODEL.md §4.2: q = Lq e3(t), k = Lk e3(t-1); 7x7 windowed logits; conf = sigmoid(La l)."""

    def __init__(self, window: int):
        super().__init__()
        self.window = window
        self.q = nn.Linear(FEATURES_H8, FEATURES_H8)
        self.k = nn.Linear(FEATURES_H8, FEATURES_H8)
        self.conf = nn.Linear(window * window, 1)

    def forward(self, e3_t, e3_ref):
        """-> (logits (B, J, h, w), conf (B, 1, h, w) after the sigmoid)."""
        logits = attention_logits(linear_per_pixel(self.q, e3_t),
                                  linear_per_pixel(self.k, e3_ref), self.window)
        conf = torch.sigmoid(linear_per_pixel(self.conf, logits))
        return logits, conf


def region_motion(x_t, x_ref, pool=REGION_MOTION["pool"], radius=REGION_MOTION["radius"],
                  region=REGION_MOTION["region"], beta=REGION_MOTION["beta"]):
    """The motion of each 64x64 px region (MODEL.md §8 (2)): the soft-argmin over offsets of
    the region's mean squared difference between the frames' I/Q at H/2, in full-resolution
    pixels, x first. x_t, x_ref (B, 2, H, W), H and W multiples of 2 -> (B, 2, rh, rw),
    rh = ceil(H/2/32). Per offset k the cost is C_k = mean_p |x_t(p) - x_ref(clamp(p + k))|^2
    over the region's H/2 pixels (a region at the image edge averages the pixels it has),
    and the motion pool * sum_k softmax_k(-(C_k - C_min) / (beta C_min + 1e-20)) k."""
    a, b = F.avg_pool2d(x_t, pool), F.avg_pool2d(x_ref, pool)
    h, w = a.shape[-2:]
    padded = F.pad(b, (radius,) * 4, mode="replicate")
    costs = torch.stack([(a - padded[..., radius + dy:radius + dy + h, radius + dx:radius + dx + w])
                         .square().sum(dim=1)
                         for dy in range(-radius, radius + 1) for dx in range(-radius, radius + 1)],
                        dim=1)                                    # (B, K, h, w), K = (2r+1)^2
    costs = F.avg_pool2d(costs, region, ceil_mode=True)           # edge regions: their pixels
    best = costs.amin(dim=1, keepdim=True)
    a = (-(costs - best) / (beta * best + 1e-20)).softmax(dim=1)
    steps = torch.arange(-radius, radius + 1, dtype=x_t.dtype)
    kxy = torch.stack([steps.repeat(len(steps)), steps.repeat_interleave(len(steps))], 1) * pool
    return torch.einsum("bkhw,kc->bchw", a, kxy)


def upsample_regions(motion, size, cell=REGION_MOTION["pool"] * REGION_MOTION["region"]):
    """Region motion (B, 2, rh, rw) -> (B, 2, H, W): bilinear between region centres, each
    coordinate clamped to the centres (so constant beyond the outer ones):
    u = clamp((px + 0.5) / cell - 0.5, 0, rw - 1), likewise v."""
    h, w = size
    rh, rw = motion.shape[-2:]

    def axis(n, cells):
        u = ((torch.arange(n, dtype=motion.dtype) + 0.5) / cell - 0.5).clamp(0, cells - 1)
        i0 = u.floor().long()
        return i0, (i0 + 1).clamp(max=cells - 1), u - i0
    y0, y1, ly = axis(h, rh)
    x0, x1, lx = axis(w, rw)
    top = motion[..., y0, :] * (1 - ly)[:, None] + motion[..., y1, :] * ly[:, None]
    return top[..., x0] * (1 - lx) + top[..., x1] * lx


def warp_reference(v, flow):
    """MODEL.md §8 (3): r(p) = v bilinearly sampled at p + flow(p), each coordinate clamped
    into the image (border replicate); torch grid_sample(bilinear, border, align_corners=True)
    up to rounding, written out so that the sample point is p + flow exactly (grid_sample's
    normalised coordinates move it by ~2e-5 px at 320 wide). v (B, C, H, W), flow (B, 2, H, W)."""
    b, c, h, w = v.shape
    ys = torch.arange(h, dtype=v.dtype).view(1, h, 1)
    xs = torch.arange(w, dtype=v.dtype).view(1, 1, w)
    x = (xs + flow[:, 0]).clamp(0, w - 1)
    y = (ys + flow[:, 1]).clamp(0, h - 1)
    x0, y0 = x.floor(), y.floor()
    lx, ly = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0.long(), y0.long()
    x1, y1 = (x0 + 1).clamp(max=w - 1), (y0 + 1).clamp(max=h - 1)
    flat = v.flatten(2)

    def at(yi, xi):
        return flat.gather(2, (yi * w + xi).flatten(1)[:, None].expand(b, c, -1)).view(b, c, h, w)
    top = (1 - lx) * at(y0, x0) + lx * at(y0, x1)
    bottom = (1 - lx) * at(y1, x0) + lx * at(y1, x1)
    return (1 - ly) * top + ly * bottom


def centre_attention(like, window):
    """'no-attention': a(m, j) = 1 at the window centre, 0 elsewhere, shaped like (B, J, h, w)."""
    a = torch.zeros_like(like)
    a[:, (window * window) // 2] = 1
    return a


# ----------------------------------------------------------------------------- models
class GLRUN(Backbone):
    """MODEL.md §3: single-frame unrolled GLR. forward(x) -> (B, 2, H, W)."""

    architecture = "glrun"

    def __init__(self, constants: dict | None = None):
        super().__init__(with_mu=True)
        self.constants = {**DEFAULT_CONSTANTS, **(constants or {})}
        self.ablation = None

    def forward(self, x):
        return self.forward_aux(x)["out"]

    def forward_aux(self, x):
        """-> dict(out, mu, kernel, bias); aux maps at the padded size."""
        x, (h, w) = pad_input(x)
        G, mu = self.decode(*self.encode(x))
        taps, bias = split_guide(G)
        kernel = taps.softmax(dim=2)
        out = glr_release(x, kernel, mu, bias, self.constants["glr_iterations"],
                          self.constants["mu_anchor"])
        return {"out": out[..., :h, :w], "mu": mu, "kernel": kernel, "bias": bias}


class _GigaBase(Backbone):
    """Shared parts of the two GIGA forms: both-frame encoder, reference graph, attention."""

    def __init__(self, with_mu, constants=None, ablation=None):
        super().__init__(with_mu)
        self.constants = {**DEFAULT_CONSTANTS, **(constants or {})}
        # also refuses invalid combinations and another architecture's switches
        self.ablation = check_ablation(self.architecture, ablation)
        self.window = self.constants["window"]
        self.ref_graph = ConvPair(FEATURES_H8, 18, 18, final_activation=False)
        self.attn = Attention(self.window)

    def has(self, name):
        return self.ablation is not None and name in self.ablation

    def _common(self, x_t, x_ref):
        """Encoder on both frames (one batched call, as the module's streaming cost),
        decoder on t, then the graph-fusion inputs. Returns a dict of intermediate maps."""
        if x_ref is None:          # first frame after a reset: its own reference (MODEL.md §6)
            x_ref = x_t
        x_t, (h, w) = pad_input(x_t)
        x_ref, _ = pad_input(x_ref)
        single = self.has("no-glr") or self.has("no-fusion")
        if single:
            e1, e2, e3 = self.encode(x_t)
            e3_ref = None
        else:
            b = x_t.shape[0]
            e1, e2, e3_both = self.encode(torch.cat([x_t, x_ref], dim=0))
            e1, e2, e3, e3_ref = e1[:b], e2[:b], e3_both[:b], e3_both[b:]
        aux = {"size": (h, w), "x": x_t, "x_ref": x_ref}
        mapped = conf = None
        if e3_ref is not None:
            logits, conf = self.attn(e3, e3_ref)
            if self.has("no-attention"):
                a = centre_attention(logits, self.window)
                conf = torch.sigmoid(self.attn.conf.bias).view(1, 1, 1, 1).expand_as(conf)
            else:
                a = logits.softmax(dim=1)
            aux.update(logits=logits, attention=a)
            if self.has("feature-fusion"):
                e3 = e3 + torch.einsum("bjn,bcjn->bcn", a.flatten(2),
                                       unfold_window(e3_ref, self.window)).reshape(e3.shape)
                conf = None
            else:
                w_ref = stack_components(self.ref_graph(e3_ref)).softmax(dim=2)
                mapped = sparse_mapped_graph(a, w_ref, self.graph_form)
                aux.update(ref_graph=w_ref, mapped_h8=mapped, conf_h8=conf)
                mapped = up8(mapped.flatten(1, 2)).unflatten(1, (2, 9))
                conf = up8(conf)
        s1 = self.decoder_features(e1, e2, e3)
        G, mu = self.heads(s1)
        taps, bias = split_guide(G)
        aux.update(G=G, mu=mu, taps=taps, bias=bias, mapped=mapped, conf=conf, s1=s1)
        return aux

    def forward(self, x_t, x_ref=None, ref_out=None):
        """x_t, x_ref (B, 2, H, W) network space (x_ref None: first frame) -> (B, 2, H, W).
        `ref_out`: the previous frame's output, which only giga-tof-st takes (§8)."""
        return self.forward_aux(x_t, x_ref, ref_out)["out"]

    def forward_aux(self, x_t, x_ref=None, ref_out=None):
        """-> dict(out, conf, attention, logits, mapped, ... and the form's GLR inputs)."""
        if ref_out is not None:
            if self.architecture not in TEMPORAL_ARCHITECTURES:
                raise ValueError(f"{self.architecture} takes no previous output "
                                 "(giga-tof-st does)")
            if x_ref is None:
                raise ValueError("a previous output needs its reference frame (x_ref)")
            if ref_out.shape != x_t.shape:
                raise ValueError(f"previous output of shape {tuple(ref_out.shape)} for a frame "
                                 f"of shape {tuple(x_t.shape)}")
            if self.has("temporal-input"):
                ref_out = x_ref
        aux = self._common(x_t, x_ref)
        aux["ref_out"] = None if ref_out is None else pad_input(ref_out)[0]
        h, w = aux.pop("size")
        x = aux.pop("x")
        out = x + aux["bias"] if self.has("no-glr") else self.graph_glr(x, aux)
        aux["out"] = out[..., :h, :w]
        return aux


class GigaToF(_GigaBase):
    """MODEL.md §4: GIGA-ToF as the authors' release computes it (the default)."""

    architecture = "giga-tof"
    graph_form = "giga-tof"

    def __init__(self, constants=None, ablation=None):
        super().__init__(True, constants, ablation)

    def graph_glr(self, x, aux):
        """§4.4-4.5: normalised fused kernel, then GLR (adds aux['kernel']); maps at padded size."""
        aux["kernel"] = fuse_release(aux["taps"], aux["conf"], aux["mapped"])
        return glr_release(x, aux["kernel"], aux["mu"], aux["bias"],
                           self.constants["glr_iterations"], self.constants["mu_anchor"])


class GigaToFPaper(_GigaBase):
    """MODEL.md §5: GIGA-ToF as the paper's equations (5), (6), (14), (15) write it."""

    architecture = "giga-tof-paper"
    graph_form = "giga-tof-paper"

    def __init__(self, constants=None, ablation=None):
        super().__init__(False, constants, ablation)
        self.glr = nn.Module()
        self.glr.lam = nn.Parameter(torch.zeros(self.constants["stages"] - 1, 2))

    def graph_glr(self, x, aux):
        """Eq. (6) fusion, then eq. (14)-(15) GLR (adds aux['lambda0'], aux['weights'])."""
        aux["lambda0"] = self.constants["lambda_max"] * torch.sigmoid(aux["bias"])
        aux["weights"] = fuse_paper(aux["taps"], aux["conf"], aux["mapped"])
        return glr_paper(x, aux["weights"], aux["lambda0"], self.glr.lam,
                         self.constants["inner_iterations"], self.constants["lambda_max"])


class GigaToFST(GigaToF):
    """MODEL.md §8: giga-tof whose GLR gains a temporal fidelity term toward the previous
    frame's output, moved by the region motion of the two input frames and gated by how
    well it matches.

    forward(x_t, x_ref, ref_out): ref_out = the previous frame's output (as this model
    delivered it, the input's size); None (a restart) gives giga-tof's output exactly.

    Its ablations (reference side, evaluation only) switch parts of the temporal term:
    "no-temporal" none at all (tau = 0: every frame is giga-tof's output, streaming or not),
    "no-motion" F = 0 (the previous output unmoved), "temporal-input" the previous input
    frame in place of the previous output (v = x_ref)."""

    architecture = "giga-tof-st"

    def __init__(self, constants=None, ablation=None):
        super().__init__(constants, ablation)
        self.temporal = ConvPair(96, 2, 2, final_activation=False)
        self.temporal.log_sigma = nn.Parameter(torch.zeros(2))

    def temporal_inputs(self, x, aux):
        """tau and the warped previous output r, both (B, 2, H, W): MODEL.md §8 (1)-(3), x
        the padded current frame. The motion F is left in aux["flow"]."""
        tau = aux["conf"] * torch.sigmoid(up2(self.temporal(aux["s1"])))
        if self.has("no-motion"):
            aux["flow"] = torch.zeros_like(aux["ref_out"])
        else:
            aux["flow"] = upsample_regions(region_motion(x, aux["x_ref"]), x.shape[-2:])
        return tau, warp_reference(aux["ref_out"], aux["flow"])

    def graph_glr(self, x, aux):
        if aux["ref_out"] is None or self.has("no-temporal"):
            return super().graph_glr(x, aux)
        aux["kernel"] = fuse_release(aux["taps"], aux["conf"], aux["mapped"])
        aux["tau"], aux["warped"] = self.temporal_inputs(x, aux)
        # the previous output carries its bias, the GLR state not yet (it is added last)
        return glr_temporal(x, aux["kernel"], aux["mu"], aux["bias"], aux["warped"] - aux["bias"],
                            aux["tau"],
                            torch.exp(self.temporal.log_sigma),
                            self.constants["glr_iterations"], self.constants["mu_anchor"])


MODEL_CLASSES = {"glrun": GLRUN, "giga-tof": GigaToF, "giga-tof-paper": GigaToFPaper,
                 "giga-tof-st": GigaToFST}


def build_model(architecture: str, metadata: dict | None = None, ablation=None) -> nn.Module:
    """A freshly initialised (training-ready) model; constants and ablation from metadata,
    `ablation` (if given) overriding metadata['ablation']."""
    if architecture not in MODEL_CLASSES:
        raise ValueError(f"unknown architecture {architecture!r} (known: {', '.join(MODEL_CLASSES)})")
    constants = (metadata or {}).get("constants")
    if ablation is None:
        ablation = (metadata or {}).get("ablation")
    if architecture == "glrun":
        if normalize_ablation(ablation):
            raise ValueError("ablations apply to the GIGA forms only")
        model = GLRUN(constants)
    else:
        model = MODEL_CLASSES[architecture](constants, ablation)
    expected = expected_shapes(architecture, metadata)
    got = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert got == expected, "model layout drifted from giga_tof_cl.modelfile.expected_shapes"
    return model


def model_metadata(model: nn.Module, provenance: dict | None = None, input_space=None) -> dict:
    """Metadata for saving `model` (release input space unless given)."""
    return default_metadata(model.architecture, input_space=input_space,
                            constants=model.constants, ablation=model.ablation,
                            provenance=provenance)


def to_tensors(module: nn.Module) -> dict[str, np.ndarray]:
    """state_dict as float32 numpy arrays (canonical names), ready for modelfile.save_model."""
    return {name: t.detach().to("cpu", torch.float32).contiguous().numpy().copy()
            for name, t in module.state_dict().items()}


def from_tensors(module: nn.Module, tensors: dict) -> nn.Module:
    """Load canonical numpy tensors into `module` (strict: every name and shape)."""
    state = {name: torch.from_numpy(np.ascontiguousarray(arr)) for name, arr in tensors.items()}
    module.load_state_dict(state, strict=True)
    return module


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
