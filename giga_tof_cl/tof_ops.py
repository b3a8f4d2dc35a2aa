"""Wrappers for kernels/tof.cl (ToF physics on OpenCL), launch geometry next to each.

Each kernel has two forms:
- `enqueue_<name>(rt, <cl.Buffers>..., height, width, ...) -> cl.Event`: enqueues on
  rt.queue and returns without waiting (for chaining inside the Engine's frame);
- `<name>(rt, <numpy arrays>...) -> numpy arrays`: upload, run, download (tests, tools).

Buffer layouts are the planar float32 ones documented at the top of kernels/tof.cl; the
numpy references and all physics conventions are in giga_tof_cl.tof.
"""
from __future__ import annotations

import numpy as np

from giga_tof_cl import tof
from giga_tof_cl.errors import InputError

SOURCE = "tof.cl"
# Elementwise and per-pixel kernels: 64 pixels per work-group along dimension 0 (x), one
# frequency per index of dimension 1; explicit because PoCL's default choice is slower.
LOCAL_PIXELS = 64


def _pixel_grid(pixels: int, planes: int = 1):
    padded = -(-pixels // LOCAL_PIXELS) * LOCAL_PIXELS
    if planes == 1:
        return (padded,), (LOCAL_PIXELS,)
    return (padded, planes), (LOCAL_PIXELS, 1)


def _float_list(values) -> str:
    # -D value for a program-scope __constant array initialiser: "1.5f,2.25f"
    return ",".join(f"{float(v)!r}f" for v in values)


def frequency_defines(freqs) -> dict:
    """-D constants of the per-frequency kernels: metres per phase cycle and its inverse."""
    ranges = np.array([tof.unit_range(f) for f in tof._check_frequencies(freqs)])
    return {"NUM_FREQS": len(ranges), "UNIT_RANGES": _float_list(ranges),
            "INV_RANGES": _float_list(1.0 / ranges)}


def unwrap_defines(plan: tof.UnwrapPlan) -> dict:
    """-D constants of the unwrapping kernels, from the plan numpy's `tof.unwrap` uses."""
    d = frequency_defines(plan.frequencies_hz)
    d.update({"NUM_CANDIDATES": plan.num_candidates, "FINEST": plan.finest,
              "LS_WEIGHTS": _float_list(plan.ls_weight), "MAX_RANGE": float(plan.max_range)})
    return d


def _i32(x):
    return np.int32(x)


def _f32(x):
    return np.float32(x)


def _as_f32(a, name, ndim=None):
    a = np.asarray(a)
    if a.dtype.kind not in "fiu":
        raise InputError(f"{name} must be a numeric array, got dtype {a.dtype}")
    if ndim is not None and a.ndim != ndim:
        raise InputError(f"{name} has shape {a.shape}; expected {ndim} dimensions")
    return np.ascontiguousarray(a, dtype=np.float32)


def _run(rt, enqueue, inputs, out_shapes):
    """Upload inputs, call enqueue(in_bufs, out_bufs), download outputs, free everything."""
    bufs = [rt.upload(a) for a in inputs]
    outs = [rt.alloc(int(np.prod(s)) * 4) for s in out_shapes]
    try:
        enqueue(bufs, outs).wait()
        return [rt.download(b, s) for b, s in zip(outs, out_shapes)]
    finally:
        for b in bufs + outs:
            rt.free(b)


# --- eq. (3) --------------------------------------------------------------------------------

def enqueue_correlation_to_iq(rt, samples_buf, iq_buf, thetas, num_freqs, height, width,
                              wait_for=None):
    """samples (F, N, H, W) -> I/Q (F, 2, H, W); the N phase offsets are -D constants."""
    thetas = np.asarray(thetas, dtype=np.float64).reshape(-1)
    if thetas.size < 3:
        raise InputError(f"need at least 3 phase steps, got {thetas.size}")
    k = rt.kernel(SOURCE, "correlation_to_iq",
                  {"NUM_STEPS": thetas.size, "STEP_COS": _float_list(np.cos(thetas)),
                   "STEP_SIN": _float_list(np.sin(thetas))})
    pixels = height * width
    gs, ls = _pixel_grid(pixels, num_freqs)
    return k(rt.queue, gs, ls, samples_buf, iq_buf, _i32(pixels), wait_for=wait_for)


def correlation_to_iq(rt, samples, thetas):
    """numpy form: samples (F, N, H, W) -> iq (F, 2, H, W)."""
    samples = _as_f32(samples, "correlation samples", 4)
    nf, n, h, w = samples.shape
    if n != np.asarray(thetas).size:
        raise InputError(f"correlation samples have {n} phase steps, thetas {np.size(thetas)}")
    (iq,) = _run(rt, lambda i, o: enqueue_correlation_to_iq(rt, i[0], o[0], thetas, nf, h, w),
                 [samples], [(nf, 2, h, w)])
    return iq


# --- eq. (4) and synthesis ------------------------------------------------------------------

def enqueue_iq_to_phase_depth_amplitude(rt, iq_buf, phase_buf, depth_buf, amplitude_buf, freqs,
                                        height, width, wait_for=None):
    """I/Q (F, 2, H, W) -> phase, depth, amplitude, each (F, H, W)."""
    k = rt.kernel(SOURCE, "iq_to_phase_depth_amplitude", frequency_defines(freqs))
    pixels = height * width
    gs, ls = _pixel_grid(pixels, len(freqs))
    return k(rt.queue, gs, ls, iq_buf, phase_buf, depth_buf, amplitude_buf, _i32(pixels),
             wait_for=wait_for)


def iq_to_phase_depth_amplitude(rt, iq, freqs):
    iq = _as_f32(iq, "I/Q", 4)
    nf, _, h, w = _check_iq(iq, freqs)
    return tuple(_run(
        rt, lambda i, o: enqueue_iq_to_phase_depth_amplitude(rt, i[0], *o, freqs, h, w),
        [iq], [(nf, h, w)] * 3))


def enqueue_depth_amplitude_to_iq(rt, depth_buf, amplitude_buf, iq_buf, freqs, height, width,
                                  wait_for=None):
    """depth (H, W) and amplitude (F, H, W) -> I/Q (F, 2, H, W)."""
    k = rt.kernel(SOURCE, "depth_amplitude_to_iq", frequency_defines(freqs))
    pixels = height * width
    gs, ls = _pixel_grid(pixels, len(freqs))
    return k(rt.queue, gs, ls, depth_buf, amplitude_buf, iq_buf, _i32(pixels),
             wait_for=wait_for)


def depth_amplitude_to_iq(rt, depth, amplitude, freqs):
    """numpy form; amplitude (H, W) is used for every frequency."""
    depth = _as_f32(depth, "depth", 2)
    h, w = depth.shape
    nf = len(freqs)
    amplitude = np.ascontiguousarray(
        np.broadcast_to(_as_f32(amplitude, "amplitude"), (nf, h, w)), dtype=np.float32)
    (iq,) = _run(rt, lambda i, o: enqueue_depth_amplitude_to_iq(rt, i[0], i[1], o[0], freqs, h, w),
                 [depth, amplitude], [(nf, 2, h, w)])
    return iq


def _check_iq(iq, freqs):
    if iq.ndim != 4 or iq.shape[1] != 2:
        raise InputError(f"I/Q array has shape {iq.shape}; expected (F, 2, H, W)")
    if iq.shape[0] != len(freqs):
        raise InputError(f"I/Q has {iq.shape[0]} frequencies but {len(freqs)} were given")
    return iq.shape


# --- network space (MODEL.md §1) ------------------------------------------------------------

def _network_kernel(rt, name, companding):
    if companding not in tof.COMPANDINGS:
        raise InputError(f"unknown companding '{companding}' "
                         f"(known: {', '.join(tof.COMPANDINGS)})")
    return rt.kernel(SOURCE, name, {"COMPANDING": tof.COMPANDINGS.index(companding)})


def _enqueue_network(name, rt, iq_buf, out_buf, scale, companding, num_freqs, height, width,
                     wait_for):
    k = _network_kernel(rt, name, companding)
    pixels = height * width
    gs, ls = _pixel_grid(pixels, num_freqs)
    return k(rt.queue, gs, ls, iq_buf, out_buf, _f32(scale), _i32(pixels), wait_for=wait_for)


def enqueue_to_network(rt, iq_buf, out_buf, scale, companding, num_freqs, height, width,
                       wait_for=None):
    """Sensor I/Q (F, 2, H, W) -> network space; out_buf may be iq_buf (in place)."""
    return _enqueue_network("to_network", rt, iq_buf, out_buf, scale, companding, num_freqs,
                            height, width, wait_for)


def enqueue_from_network(rt, iq_buf, out_buf, scale, companding, num_freqs, height, width,
                         wait_for=None):
    """Network-space I/Q (F, 2, H, W) -> sensor space; out_buf may be iq_buf (in place)."""
    return _enqueue_network("from_network", rt, iq_buf, out_buf, scale, companding, num_freqs,
                            height, width, wait_for)


def _network(rt, enqueue, iq, scale, companding):
    iq = _as_f32(iq, "I/Q")
    if iq.ndim == 3:
        return _network(rt, enqueue, iq[None], scale, companding)[0]
    if iq.ndim != 4 or iq.shape[1] != 2:
        raise InputError(f"I/Q array has shape {iq.shape}; expected (F, 2, H, W) or (2, H, W)")
    nf, _, h, w = iq.shape
    (out,) = _run(rt, lambda i, o: enqueue(rt, i[0], o[0], scale, companding, nf, h, w),
                  [iq], [iq.shape])
    return out


def to_network(rt, iq, scale, companding):
    return _network(rt, enqueue_to_network, iq, scale, companding)


def from_network(rt, iq, scale, companding):
    return _network(rt, enqueue_from_network, iq, scale, companding)


# --- multi-frequency phase unwrapping ------------------------------------------------------

def enqueue_unwrap(rt, phases_buf, amplitudes_buf, depth_buf, confidence_buf, valid_buf,
                   plan: tof.UnwrapPlan, height, width, min_amplitude=0.0,
                   min_amplitude_sum=0.0, min_confidence=0.0, wait_for=None):
    """phases, amplitudes (F, H, W) -> depth, confidence, valid (H, W) float32 (valid 1/0).
    `plan` = tof.unwrap_plan(freqs, max_range): the same candidates numpy enumerates."""
    k = rt.kernel(SOURCE, "phase_unwrap", unwrap_defines(plan))
    pixels = height * width
    gs, ls = _pixel_grid(pixels)
    return k(rt.queue, gs, ls, phases_buf, amplitudes_buf, depth_buf, confidence_buf, valid_buf,
             _f32(min_amplitude), _f32(min_amplitude_sum), _f32(min_confidence), _i32(pixels),
             wait_for=wait_for)


def enqueue_unwrap_iq(rt, iq_buf, depth_buf, confidence_buf, valid_buf, plan: tof.UnwrapPlan,
                      height, width, min_amplitude=0.0, min_amplitude_sum=0.0,
                      min_confidence=0.0, wait_for=None):
    """Sensor I/Q (F, 2, H, W) -> depth, confidence, valid (H, W): eq. (4) fused with
    unwrapping (one pass; what the Engine uses after from_network)."""
    k = rt.kernel(SOURCE, "phase_unwrap_iq", unwrap_defines(plan))
    pixels = height * width
    gs, ls = _pixel_grid(pixels)
    return k(rt.queue, gs, ls, iq_buf, depth_buf, confidence_buf, valid_buf,
             _f32(min_amplitude), _f32(min_amplitude_sum), _f32(min_confidence), _i32(pixels),
             wait_for=wait_for)


def unwrap(rt, phases, amplitudes, freqs, max_range=tof.DEFAULT_MAX_RANGE, **thresholds):
    """numpy form of enqueue_unwrap, same signature and outputs as tof.unwrap."""
    plan = tof.unwrap_plan(freqs, max_range)
    phases = _as_f32(phases, "phases", 3)
    amplitudes = _as_f32(amplitudes, "amplitudes", 3)
    if phases.shape[0] != len(freqs) or amplitudes.shape != phases.shape:
        raise InputError(f"phases {phases.shape} / amplitudes {amplitudes.shape}: expected "
                         f"({len(freqs)}, H, W) each")
    _, h, w = phases.shape
    depth, conf, valid = _run(
        rt, lambda i, o: enqueue_unwrap(rt, i[0], i[1], *o, plan, h, w, **thresholds),
        [phases, amplitudes], [(h, w)] * 3)
    return depth, conf, valid > 0.5


def unwrap_iq(rt, iq, freqs, max_range=tof.DEFAULT_MAX_RANGE, **thresholds):
    """numpy form of enqueue_unwrap_iq: iq (F, 2, H, W) -> (depth, confidence, valid)."""
    plan = tof.unwrap_plan(freqs, max_range)
    iq = _as_f32(iq, "I/Q", 4)
    _, _, h, w = _check_iq(iq, freqs)
    depth, conf, valid = _run(
        rt, lambda i, o: enqueue_unwrap_iq(rt, i[0], *o, plan, h, w, **thresholds),
        [iq], [(h, w)] * 3)
    return depth, conf, valid > 0.5
