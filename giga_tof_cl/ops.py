"""Kernel wrappers for conv.cl, resample.cl and glr.cl, launch geometry next to each.

Every wrapper takes device buffers (already allocated, see `alloc_blk` / `alloc_pl`) and
returns a `Launch`: a kernel object of its own with its arguments set once, its global
and local size, and its analytic (FLOP, byte) counts for the profiler; an op of several
kernels (paper_glr) returns a list of them (and `Copy`s), in order. giga_tof_cl.giga_ops
and tof_ops follow the same convention. A network is a flat list of these, built once
per size and enqueued every frame; tests and validate run one through `run_numpy`.

Layouts (one for the convs, one for everything else; kernels/common.h):
  BLK  [ceil(C/16)][H+2][W+2][16], zero border and zero padding channels, written at
       allocation; kernels write only the interior. Conv activations.
  PL   [C][H][W]. Everything else.
"""
from __future__ import annotations

import functools
import os
import weakref
from dataclasses import dataclass

import numpy as np

from giga_tof_cl.errors import InputError

# The conv's last x tile may read up to XT - 1 pixels past the last row of a BLK tensor
# (kernels/conv.cl); every BLK buffer carries this many pixels of zero slack at its end.
BLK_SLACK_PIXELS = 32
F32 = 4


@dataclass
class Launch:
    kernel: object              # giga_tof_cl.runtime.Kernel with its arguments set
    global_size: tuple
    local_size: tuple | None
    work: tuple | None = None   # (flops, bytes) for the profiler

    def enqueue(self, queue, wait_for=None):
        return self.kernel.enqueue(queue, self.global_size, self.local_size,
                                   wait_for=wait_for, work=self.work)

    def bind(self, cl, queue):
        """enqueue(queue) as a call without arguments and without the profiler's record:
        pyopencl's own call with everything bound (1-2 µs less a launch than enqueue;
        a frame's chain while nothing traces, giga_tof_cl.network)."""
        return functools.partial(cl.enqueue_nd_range_kernel, queue, self.kernel.kernel,
                                 self.global_size, self.local_size)


class BoundChains:
    """Enqueues a frame's launch lists (Launch, Copy): while nothing traces launches, as
    calls with every argument bound (Launch.bind), made once per list (the lists live as
    long as their owner); else through enqueue, which the profiler records."""

    def __init__(self, rt):
        self.rt = rt
        self._calls: dict = {}      # id(list) -> (list, its bound calls)

    def enqueue(self, launches: list):
        """-> the last launch's event (None for an empty list)."""
        rt = self.rt
        event = None
        if rt.trace is not None:
            for launch in launches:
                event = launch.enqueue(rt.queue)
            return event
        entry = self._calls.get(id(launches))
        if entry is None or entry[0] is not launches:
            calls = [launch.bind(rt.cl, rt.queue) for launch in launches]
            entry = self._calls[id(launches)] = (launches, calls)
        for call in entry[1]:
            event = call()
        return event

    def clear(self) -> None:
        self._calls.clear()


# The kernel files whose exponentials go through kernels/common.h's EXP.
EXP_SOURCES = ("glr.cl", "giga.cl", "resample.cl", "motion.cl")


def own_exp_pays(rt) -> bool:
    """common.h's own exp (OWN_EXP) on CPU devices, the builtin on GPUs (exp in hardware).
    Measured (interleaved 320x240 streams, quiet machine), the exp kernels' device time with
    it: 0.85-0.88x on Intel's CPU runtime, 0.97x on Debian's PoCL 3.1, 0.99-1.03x on the pip
    PoCL (its library exp is called out of line, 3-4x slower per float8 call than this one,
    but the kernels around it hide that); it also keeps them independent of how a PoCL
    build's library was compiled."""
    return bool(rt.device.type & rt.cl.device_type.CPU)


def _launch(rt, filename, name, args, global_size, local_size, defines=None, work=None,
            label=None):
    if filename in EXP_SOURCES:
        defines = {**(defines or {}), "OWN_EXP": int(own_exp_pays(rt))}
    k = rt.new_kernel(filename, name, defines)
    if label:
        k.name = label
    k.set_args(*args)
    global_size = tuple(int(g) for g in global_size)
    if local_size is not None:
        local_size = fit_local_size(global_size, tuple(int(v) for v in local_size),
                                    *work_group_limits(rt, k, (filename, name, defines)))
    return Launch(k, global_size, local_size, work)


def divisor_at_most(n: int, cap: int) -> int:
    """Largest divisor of n that is <= cap (local sizes must divide global sizes)."""
    for d in range(min(n, cap), 0, -1):
        if n % d == 0:
            return d
    return 1


# GIGA_TOF_MAX_WORK_GROUP caps every kernel's work-group size below what the driver
# reports (a driver that reports more than it runs; tests of the fitting below).
MAX_WORK_GROUP_ENV = "GIGA_TOF_MAX_WORK_GROUP"
_WORK_GROUP_LIMITS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()   # rt -> {key: limits}


def work_group_limits(rt, kernel, key) -> tuple[int, tuple[int, ...]]:
    """(most work-items in one group, most along each dimension) for `kernel` on rt's
    device: the kernel's CL_KERNEL_WORK_GROUP_SIZE (drivers lower it for kernels that use
    many registers: rusticl reports 32 for every kernel here), the device's
    max_work_group_size and max_work_item_sizes, and GIGA_TOF_MAX_WORK_GROUP. The driver's
    figures are queried once per `key` (filename, kernel name, defines: one program)."""
    cache = _WORK_GROUP_LIMITS.setdefault(rt, {})
    key = (key[0], key[1], tuple(sorted((key[2] or {}).items())))
    if key not in cache:
        cl, device = rt.cl, rt.device
        cache[key] = (min(int(kernel.get_work_group_info(
                          cl.kernel_work_group_info.WORK_GROUP_SIZE, device)),
                          int(device.max_work_group_size)),
                      tuple(int(v) for v in device.max_work_item_sizes))
    limit, item_sizes = cache[key]
    cap = os.environ.get(MAX_WORK_GROUP_ENV, "").strip()
    if cap:
        if not cap.isdigit() or int(cap) < 1:
            raise InputError(f"{MAX_WORK_GROUP_ENV}={cap!r} is not a positive integer")
        limit = min(limit, int(cap))
    return max(limit, 1), item_sizes


def fit_local_size(global_size: tuple, local_size: tuple, limit: int,
                   item_sizes: tuple = ()) -> tuple:
    """`local_size` made legal for a kernel: each dimension a divisor of the global size
    within the device's item size, the product at most `limit`, the highest dimensions
    given up first (x, dimension 0, is the one PoCL vectorises and the rows are read
    along)."""
    local = [divisor_at_most(g, min(v, item_sizes[d] if d < len(item_sizes) else v))
             for d, (g, v) in enumerate(zip(global_size, local_size))]
    for d in reversed(range(len(local))):
        others = int(np.prod(local[:d] + local[d + 1:]))
        if others * local[d] <= limit:
            break
        local[d] = divisor_at_most(global_size[d], max(1, limit // others))
    return tuple(local)


# PoCL compiles a kernel once per local size, at its first launch (cached on disk): a local
# size chosen from the image size (a divisor of it) recompiles every kernel at a new
# resolution, a few tenths of a second each. The kernels that take `size_free_grid` get one
# local size at every resolution, their global size rounded up to it, and return at once
# in the work-items outside the image.
def size_free_grid(extent: tuple, local: tuple) -> tuple[tuple, tuple]:
    """(global size: `extent` rounded up to multiples of `local`, local)."""
    return tuple(-(-int(e) // int(v)) * int(v) for e, v in zip(extent, local)), tuple(local)


def i32(v):
    return np.int32(v)


def f32(v):
    return np.float32(v)


def run_numpy(rt, build, inputs, outputs, scratch=(), zero_outputs=False) -> list[np.ndarray]:
    """Numpy in, numpy out around a Launch builder (tests and validate; a frame never
    comes here): upload `inputs` as given (BLK ones already through to_blk), allocate
    `outputs` (a shape: PL, zeroed if zero_outputs; Blk(c, h, w): a zeroed BLK tensor) and
    zeroed `scratch` buffers (byte counts), call build(*inputs, *outputs, *scratch) for a
    Launch or a list of them, enqueue those, download the outputs ((C, h, w) interiors
    for Blk) and free every buffer."""
    bufs = []
    try:
        ins = [rt.upload(np.ascontiguousarray(a, np.float32)) for a in inputs]
        bufs += ins
        outs = [alloc_blk(rt, o.channels, o.h, o.w, o.lanes) if isinstance(o, Blk)
                else rt.alloc(int(np.prod(o)) * F32, zero=zero_outputs) for o in outputs]
        bufs += outs
        extra = [rt.alloc(n, zero=True) for n in scratch]
        bufs += extra
        launches = build(*ins, *outs, *extra)
        for launch in launches if isinstance(launches, list) else [launches]:
            launch.enqueue(rt.queue)
        return [from_blk(rt.download(b, (blk_nbytes(o.channels, o.h, o.w, o.lanes) // F32,)),
                         o.channels, o.h, o.w, o.lanes) if isinstance(o, Blk)
                else rt.download(b, tuple(o)) for b, o in zip(outs, outputs)]
    finally:
        rt.queue.finish()
        for b in bufs:
            rt.free(b)


# ----------------------------------------------------------------------------- buffers
@dataclass(frozen=True)
class Blk:
    """A BLK tensor of `channels` channels at h x w (an output shape of run_numpy), in
    blocks of `lanes` channels (kernels/common.h BLK_LANES)."""
    channels: int
    h: int
    w: int
    lanes: int = 16


# The network input's lanes: its 2 channels in one 2-lane block (BLK_LANES), which
# pad_edge_pl_to_blk writes and e0.0 (the direct kernel, conv3x3 a_lanes) reads: 1/8 of
# a 16-lane block's bytes (measured at 320x240: e0.0 0.6-0.7x the time, outputs equal).
INPUT_LANES = 2


def input_lanes(weights) -> int:
    """The lanes of the first conv's input: INPUT_LANES for the direct kernel, else 16 (a
    Winograd e0.0, which `giga-tof tune` may choose, reads 16-lane blocks)."""
    return INPUT_LANES if weights.variant == DIRECT else 16


def blocks(channels: int, lanes: int = 16) -> int:
    return -(-channels // lanes)


def blk_nbytes(channels: int, h: int, w: int, lanes: int = 16) -> int:
    return (blocks(channels, lanes) * (h + 2) * (w + 2) + BLK_SLACK_PIXELS) * lanes * F32


def alloc_blk(rt, channels: int, h: int, w: int, lanes: int = 16):
    """A zeroed BLK tensor (border, padding channels and slack stay zero forever)."""
    return rt.alloc(blk_nbytes(channels, h, w, lanes), zero=True)


def alloc_pl(rt, channels: int, h: int, w: int, zero: bool = False):
    return rt.alloc(channels * h * w * F32, zero=zero)


# The host-pointer arrays' alignment: a page (Intel's CPU runtime uses a host pointer as the
# buffer itself only when it is aligned; PoCL wants 128 bytes).
HOST_ALIGN = 4096


def host_memory_io(rt) -> bool:
    """Whether a frame's input and output go through host memory the device reads and
    writes itself (HostArray, zero-copy): on CPU devices, whose buffers are host memory.
    Elsewhere (GPUs, integrated ones too; simulators such as Oclgrind, which keep their own
    copy of a host pointer until it is mapped) through queued copies."""
    from giga_tof_cl.runtime import device_kind
    return device_kind(rt.device.platform, rt.device) == "CPU"


class HostArray:
    """A device buffer and a host array of `shape` for what crosses to and from the host
    every frame. Where `zero_copy` (host_memory_io), they are one memory: the buffer is made
    over the page-aligned array (CL_MEM_USE_HOST_PTR), so the host writes an input and reads
    a result in place, at moments when no command of the queue uses the buffer (before a
    frame is enqueued, after its wait), with no copy command and no worker woken for one.
    Elsewhere the buffer is the device's own and `to_device` / `from_device` enqueue the
    copies (non-blocking; -> the event, to be held until the wait). Tracked by the runtime
    like its other buffers (`rt.free` releases it)."""

    def __init__(self, rt, shape, dtype=np.float32, zero_copy: bool | None = None):
        self.rt, self.shape, self.dtype = rt, tuple(shape), np.dtype(dtype)
        self.zero_copy = host_memory_io(rt) if zero_copy is None else zero_copy
        nbytes = max(int(np.prod(self.shape)) * self.dtype.itemsize, 4)
        if not self.zero_copy:
            self.buffer = rt.alloc(nbytes)
            self.array = np.zeros(self.shape, self.dtype)
            return
        raw = np.zeros(nbytes + HOST_ALIGN, np.uint8)
        start = -raw.ctypes.data % HOST_ALIGN
        self.array = raw[start:start + int(np.prod(self.shape)) * self.dtype.itemsize] \
            .view(self.dtype).reshape(self.shape)
        cl = rt.cl
        self.buffer = cl.Buffer(rt.ctx, cl.mem_flags.READ_WRITE | cl.mem_flags.USE_HOST_PTR,
                                hostbuf=self.array)
        rt.adopt(self.buffer)     # the device's memory as much as any buffer here

    def to_device(self):
        """The host array's contents to the buffer: an enqueued copy, or None (zero-copy)."""
        if self.zero_copy:
            return None
        return self.rt.cl.enqueue_copy(self.rt.queue, self.buffer, self.array, is_blocking=False)

    def from_device(self):
        """The buffer's contents to the host array: an enqueued copy, or None (zero-copy)."""
        if self.zero_copy:
            return None
        return self.rt.cl.enqueue_copy(self.rt.queue, self.array, self.buffer, is_blocking=False)


def to_blk(a: np.ndarray, lanes: int = 16) -> np.ndarray:
    """Host-side (C, H, W) -> the flat BLK array (tests, uploads)."""
    c, h, w = a.shape
    nb = blocks(c, lanes)
    out = np.zeros((nb * lanes, h + 2, w + 2), np.float32)
    out[:c, 1:h + 1, 1:w + 1] = a
    flat = out.reshape(nb, lanes, h + 2, w + 2).transpose(0, 2, 3, 1).reshape(-1)
    return np.concatenate([flat, np.zeros(BLK_SLACK_PIXELS * lanes, np.float32)])


def from_blk(flat: np.ndarray, channels: int, h: int, w: int, lanes: int = 16) -> np.ndarray:
    """Host-side flat BLK array -> (C, H, W) interior."""
    nb = blocks(channels, lanes)
    a = flat[:nb * (h + 2) * (w + 2) * lanes].reshape(nb, h + 2, w + 2, lanes)
    a = a.transpose(0, 3, 1, 2).reshape(nb * lanes, h + 2, w + 2)
    return np.ascontiguousarray(a[:channels, 1:h + 1, 1:w + 1])


# ----------------------------------------------------------------------------- conv.cl
def conv_tile(cout: int, width: int, even: bool = False, gpu: bool = False) -> tuple[int, int]:
    """(NB, XT) register tile (docs/ENGINE.md, PoCL): 2 x 16 output channels x 10 pixels when
    there are >= 2 output blocks, else 1 x 16 x 16 pixels (XT = 20 spilled here: 16->16 at
    320x240 ran 3x slower than XT = 12-16). The same tile at every width above it (a row
    that is not a whole number of tiles ends in a partial one), so the kernels compiled for
    one frame size serve the others (PoCL builds one program per -D set; 10 and 16 divide
    every level's width at 320x240); a narrower row is one tile. NB must divide the output
    block count. even: XT even (fused pooling, conv.cl POOL). gpu: 1 x 16 channels x 2
    pixels (32 accumulator registers per work-item: the CPU tile's 320 would spill on a
    GPU; not timed on one yet)."""
    if gpu:
        return 1, 2 if width >= 2 or even else 1
    nb = 2 if blocks(cout) % 2 == 0 else 1
    xt = min(10 if nb == 2 else 16, max(width, 1))
    return nb, xt + (xt % 2 if even else 0)


def conv_weights(weight: np.ndarray, bias: np.ndarray, nb: int):
    """[Cout, Cin, 3, 3], [Cout] -> kernel layout [Cout/(16 NB)][Cin][3][3][16 NB] and the
    bias padded to a multiple of 16 NB (zeros keep padding channels at 0)."""
    w, b = _padded_cout(weight, bias, nb)
    group = 16 * nb
    cin = weight.shape[1]
    w = w.reshape(-1, group, cin, 3, 3).transpose(0, 2, 3, 4, 1)
    return np.ascontiguousarray(w).reshape(-1), b


def _padded_cout(weight: np.ndarray, bias: np.ndarray, nb: int):
    cout = weight.shape[0]
    padded = -(-cout // (16 * nb)) * 16 * nb
    w = np.zeros((padded, *weight.shape[1:]), np.float32)
    w[:cout] = weight
    b = np.zeros(padded, np.float32)
    b[:cout] = bias
    return w, b


DIRECT, WINOGRAD, WINOGRAD4 = "direct", "winograd", "winograd4"
# output tile side WM of the Winograd variants: F(2x2, 3x3) and F(4x4, 3x3) (winograd.cl)
WINOGRAD_TILE_SIDE = {WINOGRAD: 2, WINOGRAD4: 4}
# G of F(WM x WM, 3x3) (Lavin and Gray's points 0, +-1, +-2): U = G g G^T
WINOGRAD_G = {
    2: np.array([[1, 0, 0], [1 / 2, 1 / 2, 1 / 2], [1 / 2, -1 / 2, 1 / 2], [0, 0, 1]]),
    4: np.array([[1 / 4, 0, 0], [-1 / 6, -1 / 6, -1 / 6], [-1 / 6, 1 / 6, -1 / 6],
                 [1 / 24, 1 / 12, 1 / 6], [1 / 24, -1 / 12, 1 / 6], [0, 0, 1]]),
}


def winograd_pack(cout: int, nb: int) -> int:
    """PACK of winograd.cl: the input channels one vector of the last output block takes
    (2, 4 or 8 where that block holds at most 8, 4 or 2 used channels and all the layer's
    blocks are one work-item's, NB = blocks; else 1). heads.0 (22 = 16 + 6): 2; the paper
    form's (20 = 16 + 4): 4; ref_graph's (18): 8."""
    if blocks(cout) != nb:
        return 1
    used = cout - 16 * (nb - 1)
    lanes = max(2, 1 << (used - 1).bit_length())
    return 16 // lanes if lanes <= 8 else 1


def winograd_weights(weight: np.ndarray, bias: np.ndarray, nb: int, side: int = 2):
    """[Cout, Cin, 3, 3], [Cout] -> U = G g G^T (in float64, rounded once) in the layout of
    winograd.cl, [Cout/(16 NB)][(side + 2)^2 positions][Cin][16 NB], and the padded bias.
    With a winograd_pack PACK > 1 the last block's column is packed: its row r, lane
    j PACK + i holds U of output channel j and input channel r PACK + i (zeros past Cin
    and in the rows past Cin / PACK)."""
    w, b = _padded_cout(weight, bias, nb)
    g = WINOGRAD_G[side]
    u = np.einsum("ij,ocjk,lk->ocil", g, w.astype(np.float64), g)
    cout, cin = weight.shape[:2]
    npos = (side + 2) ** 2
    u = u.astype(np.float32).reshape(-1, 16 * nb, cin, npos).transpose(0, 3, 2, 1)
    pack = winograd_pack(cout, nb)
    if pack > 1:
        u = np.ascontiguousarray(u).reshape(1, npos, cin, nb, 16)
        lanes = 16 // pack
        rows = -(-cin // pack)
        last = np.zeros((npos, rows * pack, lanes), np.float32)
        last[:, :cin] = u[0, :, :, nb - 1, :lanes]
        u[0, :, :, nb - 1] = 0.0
        u[0, :, :rows, nb - 1] = last.reshape(npos, rows, pack, lanes).transpose(
            0, 1, 3, 2).reshape(npos, rows, 16)
    return np.ascontiguousarray(u).reshape(-1), b


def winograd_fits(h: int | None, w: int) -> bool:
    """winograd.cl runs any size (partial tiles read the zero border); h None: the size is
    unknown, so not."""
    return h is not None and h > 0 and w > 0


def winograd_tile(cout: int, width: int, variant: str = WINOGRAD) -> tuple[int, int]:
    """(NB, TX) default tile of winograd.cl: NB x TX float16 accumulators per position, as
    conv_tile's NB x XT: 2 (or 1 where the output blocks are odd) x 16 channels x 5 tiles,
    the same at every width above it (5 divides every level's tile count at 320x240 for
    F(2x2) and at its half and quarter levels for F(4x4)). Measured (one PoCL thread,
    alternating): NB 2 TX 4-8 and NB 4 TX 4-5 within 3 % of NB 2 TX 5 on 128->64 at
    80x60; NB 1: TX 5 0.91x the time of TX 10 on 16->16 at 320x240, TX 16 1.5x."""
    nb = 2 if blocks(cout) % 2 == 0 else 1
    return nb, min(5, max(width // WINOGRAD_TILE_SIDE[variant], 1))


def variant_fits(variant: str, h: int | None, w: int) -> bool:
    """Whether `variant` can run a conv at h x w (direct: always)."""
    return variant == DIRECT or (variant in WINOGRAD_TILE_SIDE and winograd_fits(h, w))


def default_variant(cin: int, cout: int, h: int | None, w: int, gpu: bool = False) -> str:
    """The conv variant a layer gets without a tuned entry (giga_tof_cl.tuning), on CPU
    devices: F(4x4, 3x3) for 16 or more input channels, the direct kernel below (and where
    the height is unknown). Measured on the pip PoCL (bench/conv_gflops.py, 320x240,
    alternating in one run, median device time over the direct kernel's): F(4x4) 0.46-0.54
    at 32-128 input channels (0.52 at 40x30, with partial tiles), 0.63-0.81 at 16-22 (e0.1,
    e1.0, heads.1, ref_graph.1), 2.1 at 2 (e0.0); F(2x2) slower than F(4x4) at every
    layer (0.66-0.97); docs/ENGINE.md. On GPUs untimed, so the direct one."""
    return WINOGRAD4 if not gpu and cin >= 16 and winograd_fits(h, w) else DIRECT


class ConvWeights:
    """A conv layer's weights on the device, in the layout its variant and tile want, and
    the tile's work-group size in tiles (CPU: ~16 tiles, PoCL pays per work-item; GPU: 128).
    variant: DIRECT (conv.cl, tile (NB, XT)), WINOGRAD or WINOGRAD4 (winograd.cl F(2x2, 3x3) or
    F(4x4, 3x3), tile (NB, TX); they need `height` and a size in multiples of 2 or 4). Without a `tile`: the variant and tile `giga-tof tune`
    measured best for this conv on this device (giga_tof_cl.tuning), else default_variant
    with conv_tile's or winograd_tile's tile."""

    def __init__(self, rt, weight: np.ndarray, bias: np.ndarray, width: int, tile=None,
                 even: bool = False, height: int | None = None, variant: str | None = None):
        from giga_tof_cl.tuning import tuned_tile

        self.cout, self.cin = weight.shape[:2]
        gpu = not rt.device.type & rt.cl.device_type.CPU
        self.group_tiles = 128 if gpu else 16
        tuned = tuned_tile(rt, self.cin, self.cout, height, width, even) \
            if tile is None and variant is None else None
        if tuned is not None:
            self.variant, self.nb, self.xt, self.group_tiles = tuned
        else:
            self.variant = variant or (default_variant(self.cin, self.cout, height, width, gpu)
                                       if tile is None else DIRECT)
            if self.variant in WINOGRAD_TILE_SIDE:
                if not variant_fits(self.variant, height, width):
                    raise ValueError(f"the {self.variant} conv needs the layer's height, got "
                                     f"{height}x{width}")
                self.nb, self.xt = tile or winograd_tile(self.cout, width, self.variant)
            elif self.variant == DIRECT:
                self.nb, self.xt = tile or conv_tile(self.cout, width, even, gpu)
            else:
                raise ValueError(f"unknown conv variant {self.variant!r}")
        if self.variant == DIRECT:
            w, b = conv_weights(weight, bias, self.nb)
        else:
            w, b = winograd_weights(weight, bias, self.nb, WINOGRAD_TILE_SIDE[self.variant])
        self.weight = rt.upload(w)
        self.bias = rt.upload(b)

    @property
    def tile(self) -> tuple:
        """(variant, NB, XT or TX, work-group width in tiles)."""
        return self.variant, self.nb, self.xt, self.group_tiles


def conv3x3(rt, a, b, weights: ConvWeights, out, cin_a: int, cin_b: int, h: int, w: int,
            lrelu: bool, label: str | None = None, group_tiles: int | None = None, pooled=None,
            store_full: bool = True, a_lanes: int = 16) -> Launch:
    """out = [lrelu](conv3x3(cat(a, b)) + bias), all BLK at h x w. b may be None (cin_b 0).
    With `pooled` (BLK at h/2 x w/2) also its 2x2 average pooling (conv.cl POOL; then out
    is written only if store_full). The kernel is the weights' variant: conv.cl or
    winograd.cl (the same operation on the same layouts).

    Geometry (direct): (ceil(w / XT), h, blocks / NB) work-items, each XT pixels x 16 NB
    channels (with pooled: rows 2y and 2y + 1, h / 2 work-items along y); Winograd F(WM x
    WM): (ceil(w / WM / TX), h / WM, blocks / NB), each TX WM x WM tiles x 16 NB channels;
    each rounded up to the local size conv_group(group_tiles) (default: the weights' choice
    per device; the explicit choice matters on PoCL). The profiler's FLOPs are the direct
    conv's for all (Winograd's GFLOP/s are direct-equivalent). a_lanes: a's channels a block
    (BLK_LANES; other than 16 on the direct kernel only, for inputs of at most that many
    channels)."""
    if cin_a + cin_b != weights.cin:
        raise ValueError(f"conv input channels {cin_a}+{cin_b} != weight's {weights.cin}")
    if a_lanes != 16 and (weights.variant != DIRECT or cin_a > a_lanes):
        raise ValueError(f"a {a_lanes}-lane input needs the direct kernel and at most "
                         f"{a_lanes} channels, got {weights.variant} with {cin_a}")
    nb, xt = weights.nb, weights.xt
    pool = pooled is not None
    side = WINOGRAD_TILE_SIDE.get(weights.variant)

    if pool and (xt % 2 and not side or w % 2 or h % 2):
        raise ValueError(f"fused pooling needs even XT and size, got XT {xt} at {h}x{w}")
    tiles = -(-w // (side * xt)) if side else -(-w // xt)
    rows = -(-h // side) if side else h // 2 if pool else h
    group_tiles = weights.group_tiles if group_tiles is None else group_tiles
    groups = blocks(weights.cout) // nb
    defines = {"CIN_A": cin_a, "CIN_B": cin_b, "NB": nb, "TX" if side else "XT": xt,
               "LRELU": int(lrelu), "POOL": int(pool), "STORE_FULL": int(store_full or not pool)}
    if a_lanes != 16:
        defines["A_LANES"] = a_lanes
    if side:
        defines["WM"] = side
        pack = winograd_pack(weights.cout, nb)
        if pack > 1 and cin_b and cin_a % pack:
            raise ValueError(f"a packed last block ({pack}) needs the first input's channels "
                             f"in multiples of it, got {cin_a}")
        defines["PACK"] = pack
    flops = 2 * 9 * (cin_a + cin_b) * weights.cout * h * w + (weights.cout * h * w if pool else 0)
    written = (weights.cout * h * w if defines["STORE_FULL"] else 0) + (
        weights.cout * h * w // 4 if pool else 0)
    nbytes = F32 * ((cin_a + cin_b) * h * w + written)
    filename, name = ("winograd.cl", "conv3x3_winograd") if side else ("conv.cl", "conv3x3")
    return _launch(rt, filename, name,
                   (a, b if b is not None else a, weights.weight, weights.bias, out,
                    pooled if pool else out, i32(h), i32(w)),
                   *size_free_grid((tiles, rows, groups), conv_group(group_tiles)), defines,
                   (flops, nbytes), label)


def conv_group(group_tiles: int) -> tuple[int, int, int]:
    """The conv kernels' local size for about `group_tiles` tiles a work-group, the same at
    every image size (size_free_grid): up to 4 tiles along x, the rest along y (measured
    at 320x240 against width-dependent shapes (divisors of the width): within noise)."""
    lx = min(group_tiles, 4)
    return lx, max(group_tiles // lx, 1), 1


# ----------------------------------------------------------------------------- resample.cl
# Local sizes of the resample.cl kernels (size_free_grid): 32 x 8 pixels for one output
# pixel a work-item (PoCL pays about 1 us per group); 8 work-items of one row for the table
# steps, each XR or VW outputs wide (measured at 320x240: as fast as a whole row a group,
# 8 x 8 was 17 % slower).
PIXEL_GROUP = (32, 8, 1)
# pad_edge_pl_to_blk: PAD_XT pixels a work-item (resample.cl), 8 x 4 work-items a group
# (measured at 320x240: the 2-lane input in 0.05 ms against 0.15-0.2 a pixel a work-item;
# groups of 8 x 4 to 40 x 1 within noise)
PAD_XT, PAD_GROUP = 8, (8, 4)
TABLE_GROUP = (8, 1, 1)


def upsample_blk(rt, src, dst, channels: int, h: int, w: int, oh: int, ow: int) -> Launch:
    """Bilinear, align_corners=True, BLK (C, h, w) -> BLK (C, oh, ow); per output pixel
    and block."""
    return _launch(rt, "resample.cl", "upsample_blk",
                   (src, dst, i32(h), i32(w), i32(oh), i32(ow)),
                   *size_free_grid((ow, oh, blocks(channels)), PIXEL_GROUP),
                   work=(8 * channels * oh * ow, F32 * 5 * channels * oh * ow))


# Separable resampling by tables (resample.cl): the engine's upsampling of PL outputs.
def bilinear_matrix(n_in: int, n_out: int) -> np.ndarray:
    """The 1-D bilinear align_corners=True interpolation n_in -> n_out as a dense float64
    (n_out, n_in) matrix whose entries are torch's float32 weights: scale = (n_in - 1) /
    (n_out - 1) in float32, src = scale o, i0 = floor(src), lambda = src - i0, i1 = i0 + 1
    clamped (the same arithmetic as resample.cl ac_scale)."""
    m = np.zeros((n_out, n_in))
    scale = np.float32(n_in - 1) / np.float32(n_out - 1) if n_out > 1 else np.float32(0)
    for o in range(n_out):
        src = np.float32(scale * np.float32(o))
        i0 = int(src)
        i1 = i0 + 1 if i0 < n_in - 1 else i0
        lam = np.float32(src - np.float32(i0))
        m[o, i0] += np.float32(1) - lam
        m[o, i1] += lam
    return m


def up_matrix(n: int, factor: int) -> np.ndarray:
    """1-D form of upsample by `factor`: one bilinear step for 2 and 4, and for 8 the
    composition of three x2 steps (docs/MODEL.md §2 up8). The 2-D operators are tensor products
    of these, so up8 along y of up8 along x equals up2 three times up to float32 rounding
    (products of the float32 weights are formed in float64, rounded once)."""
    if factor == 8:
        return bilinear_matrix(4 * n, 8 * n) @ bilinear_matrix(2 * n, 4 * n) @ bilinear_matrix(n, 2 * n)
    return bilinear_matrix(n, factor * n)


class ResampleTable:
    """A 1-D resampling matrix as (index, weight) [n_out][interp_taps] on the device: each
    row's nonzero entries (at most 2 for a bilinear step, 3 for up8), padded with weight 0."""

    def __init__(self, rt, matrix: np.ndarray):
        n_out = matrix.shape[0]
        nonzero = [np.flatnonzero(row) for row in matrix]
        self.interp_taps = max(len(nz) for nz in nonzero)
        index = np.zeros((n_out, self.interp_taps), np.int32)
        weight = np.zeros((n_out, self.interp_taps), np.float32)
        for o, nz in enumerate(nonzero):
            index[o, :len(nz)] = nz
            index[o, len(nz):] = nz[-1]
            weight[o, :len(nz)] = matrix[o, nz]
        self.n_out = n_out
        self.index, self.weight = rt.upload(index), rt.upload(weight)

    def release(self, rt):
        rt.free(self.index)
        rt.free(self.weight)


def resample_x(rt, src, rows, table: ResampleTable, channels: int, h: int, w: int,
               src_blk: bool = False, then: tuple | None = None) -> Launch:
    """x step: PL (or BLK, src_blk) (C, h, w) -> PL rows (C, h, table.n_out), XR outputs
    per work-item (8 where the width allows: 0.5x the time of one an item for up8 of the
    mapped graph at 320x240, equal values). then = (src2, rows2, channels2): a second PL
    tensor of the same size in the same launch (up8 of conf and the mapped graph)."""
    if then is not None and src_blk:
        raise ValueError("a second tensor in one x step is for PL inputs only")
    ow = table.n_out
    xr = vector_width(ow)
    defines = {"INTERP_TAPS": table.interp_taps, "XR": xr}
    if src_blk:     # per 16-channel block (contiguous in BLK)
        args = (src, rows, table.index, table.weight, i32(channels), i32(h), i32(w), i32(ow))
        grid = (ow // xr, h, blocks(channels))
    else:
        src2, rows2, extra = then or (src, rows, 0)
        args = (src, rows, src2, rows2, i32(channels), table.index, table.weight, i32(h),
                i32(w), i32(ow))
        channels += extra
        grid = (ow // xr, h, channels)
    return _launch(rt, "resample.cl", "resample_x_blk" if src_blk else "resample_x_pl",
                   args, *size_free_grid(grid, TABLE_GROUP), defines,
                   work=(2 * table.interp_taps * channels * h * ow,
                         F32 * (table.interp_taps + 1) * channels * h * ow))


def resample_y(rt, rows, dst, table: ResampleTable, channels: int, h: int, w: int,
               first: int = 0, step: int = 1, sigmoid: bool = False,
               then: tuple | None = None) -> Launch:
    """y step: PL rows (., h, w) -> PL (C, table.n_out, w), VW pixels per work-item; output
    channel c from rows channel first + step c; with sigmoid, its logistic. then =
    (channels2, first2, step2): channels2 more output channels after those, from rows
    channels first2 + step2 c, never with the logistic (mu and the GLR's bias in one
    launch)."""
    oh, vw = table.n_out, vector_width(w)
    extra, first2, step2 = then or (0, 0, 1)
    total = channels + extra
    return _launch(rt, "resample.cl", "resample_y",
                   (rows, dst, table.index, table.weight, i32(first), i32(step), i32(channels),
                    i32(first2), i32(step2), i32(h), i32(oh), i32(w)),
                   *size_free_grid((w // vw, oh, total), TABLE_GROUP),
                   {"INTERP_TAPS": table.interp_taps, "VW": vw, "SIGMOID": int(sigmoid)},
                   work=((2 * table.interp_taps * total + 4 * sigmoid * channels) * oh * w,
                         F32 * 2 * total * oh * w))


def pad_edge_pl_to_blk(rt, src, dst, channels, h, w, oh, ow, lanes: int = 16,
                       check=None) -> Launch:
    """docs/MODEL.md §1 padding of the network input: PL (C, h, w) -> BLK (C, oh, ow) (oh, ow
    from giga_tof_cl.padding.padded_size) in blocks of `lanes` channels, bottom/right edge
    replication. check: (int32 buffer, limit): the kernel also sets the buffer's first int
    to 1 where an input value v has !(|v| <= limit) (the frame's value check)."""
    args = (src, dst, i32(channels), i32(h), i32(w), i32(oh), i32(ow))
    if check is not None:
        args += (check[0], np.float32(check[1]))
    return _launch(rt, "resample.cl", "pad_edge_pl_to_blk", args,
                   *size_free_grid((-(-ow // PAD_XT), oh), PAD_GROUP),
                   {"LANES": lanes, "CHECK": int(check is not None)},
                   work=(0, F32 * 2 * channels * oh * ow))


def pad_edge_pl(rt, src, dst, channels, h, w, oh, ow) -> Launch:
    """The same padding, PL -> PL (the GLR's x0 is the padded input)."""
    return _launch(rt, "resample.cl", "pad_edge_pl",
                   (src, dst, i32(h), i32(w), i32(oh), i32(ow)),
                   *size_free_grid((ow, oh, channels), PIXEL_GROUP),
                   work=(0, F32 * 2 * channels * oh * ow))


def crop_pl(rt, src, dst, channels, h, w, oh, ow) -> Launch:
    """The crop back: PL (C, h, w) -> PL (C, oh, ow), top-left."""
    return _launch(rt, "resample.cl", "crop_pl",
                   (src, dst, i32(h), i32(w), i32(oh), i32(ow)),
                   *size_free_grid((ow, oh, channels), PIXEL_GROUP),
                   work=(0, F32 * 2 * channels * oh * ow))


# ----------------------------------------------------------------------------- glr.cl
# Vectorised along x by VW pixels per work-item (kernels/glr.cl): 8 when the width allows
# (always, at the network's padded full resolution), else 1.
def vector_width(w: int) -> int:
    return 8 if w % 8 == 0 else 1


def glr_vector_width(rt, w: int) -> int:
    """VW of the glr.cl kernels: 16 pixels (one 512-bit vector) on CPU devices where the
    row is a multiple of 16 (320x240), else vector_width. Measured at 320x240 (giga-tof
    profile, alternating runs of the two trees): docs/ENGINE.md."""
    if w % 16 == 0 and rt.device.type & rt.cl.device_type.CPU:
        return 16
    return vector_width(w)


# One local size for the per-pixel glr.cl kernels at every image size (size_free_grid): 8
# vectors of a row (64 pixels), so only x rounds up, not at all for widths that are multiples
# of 64. Measured on fuse_release at 320x240 (interleaved): as fast as the group fitted to the
# width (40 x 1); groups of several rows were slower (8 x 8: 1.3x, 4 x 16: 1.6x).
GLR_GROUP = (8, 1, 1)


def _glr(rt, name, args, w, h, planes, work, defines=None):
    vw = glr_vector_width(rt, w)
    extent = (w // vw, h) if planes is None else (w // vw, h, planes)
    return _launch(rt, "glr.cl", name, args, *size_free_grid(extent, GLR_GROUP[:len(extent)]),
                   {"VW": vw, **(defines or {})}, work)


def stencil_softmax(rt, logits, kernel, group: int, h: int, w: int, g_rows=None) -> Launch:
    """Softmax over the 9 taps of each of 2 components; component c's logits at channels
    c * group .. c * group + 8 of a PL tensor (or its x-resampled rows, g_rows as in
    _up_rows_args). Out: PL [2][9][h][w]. Per VW pixels and component."""
    g_args, g_defines = _g_rows_args(g_rows)
    return _glr(rt, "stencil_softmax", (logits, kernel, i32(group), *g_args, i32(h), i32(w)),
                w, h, 2, (2 * 9 * 4 * h * w, F32 * 2 * 18 * h * w), g_defines)


@dataclass(frozen=True)
class Temporal:
    """giga-tof-st's temporal term of the GLR (docs/MODEL.md §8): its target t (the warped
    previous output minus the bias) and weight tau ([2][h][w] device buffers,
    temporal_inputs' outputs) and two_s2 = 2 s_c^2 per component, s_c = exp(log_sigma[c])."""
    target: object
    tau: object
    two_s2: tuple

    @staticmethod
    def two_s2_of(log_sigma) -> tuple:
        """2 s_c^2 of the model's temporal.log_sigma [2], in float32 as torch forms it."""
        s = np.exp(np.asarray(log_sigma, np.float32).reshape(2))
        return tuple(float(np.float32(2) * (v * v)) for v in s)


def _temporal_args(temporal: Temporal | None):
    """The glr.cl TEMPORAL_ARGS (null buffers without the temporal term) and the define."""
    if temporal is None:
        return (None, None, f32(0), f32(0)), {"TEMPORAL": 0}
    return (temporal.target, temporal.tau, *(f32(v) for v in temporal.two_s2)), {"TEMPORAL": 1}


def glr_iteration(rt, x, x0, mu, kernel, bias, out, h, w, anchor: float, add_bias: bool,
                  bias_group: int = 10, bias_offset: int = 9,
                  temporal: Temporal | None = None) -> Launch:
    """One GLR iteration of docs/MODEL.md §3 for both components; `bias` is the guide G whose
    channel bias_group c + bias_offset is added when add_bias (the last iteration). With
    `temporal`, giga-tof-st's fidelity step (§8). Per VW pixels and component."""
    t_args, t_defines = _temporal_args(temporal)
    temporal_work = 0 if temporal is None else 3 * 9
    return _glr(rt, "glr_iteration",
                (x, x0, mu, kernel, bias, out, f32(anchor), i32(add_bias),
                 i32(bias_group), i32(bias_offset), *t_args, i32(h), i32(w)), w, h, 2,
                (2 * (9 * 2 + 4 + temporal_work) * h * w,
                 F32 * 2 * (9 + 5 + 2 * (temporal is not None)) * h * w), t_defines)


GLR_BAND = 16     # rows per band of glr_fused (halo overhead (n - 1) / 16)


def glr_fused_pays(rt) -> bool:
    """glr_fused on CPU devices: one work-item per band and component keeps a band in cache
    (measured on PoCL: 0.6x the time of 5 launches at 320x240 and 512x424, bitwise equal).
    A GPU wants many work-items per iteration instead: one launch per iteration there."""
    return bool(rt.device.type & rt.cl.device_type.CPU)


def glr_fused_scratch_nbytes(h: int, w: int, iterations: int, band: int = GLR_BAND) -> int:
    return -(-h // band) * 2 * 2 * (band + 2 * iterations) * w * F32


def glr_fused(rt, x0, mu, kernel, bias, out, scratch, h, w, anchor: float, iterations: int,
              bias_group: int = 10, bias_offset: int = 9, band: int = GLR_BAND,
              temporal: Temporal | None = None) -> Launch:
    """All `iterations` GLR iterations of glr_iteration (the last adding the bias; with
    `temporal`, giga-tof-st's fidelity step) in one launch: work-item (band of `band` rows,
    component), halos recomputed (glr.cl glr_fused); scratch of glr_fused_scratch_nbytes
    bytes."""
    bands = -(-h // band)
    t_args, t_defines = _temporal_args(temporal)
    temporal_work = 0 if temporal is None else 3 * 9
    # useful work (halos not counted); each input read once from memory
    work = (2 * (9 * 2 + 4 + temporal_work) * h * w * iterations,
            F32 * 2 * (9 + 5 + 2 * (temporal is not None)) * h * w)
    return _launch(rt, "glr.cl", "glr_fused",
                   (x0, mu, kernel, bias, out, scratch, f32(anchor), i32(bias_group),
                    i32(bias_offset), *t_args, i32(iterations), i32(h), i32(w)),
                   (bands, 2), (1, 1), {"VW": glr_vector_width(rt, w), "BAND": band, **t_defines},
                   work)


def _up_rows_args(rows, flag="UP_ROWS", taps_define="YT"):
    """Kernel arguments and defines for an upsampled input of the glr.cl kernels: rows =
    None (the input at full resolution) or (table, hr): the input is x-resampled rows
    (C, hr, W) and the y table finishes the upsampling inside the kernel. UP_ROWS: the
    fusion kernels' up8(conf), up8(mapped); G_ROWS: the guide G."""
    if rows is None:
        return (None, None, i32(0)), {flag: 0}
    table, hr = rows
    return (table.index, table.weight, i32(hr)), {flag: 1, taps_define: table.interp_taps}


def _g_rows_args(g_rows):
    return _up_rows_args(g_rows, "G_ROWS", "GT")


def fuse_release(rt, G, conf, mapped, kernel, h, w, rows=None, g_rows=None) -> Launch:
    """giga-tof fusion (docs/MODEL.md §4.4) at full resolution: kernel [2][9] from the guide's
    tap logits, up8(conf) [1] and up8(mapped) [2][9] (or their x-resampled rows, `rows`,
    and G's, `g_rows`, as in _up_rows_args)."""
    table_args, defines = _up_rows_args(rows)
    g_args, g_defines = _g_rows_args(g_rows)
    return _glr(rt, "fuse_release",
                (G, conf, mapped, kernel, *table_args, *g_args, i32(h), i32(w)),
                w, h, 2, (2 * 9 * 8 * h * w, F32 * 2 * 28 * h * w), {**defines, **g_defines})


def temporal_inputs(rt, v, conf, motion, G, bias, target, tau, h, w, tg_first: int,
                    regions: tuple, cell: int, rows=None, g_rows=None,
                    bias_first: int = 0) -> Launch:
    """giga-tof-st (docs/MODEL.md §8): the GLR's temporal target [2] = the previous output v
    [2][h][w] sampled at p + F(p), minus bias (planes bias_first, bias_first + 1 of a
    [.][h][w] tensor), and its weight tau [2] =
    up8(conf) sigmoid(up2(tg)), from conf (1 plane, or its x-resampled rows, `rows`), the
    region motion [2][rh][rw] (regions = (rh, rw), centres `cell` pixels apart; F its
    bilinear interpolation) and the guide-head tensor G whose channels tg_first,
    tg_first + 1 are tg (`g_rows` as in _up_rows_args). Per VW pixels, both components."""
    table_args, defines = _up_rows_args(rows)
    g_args, g_defines = _g_rows_args(g_rows)
    rh, rw = regions
    return _glr(rt, "temporal_inputs",
                (v, conf, motion, G, bias, target, tau, i32(tg_first), i32(bias_first),
                 i32(rh), i32(rw),
                 f32(cell), *table_args, *g_args, i32(h), i32(w)),
                w, h, None, (2 * (6 + 4 + 18) * h * w, F32 * 2 * 10 * h * w),
                {**defines, **g_defines})


def fuse_paper(rt, G, conf, mapped, weights, degree, lambda0, h, w, lambda_max,
               rows=None, g_rows=None) -> Launch:
    """giga-tof-paper eq. (6) fused graph Wt [2][9], degree Dt [2] and Lambda0 [2]."""
    table_args, defines = _up_rows_args(rows)
    g_args, g_defines = _g_rows_args(g_rows)
    return _glr(rt, "fuse_paper",
                (G, conf, mapped, weights, degree, lambda0, *table_args, *g_args,
                 f32(lambda_max), i32(h), i32(w)),
                w, h, 2, (2 * 9 * 7 * h * w, F32 * 2 * 40 * h * w), {**defines, **g_defines})


def softplus(v: float) -> float:
    """torch.nn.functional.softplus (beta 1, threshold 20) in float64."""
    return float(v) if v > 20 else float(np.log1p(np.exp(float(v))))


def paper_lambda(rt, x, lam_out, component: int, lam_c: float, lambda_max: float, h, w) -> Launch:
    """Lambda of a later stage for one component (docs/MODEL.md §5) from the GLR state x [2],
    strength 2 softplus(lam_c) precomputed here (a weight, constant per engine)."""
    strength = np.float32(2.0) * np.float32(softplus(lam_c))
    return _glr(rt, "paper_lambda",
                (x, lam_out, i32(component), f32(strength), f32(lambda_max), i32(h), i32(w)),
                w, h, None, (7 * h * w, F32 * 3 * h * w))


def paper_glr_iteration(rt, x, z, weights, degree, lam, out, component: int, h, w) -> Launch:
    """One inner iteration of eq. (14) for one component (out may be x, never z)."""
    return _glr(rt, "paper_glr_iteration",
                (x, z, weights, degree, lam, out, i32(component), i32(h), i32(w)), w, h, None,
                (9 * 2 * 5 * h * w, F32 * 23 * h * w))


class Copy:
    """A device-side buffer copy in a frame's chain (stream state hand-over). The profiler
    records it under LABEL; it is no kernel, so validate has no row for it (the streams'
    bitwise tests cover what it hands over)."""

    LABEL = "copy"

    def __init__(self, rt, src, dst, nbytes: int, src_offset: int = 0, dst_offset: int = 0):
        self.rt, self.src, self.dst = rt, src, dst
        self.nbytes, self.src_offset, self.dst_offset = int(nbytes), int(src_offset), int(dst_offset)

    def enqueue(self, queue, wait_for=None):
        event = self.bind(self.rt.cl, queue)(wait_for=wait_for)
        if self.rt.trace is not None:      # device time too: profiled as a kernel is
            self.rt.trace.append((self.LABEL, event, (0, 2 * self.nbytes)))
        return event

    def bind(self, cl, queue):
        """enqueue(queue) as a call without arguments (as Launch.bind)."""
        return functools.partial(cl.enqueue_copy, queue, self.dst, self.src,
                                 byte_count=self.nbytes, src_offset=self.src_offset,
                                 dst_offset=self.dst_offset)


def paper_glr_fused_scratch_nbytes(h: int, w: int, inner_iterations: int,
                                   band: int = GLR_BAND) -> int:
    return -(-h // band) * 2 * (band + 2 * inner_iterations) * w * F32


def paper_glr_fused(rt, x, weights, degree, lam, out, scratch, component: int, h, w,
                    inner_iterations: int, band: int = GLR_BAND) -> Launch:
    """All P inner iterations of eq. (14) for one component in one launch (glr.cl
    paper_glr_fused, row bands with halos): out [2][h][w] = the new state (x with the
    component's plane replaced)."""
    work = (9 * 2 * 5 * h * w * inner_iterations, F32 * 23 * h * w)
    return _launch(rt, "glr.cl", "paper_glr_fused",
                   (x, weights, degree, lam, out, scratch, i32(component),
                    i32(inner_iterations), i32(h), i32(w)),
                   (-(-h // band),), (1,), {"VW": glr_vector_width(rt, w), "BAND": band}, work)


def paper_glr(rt, y, weights, degree, lambda0, lam, out, h, w, inner_iterations: int,
              lambda_max: float, scratch, band_scratch=None, band: int = GLR_BAND) -> list:
    """giga-tof-paper unrolled GLR, eq. (14)-(15) (docs/MODEL.md §5, schedule as
    giga_tof_train.models.glr_paper): R = 1 + len(lam) stages, components I then Q, P inner
    iterations each. `out` [2][h][w] holds the GLR state x (x^0 = y, updated per component);
    scratch = three [2][h][w] buffers (two inner-iteration planes, the later stages' Lambda).
    With band_scratch (paper_glr_fused_scratch_nbytes(h, w, P, band) bytes) each
    component's P inner iterations are one paper_glr_fused launch, which writes the whole
    next state: the state alternates between scratch[0] and out (the first step reads y,
    the last writes out), with no copy launch (CPU devices)."""
    z = scratch[:2]
    lam_buf = scratch[2]
    plane = h * w * F32
    lam = np.asarray(lam, np.float32).reshape(-1, 2)
    stages = lam.shape[0] + 1
    if band_scratch is not None:
        seq: list = []
        state = y
        for step in range(2 * stages):
            r, c = step // 2 + 1, step % 2
            if r == 1:
                lam_c = lambda0
            else:
                seq.append(paper_lambda(rt, state, lam_buf, c, float(lam[r - 2, c]),
                                        lambda_max, h, w))
                lam_c = lam_buf
            # the steps left after this one decide its buffer, so that the last is out's
            dst = out if (2 * stages - 1 - step) % 2 == 0 else z[0]
            seq.append(paper_glr_fused(rt, state, weights, degree, lam_c, dst, band_scratch, c,
                                       h, w, inner_iterations, band))
            state = dst
        return seq
    seq = [Copy(rt, y, out, 2 * plane)]
    for r in range(1, stages + 1):
        for c in (0, 1):
            if r == 1:
                lam_c = lambda0
            else:
                seq.append(paper_lambda(rt, out, lam_buf, c, float(lam[r - 2, c]), lambda_max, h, w))
                lam_c = lam_buf
            for i in range(inner_iterations):
                src = out if i == 0 else z[(i - 1) % 2]
                last = i == inner_iterations - 1
                dst = out if last and inner_iterations > 1 else z[i % 2]
                seq.append(paper_glr_iteration(rt, out, src, weights, degree, lam_c, dst, c, h, w))
            if inner_iterations == 1:
                seq.append(Copy(rt, z[0], out, plane, c * plane, c * plane))
    return seq
