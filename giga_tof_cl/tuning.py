"""Conv kernels and register tiles chosen by measurement on the device at hand (`giga-tof
tune`), as ARM Compute Library and MNN autotune: for each conv layer of an architecture at a
frame size, the variants — the direct kernel (conv.cl) or Winograd F(2x2, 3x3) or F(4x4,
3x3) (winograd.cl, CPU devices), each with its register tiles (NB output blocks x XT
pixels or TX output tiles) and work-group widths in tiles — are timed against the default
(ops.default_variant with ops.conv_tile / ops.winograd_tile), interleaved, and the fastest
is kept where it beats the default by more than MARGIN. Every variant's output must match
the default's first.

The choices live in one JSON file per device, driver and conv kernel sources
(`tile_file(rt)`, under the kernel cache folder): {layer_key: [variant, nb, xt, group]};
`ops.ConvWeights` reads it through `tuned_tile` and takes the default where it has no
entry. A damaged or foreign file is ignored (debug log), never an error: the default is
always correct.
"""
from __future__ import annotations

import hashlib
import json
import logging
import time
import weakref
from pathlib import Path

import numpy as np

from giga_tof_cl import ops
from giga_tof_cl.io import atomic_write
from giga_tof_cl.runtime import cache_dir, kernel_source

log = logging.getLogger(__name__)

FORMAT = 2             # 1: [nb, xt, group] entries of the direct kernel only
MARGIN = 0.05          # a variant must be this much faster than the default to be kept
GROUPS = (4, 16, 64)   # work-group widths in tiles besides the device default
# The widest work-group tune chooses (the GPU default). A wider one in a file is damage: the
# conv grid is rounded up to it, so 10**9 tiles made a frame run for ever.
MAX_GROUP_TILES = 128
_LOADED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()   # rt -> (path, tiles)


def layer_key(cin: int, cout: int, width: int, even: bool) -> str:
    return f"{cin}->{cout} w{width}{' pool' if even else ''}"


def tile_file(rt) -> Path:
    """The tile file of rt's device: named by device, platform, driver, OpenCL version and
    the conv kernels' sources (a changed kernel is tuned again)."""
    d = rt.device
    h = hashlib.sha256()
    for part in (d.name, d.platform.name, d.driver_version, d.version, kernel_source("conv.cl"),
                 kernel_source("winograd.cl")):
        h.update(part.encode())
        h.update(b"\0")
    return cache_dir() / "tiles" / f"{h.hexdigest()[:24]}.json"


def tile_name(tile) -> str:
    """'direct NB 2 XT 10 L 16' / 'winograd NB 2 TX 8 L 16' for a (variant, nb, xt, group)."""
    variant, nb, xt, group = tile
    return f"{variant} NB {nb} {'XT' if variant == ops.DIRECT else 'TX'} {xt} L {group}"


def _valid(tile, cout: int, height, width: int, even: bool) -> bool:
    variant, nb, xt, group = tile
    if nb < 1 or ops.blocks(cout) % nb or not 1 <= group <= MAX_GROUP_TILES or xt < 1:
        return False
    if variant in ops.WINOGRAD_TILE_SIDE:
        return (ops.variant_fits(variant, height, width)
                and xt <= max(width // ops.WINOGRAD_TILE_SIDE[variant], 1))
    return variant == ops.DIRECT and xt <= max(width, 1) and not (even and xt % 2)


def load_tiles(rt) -> dict:
    """{layer_key: (variant, nb, xt, group_tiles)} of rt's tile file ({} when there is none)."""
    path = tile_file(rt)
    cached = _LOADED.get(rt)
    if cached is not None and cached[0] == path:
        return cached[1]
    tiles = {}
    try:
        data = json.loads(path.read_text())
        if data.get("format") != FORMAT or data.get("device") != rt.device.name.strip():
            raise ValueError("another format or device")
        tiles = {k: (str(t[0]), *(int(v) for v in t[1:])) for k, t in data["tiles"].items()
                 if len(t) == 4}
    except FileNotFoundError:
        pass
    except (OSError, ValueError, KeyError, TypeError, AttributeError, IndexError,
            OverflowError) as e:     # OverflowError: int() of an Infinity
        log.debug("tile file %s ignored (%s)", path, e)
    _LOADED[rt] = (path, tiles)
    return tiles


def tuned_tile(rt, cin: int, cout: int, height, width: int, even: bool):
    """(variant, nb, xt, group_tiles) tuned for this conv on rt's device, or None (also for
    an entry this conv cannot take: a Winograd one at an odd or unknown height)."""
    tile = load_tiles(rt).get(layer_key(cin, cout, width, even))
    return tile if tile is not None and _valid(tile, cout, height, width, even) else None


def _gpu(rt) -> bool:
    """ops' defaults tell GPUs from CPU devices (whatever is not a CPU is taken as a GPU)."""
    return not rt.device.type & rt.cl.device_type.CPU


def default_tile(rt, cin: int, cout: int, height, width: int, even: bool) -> tuple:
    """What ops.ConvWeights takes for this conv without a tuned entry."""
    gpu = _gpu(rt)
    variant = ops.default_variant(cin, cout, height, width, gpu)
    nb, xt = ops.conv_tile(cout, width, even, gpu) if variant == ops.DIRECT else \
        ops.winograd_tile(cout, width, variant)
    return variant, nb, xt, 128 if gpu else 16


def variants(rt, cin: int, cout: int, height, width: int, even: bool) -> list[tuple]:
    """The default first, then the other variants and tiles worth timing for this conv."""
    gpu = _gpu(rt)
    default = default_tile(rt, cin, cout, height, width, even)
    group0 = default[3]
    found = [default]
    nblk = ops.blocks(cout)
    winograds = [] if gpu else [v for v in ops.WINOGRAD_TILE_SIDE
                                if ops.variant_fits(v, height, width)]
    for nb in sorted({1, 2 if nblk % 2 == 0 else 1, 4 if nblk % 4 == 0 else 1}):
        xts = (1, 2, 4) if gpu else (8, 10, 12, 16) if nb == 1 else (4, 5, 6, 8, 10) \
            if nb == 2 else (3, 4, 5)
        found += [(ops.DIRECT, nb, xt, group0) for xt in xts]
        txs = (4, 8, 10) if nb == 1 else (4, 5, 8) if nb == 2 else (3, 4, 5)
        found += [(v, nb, tx, group0) for v in winograds for tx in txs]
    base = {default[:3], (ops.DIRECT, *ops.conv_tile(cout, width, even, gpu))}
    base |= {(v, *ops.winograd_tile(cout, width, v)) for v in winograds}
    for variant, nb, xt in sorted(base):
        found += [(variant, nb, xt, g) for g in GROUPS]
    out = []
    for v in found:
        if v not in out and _valid(v, cout, height, width, even):
            out.append(v)
    return out


class _Layer:
    """One conv layer's buffers and one launch per variant; sample() times each once."""

    def __init__(self, rt, conv, h: int, w: int, calls: int):
        self.rt, self.conv, self.calls, self.h, self.w = rt, conv, calls, h, w
        rng = np.random.default_rng(0)
        a = rng.standard_normal((conv.cin_a, h, w)).astype(np.float32)
        b = rng.standard_normal((conv.cin_b, h, w)).astype(np.float32) if conv.cin_b else None
        weight = (rng.standard_normal((conv.cout, conv.cin, 3, 3)) * 0.1).astype(np.float32)
        bias = rng.standard_normal(conv.cout).astype(np.float32)
        self.bufs = [rt.upload(ops.to_blk(a))]
        b_buf = rt.upload(ops.to_blk(b)) if b is not None else None
        self.out = ops.alloc_blk(rt, conv.cout, h, w)
        pooled = ops.alloc_blk(rt, conv.cout, h // 2, w // 2) if conv.pool else None
        self.bufs += [x for x in (b_buf, self.out, pooled) if x is not None]
        self.launches = {}
        want = None
        for v in variants(rt, conv.cin, conv.cout, h, w, conv.pool):
            cw = ops.ConvWeights(rt, weight, bias, w, tile=v[1:3], even=conv.pool, height=h,
                                 variant=v[0])
            self.bufs += [cw.weight, cw.bias]
            launch = ops.conv3x3(rt, self.bufs[0], b_buf, cw, self.out, conv.cin_a, conv.cin_b,
                                 h, w, conv.lrelu, group_tiles=v[3], pooled=pooled,
                                 store_full=True)
            launch.enqueue(rt.queue)
            got = rt.download(self.out, (ops.blk_nbytes(conv.cout, h, w) // 4,))
            if want is None:
                want = got          # the default tile's output
            elif np.abs(got - want).max() > 1e-5 * max(np.abs(want).max(), 1e-30):
                log.warning("tile %s of %s gives other values: not timed", v, conv.name)
                continue
            self.launches[v] = launch
        self.times = {v: [] for v in self.launches}

    def sample(self) -> None:
        for v, launch in self.launches.items():
            t0 = time.perf_counter()
            for _ in range(self.calls):
                launch.enqueue(self.rt.queue)
            self.rt.queue.finish()
            self.times[v].append((time.perf_counter() - t0) / self.calls)

    def result(self) -> dict:
        # on a shared machine the least disturbed sample of each variant picks the tile
        # (medians moved with the load by more than the tiles differ)
        low = {v: min(t) for v, t in self.times.items()}
        default = next(iter(self.launches))
        best = min(low, key=low.get)
        if low[best] > (1 - MARGIN) * low[default]:
            best = default
        for buf in self.bufs:
            self.rt.free(buf)
        return {"layer": self.conv.name, "key": layer_key(self.conv.cin, self.conv.cout, self.w,
                                                         self.conv.pool),
                "default": default, "default_ms": 1e3 * low[default], "best": best,
                "best_ms": 1e3 * low[best], "variants": len(low)}


def tune(rt, architecture: str, h: int, w: int, reps: int = 9, calls: int = 10) -> list[dict]:
    """Time the tile variants of every conv of `architecture` for an h x w input (the padded
    sizes of each level), write the winners into rt's tile file (merged with what it holds)
    and return one row per layer."""
    from giga_tof_cl.layers import engine_convs
    from giga_tof_cl.padding import padded_size

    H, W = padded_size(h), padded_size(w)
    layers = [_Layer(rt, conv, H >> conv.level, W >> conv.level, calls)
              for conv in engine_convs(architecture)]
    # round robin: a disturbance of a shared machine spreads over every layer
    for _ in range(reps):
        for layer in layers:
            layer.sample()
    rows = [layer.result() for layer in layers]
    tiles = dict(load_tiles(rt))
    for r in rows:
        if r["best"] != r["default"]:
            tiles[r["key"]] = r["best"]
        else:
            tiles.pop(r["key"], None)
    path = tile_file(rt)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as tmp:
        Path(tmp).write_text(json.dumps({
            "format": FORMAT, "device": rt.device.name.strip(),
            "platform": rt.device.platform.name.strip(),
            "driver": rt.device.driver_version.strip(),
            "tiles": {k: list(v) for k, v in sorted(tiles.items())}}, indent=1))
    _LOADED.pop(rt, None)
    return rows
