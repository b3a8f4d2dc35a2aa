"""The mapped graph of GIGA-ToF (docs/MODEL.md §4.3 and §5 eq. (5)), sparse and dense.

Both forms compose, on the N = h * w nodes of the H/8 grid,

    M_c = P Q_c P^T,   mapped_c(m, d) = M_c[m, clamp(m + off_d)]  (0 where Q_c[m, that n] == 0)

with P built from the attention a (window positions j, 49 for a 7x7 window) and Q_c from
the reference graph W_c (taps d, 9) by the *clamped-assignment* rule:

    P[m, clamp(m + off_j)] = a'(m, j)   for j = 0..J-1 in order (a later j replaces)
    Q_c[k, clamp(k + off_d)] = W'_c(k, d)   for d = 0..8 in order

"giga-tof" (§4): a' = a with a'(m, centre) += 1 (self-loop), W' = W.
"giga-tof-paper" (eq. (5) A (W + I) A^T): a' = a, W' = W with W'(k, 4) += 1.

`dense_mapped_graph` builds P and Q literally (the test oracle, small images only);
`sparse_mapped_graph` computes the same numbers with gathers and one scatter-add and is
what the models use. Offsets are row-major: tap d = 3(dy+1) + (dx+1), window position
j = 7(dy+3) + (dx+3) for a 7x7 window.
"""
from __future__ import annotations

import functools
import math

import torch

from giga_tof_cl.giga_ops import FORMS  # the forms are named after their architectures


def window_offsets(size: int) -> list[tuple[int, int]]:
    """(dy, dx) of a size x size stencil in row-major order (size odd)."""
    r = size // 2
    return [(dy, dx) for dy in range(-r, r + 1) for dx in range(-r, r + 1)]


TAP_OFFSETS = window_offsets(3)


def _apply_form(a, w, form):
    """a (B, J, h, w), w (B, C, 9, h, w) -> (a', W') of the chosen form (see module doc)."""
    if form not in FORMS:
        raise ValueError(f"form must be one of {FORMS}, got {form!r}")
    if form == "giga-tof":
        centre = a.shape[1] // 2
        a = a + torch.nn.functional.one_hot(torch.tensor(centre), a.shape[1]).to(a).view(1, -1, 1, 1)
    else:
        w = w + torch.nn.functional.one_hot(torch.tensor(4), 9).to(w).view(1, 1, 9, 1, 1)
    return a, w


def _clamped(ys, xs, offsets, h, w):
    """Row/col of clamp(node + offset) for every node and offset: two (N, K) long tensors."""
    dy = torch.tensor([o[0] for o in offsets])
    dx = torch.tensor([o[1] for o in offsets])
    return (ys[:, None] + dy).clamp(0, h - 1), (xs[:, None] + dx).clamp(0, w - 1)


def _last_assignment(index):
    """(N, K) bool: True where entry k is the last one in its row with that index value.

    The clamped assignment keeps only the last write to each node; earlier writes to the
    same node are dropped.
    """
    k = index.shape[1]
    same = index[:, :, None] == index[:, None, :]           # (N, K, K') same target node
    later = torch.ones(k, k, dtype=torch.bool).triu(1)       # k' > k
    return ~(same & later).any(dim=2)


def _plan(h: int, w: int, window: int):
    """Index tensors of the sparse composition; they depend only on (h, w, window). Made
    outside inference mode: a cached tensor made inside it could not enter a later
    forward that autograd records."""
    with torch.inference_mode(False):
        return _cached_plan(h, w, window)


@functools.lru_cache(maxsize=32)
def _cached_plan(h: int, w: int, window: int):
    ys = torch.arange(h).repeat_interleave(w)
    xs = torch.arange(w).repeat(h)
    offsets_j = window_offsets(window)
    r = window // 2 + 1                  # |clamp(clamp(m + off_j) + off_d) - m| <= window//2 + 1
    side = 2 * r + 1

    uy, ux = _clamped(ys, xs, offsets_j, h, w)          # (N, J): clamp(m + off_j)
    u = uy * w + ux
    ty, tx = _clamped(ys, xs, TAP_OFFSETS, h, w)        # (N, 9): clamp(m + off_d)
    t = ty * w + tx

    keep_a = _last_assignment(u)                        # P's surviving entries
    keep_w = _last_assignment(t)                        # Q's surviving entries
    # Q[m, clamp(m + off_d)] is W'(m, d*) with d* the last tap reaching the same node.
    same_t = t[:, :, None] == t[:, None, :]
    last_tap = torch.where(same_t, torch.arange(9), -1).amax(dim=2)  # (N, 9)

    def rel(vy, vx, my, mx):  # flat index of v - m in the side x side box
        return (vy - my + r) * side + (vx - mx + r)

    # Stage 1: v = clamp(u_j + off_d) for every (m, j, d), relative to m.
    vy, vx = ty[u], tx[u]                                # (N, J, 9)
    r_index = rel(vy, vx, ys[:, None, None], xs[:, None, None]).reshape(len(ys), -1)
    # Stage 2: v = clamp(n + off_i) with n = clamp(m + off_d), relative to m.
    sy, sx = uy[t], ux[t]                                # (N, 9, J)
    s_index = rel(sy, sx, ys[:, None, None], xs[:, None, None]).reshape(len(ys), -1)
    return {"u": u, "t": t, "keep_a": keep_a, "keep_w": keep_w, "last_tap": last_tap,
            "r_index": r_index, "s_index": s_index, "box": side * side}


def sparse_mapped_graph(a: torch.Tensor, w: torch.Tensor, form: str = "giga-tof") -> torch.Tensor:
    """Mapped graph without N x N matrices; equals `dense_mapped_graph` exactly.

    a: (B, J, h, w) attention over the J = window^2 positions (softmax output, before the
       giga-tof self-loop). w: (B, C, 9, h, w) reference graph weights per component c.
    Returns mapped: (B, C, 9, h, w). Differentiable in a and w.

    Formula (port this). Write u_j(m) = clamp(m + off_j), t_d(m) = clamp(m + off_d).
    Duplicates: a(m, j) survives only if no later j' > j has u_j'(m) = u_j(m); call the
    result ã(m, j) = a'(m, j) [j survives] (so P[m, u] = sum_j ã(m, j) [u_j(m) = u]).
    Likewise W̃(k, d) = W'(k, d) [no later d' with t_d'(k) = t_d(k)].
    Then, with the row R = P Q:

        R[m, v] = sum_j sum_d ã(m, j) W̃(u_j(m), d) [t_d(u_j(m)) = v]
        M[m, n] = sum_v R[m, v] P[n, v] = sum_i ã(n, i) R[m, u_i(n)]
        mapped(m, d) = M[m, t_d(m)]   if W'(m, d*) != 0 with d* = last d' with t_d'(m) = t_d(m)
                       0              otherwise.

    Every v that R[m, .] or the second sum touches lies within window//2 + 1 of m per
    coordinate, so R[m, .] is stored as a (window + 2)^2 box around m (81 for a 7x7 window).
    Taps d whose t_d(m) coincide (at a border) give the same M value: the release's
    lopsided border behaviour, kept on purpose. Cost per node: J*9 products for R and
    9*J for M.
    """
    a, w = _apply_form(a, w, form)
    batch, positions, h, width = a.shape
    comps = w.shape[1]
    n = h * width
    plan = _plan(h, width, math.isqrt(positions))
    dev = a.device
    u, t = plan["u"].to(dev), plan["t"].to(dev)

    a_eff = a.reshape(batch, 1, positions, n).transpose(2, 3) * plan["keep_a"].to(dev)  # (B,1,N,J)
    w_flat = w.reshape(batch, comps, 9, n).transpose(2, 3)                              # (B,C,N,9)
    w_eff = w_flat * plan["keep_w"].to(dev)

    # R[m, v] = sum_{j,d} ã(m, j) W̃(u_j(m), d) scattered to v = t_d(u_j(m)).
    w_at_u = w_eff[:, :, u]                                      # (B, C, N, J, 9)
    contrib = (a_eff[..., None] * w_at_u).reshape(batch, comps, n, -1)
    r_index = plan["r_index"].to(dev).expand(batch, comps, n, -1)
    row = contrib.new_zeros(batch, comps, n, plan["box"]).scatter_add(3, r_index, contrib)

    # M[m, t_d(m)] = sum_i ã(t_d(m), i) R[m, u_i(t_d(m))].
    a_at_t = a_eff[:, :, t]                                      # (B, 1, N, 9, J)
    s_index = plan["s_index"].to(dev).expand(batch, comps, n, -1)
    row_at_s = row.gather(3, s_index).reshape(batch, comps, n, 9, positions)
    m_val = (a_at_t * row_at_s).sum(dim=4)                       # (B, C, N, 9)

    q_mn = w_flat.gather(3, plan["last_tap"].to(dev).expand(batch, comps, n, 9))
    mapped = torch.where(q_mn != 0, m_val, torch.zeros_like(m_val))
    return mapped.transpose(2, 3).reshape(batch, comps, 9, h, width)


def dense_mapped_graph(a: torch.Tensor, w: torch.Tensor, form: str = "giga-tof") -> torch.Tensor:
    """Test oracle: the literal N x N construction of docs/MODEL.md §4.3 (small images only)."""
    a, w = _apply_form(a, w, form)
    batch, positions, h, width = a.shape
    comps = w.shape[1]
    n = h * width
    offsets_j = window_offsets(math.isqrt(positions))

    def node(y, x, dy, dx):
        return min(max(y + dy, 0), h - 1) * width + min(max(x + dx, 0), width - 1)

    out = a.new_zeros(batch, comps, 9, h, width)
    for b in range(batch):
        p = a.new_zeros(n, n)
        for y in range(h):
            for x in range(width):
                for j, (dy, dx) in enumerate(offsets_j):
                    p[y * width + x, node(y, x, dy, dx)] = a[b, j, y, x]
        for c in range(comps):
            q = w.new_zeros(n, n)
            for y in range(h):
                for x in range(width):
                    for d, (dy, dx) in enumerate(TAP_OFFSETS):
                        q[y * width + x, node(y, x, dy, dx)] = w[b, c, d, y, x]
            m = p @ q @ p.T
            for y in range(h):
                for x in range(width):
                    for d, (dy, dx) in enumerate(TAP_OFFSETS):
                        k = node(y, x, dy, dx)
                        if q[y * width + x, k] != 0:
                            out[b, c, d, y, x] = m[y * width + x, k]
    return out
