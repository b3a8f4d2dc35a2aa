"""MODEL.md §1 padding rule, the one place it lives.

The networks need H and W to be multiples of 8 (three 2x2 poolings). Other sizes are
padded at the bottom and on the right by edge replication and the output is cropped
back. The torch reference (`giga_tof_train.models`) and the engine both use
`padded_size` so the two sides pad alike.
"""
from __future__ import annotations

import numpy as np

MULTIPLE = 8  # 2 ** (number of poolings in the encoder)


def padded_size(n: int, multiple: int = MULTIPLE) -> int:
    """Smallest multiple of `multiple` that is >= n (n >= 1)."""
    if n < 1:
        raise ValueError(f"size must be positive, got {n}")
    return -(-n // multiple) * multiple


def pad_to_multiple_of_8(a: np.ndarray) -> np.ndarray:
    """Edge-replicate the last two axes (H, W) of `a` at the bottom/right up to multiples of 8.

    Returns `a` itself when no padding is needed.
    """
    h, w = a.shape[-2:]
    ph, pw = padded_size(h) - h, padded_size(w) - w
    if ph == 0 and pw == 0:
        return a
    widths = [(0, 0)] * (a.ndim - 2) + [(0, ph), (0, pw)]
    return np.pad(a, widths, mode="edge")


def crop_to(a, height: int, width: int):
    """Undo the padding: keep the top-left height x width of the last two axes (numpy or torch)."""
    return a[..., :height, :width]
