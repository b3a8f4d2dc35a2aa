"""Wrappers for kernels/tof.cl (the sensor-space chain of a frame), launch geometry next
to each.

As in giga_tof_cl.ops, each `launch_<kernel>(rt, <cl.Buffers>..., ...)` returns an
`ops.Launch` with its arguments set once: `Engine.denoise` builds its chain once per
(frequencies, size, settings) and enqueues it every frame. The numpy forms below them
(through ops.run_numpy: tests, validate) carry the kernel's plain name.

Buffer layouts are the planar float32 ones documented at the top of kernels/tof.cl; the
numpy references are giga_tof_cl.tof (physics) and giga_tof_cl.depth (trusted depth).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from giga_tof_cl import depth as depth_model
from giga_tof_cl import ops, tof
from giga_tof_cl.errors import InputError
from giga_tof_cl.ops import Launch, f32, i32, run_numpy, size_free_grid

SOURCE = "tof.cl"
# The depth stage runs VECTOR_WIDTH consecutive pixels of a row per work-item (tof.cl).
VECTOR_WIDTH = 8
# Local sizes (ops.size_free_grid): the depth stage's 8 vectors x 16 rows (PoCL pays about
# 1 us per group, so groups span rows; at 320x240 within the noise of the whole-row groups
# chosen from the size before), 64 pixels for the per-pixel kernels.
DEPTH_LOCAL = (8, 16)
PIXEL_LOCAL = 64


@dataclass(frozen=True)
class DepthGeometry:
    """The depth stage's buffer shapes at one image size (kernels/tof.cl, top): outputs
    (h, ow), padded planes (ph, pw) with a zero border of `pad` pixels."""
    h: int
    w: int
    vw: int = VECTOR_WIDTH
    pad: int = depth_model.KDE_RADIUS

    @property
    def ow(self) -> int:
        return -(-self.w // self.vw) * self.vw

    @property
    def pw(self) -> int:
        return self.ow + 2 * self.pad

    @property
    def ph(self) -> int:
        return self.h + 2 * self.pad

    @property
    def padded_floats(self) -> int:
        return self.ph * self.pw

    @property
    def output_floats(self) -> int:
        return self.h * self.ow

    @property
    def grid(self):
        return size_free_grid((self.ow // self.vw, self.h), DEPTH_LOCAL)

    def crop_output(self, a: np.ndarray) -> np.ndarray:
        return a[..., :self.w] if self.ow != self.w else a

    def crop_padded(self, a: np.ndarray) -> np.ndarray:
        return a[..., self.pad:self.pad + self.h, self.pad:self.pad + self.w]

    def padded(self, a) -> np.ndarray:
        """(..., h, w) -> (..., ph, pw) with the zero border and column padding."""
        a = np.asarray(a, np.float32)
        out = np.zeros(a.shape[:-2] + (self.ph, self.pw), np.float32)
        out[..., self.pad:self.pad + self.h, self.pad:self.pad + self.w] = a
        return out


def _pixel_grid(pixels: int, planes: int):
    return size_free_grid((pixels, planes), (PIXEL_LOCAL, 1))


def _launch(rt, name, defines, args, grid) -> Launch:
    return ops._launch(rt, SOURCE, name, args, *grid, defines=defines)


def _float_list(values) -> str:
    # -D value for a program-scope __constant array initialiser: "1.5f,2.25f"
    return ",".join(f"{float(v)!r}f" for v in values)


def unwrap_defines(plan: tof.UnwrapPlan, geometry: DepthGeometry) -> dict:
    """-D constants of the unwrapping kernels, from the plan numpy's `tof.unwrap` uses."""
    ranges = np.asarray(plan.unit_range, np.float64)
    return {"VW": geometry.vw, "PAD": geometry.pad, "NUM_FREQS": len(ranges), "UNIT_RANGES": _float_list(ranges),
            "INV_RANGES": _float_list(1.0 / ranges), "NUM_CANDIDATES": plan.num_candidates,
            "FINEST": plan.finest, "LS_WEIGHTS": _float_list(plan.ls_weight),
            "MAX_RANGE": f"{float(plan.max_range)!r}f",
            "NO_HYPOTHESIS": f"{depth_model.NO_HYPOTHESIS!r}f"}


def kde_defines(geometry: DepthGeometry) -> dict:
    """-D constants of unwrap_kde and depth_confidence: the method's constants (depth.py)."""
    return {"VW": geometry.vw, "PAD": geometry.pad, "KDE_RADIUS": depth_model.KDE_RADIUS,
            "KDE_SPATIAL": _float_list(depth_model.spatial_weights()),
            "INV_2S2": f"{1.0 / (2.0 * depth_model.RESIDUAL_SIGMA ** 2)!r}f",
            "INV_2H2": f"{1.0 / (2.0 * depth_model.DEPTH_BANDWIDTH ** 2)!r}f",
            "INV_2R2": f"{1.0 / (2.0 * depth_model.REFINE_BANDWIDTH ** 2)!r}f",
            "AMPLITUDE_FLOOR": f"{depth_model.AMPLITUDE_FLOOR!r}f",
            "RATIO_FLOOR": f"{depth_model.RATIO_FLOOR!r}f",
            "DEPTH_FLOOR": f"{depth_model.DEPTH_FLOOR!r}f",
            "RESIDUAL_FLOOR": f"{depth_model.RESIDUAL_FLOOR!r}f"}


def calibration_array(calibration: depth_model.Calibration) -> np.ndarray:
    """The depth_confidence kernel's calibration buffer: bias, then one weight a feature."""
    return np.array([calibration.bias, *calibration.weights], np.float32)


# --- network space (MODEL.md §1): I/Q (F, 2, H, W), in place allowed -----------------------

def _network_defines(companding: str) -> dict:
    if companding not in tof.COMPANDINGS:
        raise InputError(f"unknown companding '{companding}' "
                         f"(known: {', '.join(tof.COMPANDINGS)})")
    return {"COMPANDING": tof.COMPANDINGS.index(companding)}


def launch_to_network(rt, iq_buf, out_buf, scale, companding, num_freqs, h, w) -> Launch:
    """Sensor I/Q -> network space; out_buf may be iq_buf."""
    return _launch(rt, "to_network", _network_defines(companding),
                   (iq_buf, out_buf, f32(scale), i32(h * w)), _pixel_grid(h * w, num_freqs))


def launch_from_network(rt, iq_buf, out_buf, scale, companding, num_freqs, h, w) -> Launch:
    """Network-space I/Q -> sensor space; out_buf may be iq_buf."""
    return _launch(rt, "from_network", _network_defines(companding),
                   (iq_buf, out_buf, f32(scale), i32(h * w)), _pixel_grid(h * w, num_freqs))


# --- depth from I/Q (DepthGeometry buffers; I/Q and the usable plane with VECTOR_WIDTH ----
# --- floats of slack) --------------------------------------------------------------------

def launch_input_usable(rt, iq_buf, usable_buf, plan: tof.UnwrapPlan, g: DepthGeometry) -> Launch:
    """Sensor I/Q before the network -> usable (H, W): 1 where some I or Q is non-zero."""
    p = g.h * g.w
    return _launch(rt, "input_usable", unwrap_defines(plan, g), (iq_buf, usable_buf, i32(p)),
                   size_free_grid((p,), (PIXEL_LOCAL,)))


def launch_phase_unwrap_iq(rt, iq_buf, usable_buf, depth_buf, confidence_buf, valid_buf,
                           plan: tof.UnwrapPlan, g: DepthGeometry, min_confidence=0.0) -> Launch:
    """Per-pixel unwrapping (`tof.unwrap` of the I/Q's eq. (4)): I/Q (F, 2, H, W) and the
    usable plane -> depth, confidence, valid outputs."""
    return _launch(rt, "phase_unwrap_iq", unwrap_defines(plan, g),
                   (iq_buf, usable_buf, depth_buf, confidence_buf, valid_buf,
                    f32(min_confidence), i32(g.w), i32(g.h)), g.grid)


def launch_unwrap_hypotheses(rt, iq_buf, usable_buf, hyp_depth_buf, hyp_residual_buf,
                             amplitude_buf, plan: tof.UnwrapPlan, g: DepthGeometry) -> Launch:
    """I/Q (F, 2, H, W) and the usable plane -> hypotheses depth, residual (2 padded planes
    each), mean amplitude (padded)."""
    return _launch(rt, "unwrap_hypotheses", unwrap_defines(plan, g),
                   (iq_buf, usable_buf, hyp_depth_buf, hyp_residual_buf, amplitude_buf,
                    i32(g.w), i32(g.h)), g.grid)


def launch_unwrap_kde(rt, hyp_depth_buf, hyp_residual_buf, amplitude_buf, depth_buf,
                      margin_buf, residual_buf, g: DepthGeometry) -> Launch:
    """The 5x5 kernel-density vote -> depth, margin, residual (padded)."""
    return _launch(rt, "unwrap_kde", kde_defines(g),
                   (hyp_depth_buf, hyp_residual_buf, amplitude_buf, depth_buf, margin_buf,
                    residual_buf, i32(g.w), i32(g.h)), g.grid)


def temporal_defines(geometry: DepthGeometry) -> dict:
    """kde_defines plus depth_confidence's temporal form and temporal_confidence's G3."""
    return {**kde_defines(geometry), "LOGIT_RANGE": f"{depth_model.LOGIT_RANGE!r}f",
            "TEMPORAL_G": _float_list(depth_model.temporal_weights())}


def launch_depth_confidence(rt, kde_depth_buf, margin_buf, residual_buf, amplitude_buf,
                            calibration_buf, depth_buf, confidence_buf, valid_buf,
                            min_confidence, g: DepthGeometry, temporal: bool = False) -> Launch:
    """Flying-pixel features + logistic confidence + the refined depth (padded inputs) ->
    depth (0 where invalid), confidence, valid (1/0) outputs; `temporal`: depth of every
    usable pixel, the clamped logit in confidence_buf, usable in valid_buf (the inputs of
    launch_temporal_confidence)."""
    return _launch(rt, "depth_confidence", temporal_defines(g) if temporal else kde_defines(g),
                   (kde_depth_buf, margin_buf, residual_buf, amplitude_buf, calibration_buf,
                    depth_buf, confidence_buf, valid_buf, f32(min_confidence), i32(g.w),
                    i32(g.h)), g.grid)


def launch_temporal_confidence(rt, logit_buf, previous_buf, motion_buf, state_buf, depth_buf,
                               confidence_buf, valid_buf, regions, cell: float,
                               temporal: tuple, min_confidence, has_previous: bool,
                               g: DepthGeometry) -> Launch:
    """depth.temporal_confidence on the device: logit and usable planes (depth_confidence's
    temporal form), the previous state and the region motion [2][rh][rw] -> this frame's
    state, confidence, validity and depth (0 where invalid), in place."""
    beta, floor = temporal
    return _launch(rt, "temporal_confidence", temporal_defines(g),
                   (logit_buf, previous_buf, motion_buf, state_buf, depth_buf, confidence_buf,
                    valid_buf, i32(regions[0]), i32(regions[1]), f32(cell), f32(beta),
                    f32(floor), f32(min_confidence), i32(int(has_previous)), i32(g.w),
                    i32(g.h)), g.grid)


# --- numpy forms (tests, validate) ----------------------------------------------------------

def _as_f32(a, name, ndim=None):
    a = np.asarray(a)
    if a.dtype.kind not in "fiu":
        raise InputError(f"{name} must be a numeric array, got dtype {a.dtype}")
    if ndim is not None and a.ndim != ndim:
        raise InputError(f"{name} has shape {a.shape}; expected {ndim} dimensions")
    return np.ascontiguousarray(a, dtype=np.float32)


def _check_iq(iq, freqs):
    if iq.ndim != 4 or iq.shape[1] != 2:
        raise InputError(f"I/Q array has shape {iq.shape}; expected (F, 2, H, W)")
    if iq.shape[0] != len(freqs):
        raise InputError(f"I/Q has {iq.shape[0]} frequencies but {len(freqs)} were given")
    return iq.shape


def _network(rt, launch, iq, scale, companding):
    iq = _as_f32(iq, "I/Q")
    if iq.ndim == 3:
        return _network(rt, launch, iq[None], scale, companding)[0]
    if iq.ndim != 4 or iq.shape[1] != 2:
        raise InputError(f"I/Q array has shape {iq.shape}; expected (F, 2, H, W) or (2, H, W)")
    nf, _, h, w = iq.shape
    (out,) = run_numpy(rt, lambda i, o: launch(rt, i, o, scale, companding, nf, h, w),
                        [iq], [iq.shape])
    return out


def to_network(rt, iq, scale, companding):
    return _network(rt, launch_to_network, iq, scale, companding)


def from_network(rt, iq, scale, companding):
    return _network(rt, launch_from_network, iq, scale, companding)


def _with_slack(a):
    return np.concatenate([np.asarray(a, np.float32).reshape(-1), np.zeros(VECTOR_WIDTH, np.float32)])


def _usable_plane(usable, h, w):
    """The usable plane of the numpy forms: given (bool (H, W)) or all usable."""
    return _with_slack(np.ones((h, w)) if usable is None else np.asarray(usable, bool))


def input_usable(rt, iq, freqs):
    """numpy form: sensor I/Q (F, 2, H, W) -> bool (H, W), some I or Q non-zero."""
    plan = tof.unwrap_plan(freqs)
    iq = _as_f32(iq, "I/Q", 4)
    _, _, h, w = _check_iq(iq, freqs)
    (u,) = run_numpy(rt, lambda i, o: launch_input_usable(rt, i, o, plan, DepthGeometry(h, w)),
                     [iq], [(h, w)])
    return u > 0.5


def unwrap_iq(rt, iq, freqs, max_range=tof.DEFAULT_MAX_RANGE, min_confidence=0.0, usable=None):
    """iq (F, 2, H, W) -> (depth, confidence, valid) as `tof.unwrap` of its eq. (4);
    usable: bool (H, W) of the pixels to decode (default all)."""
    plan = tof.unwrap_plan(freqs, max_range)
    iq = _as_f32(iq, "I/Q", 4)
    _, _, h, w = _check_iq(iq, freqs)
    g = DepthGeometry(h, w)
    d, c, v = run_numpy(
        rt, lambda i, u, *o: launch_phase_unwrap_iq(rt, i, u, *o, plan, g, min_confidence),
        [_with_slack(iq), _usable_plane(usable, h, w)], [(h, g.ow)] * 3)
    return g.crop_output(d), g.crop_output(c), g.crop_output(v) > 0.5


def unwrap_hypotheses(rt, iq, freqs, max_range=tof.DEFAULT_MAX_RANGE, usable=None):
    """numpy form of `depth.hypotheses`."""
    plan = tof.unwrap_plan(freqs, max_range)
    iq = _as_f32(iq, "I/Q", 4)
    _, _, h, w = _check_iq(iq, freqs)
    g = DepthGeometry(h, w)
    outs = run_numpy(rt, lambda i, u, *o: launch_unwrap_hypotheses(rt, i, u, *o, plan, g),
                     [_with_slack(iq), _usable_plane(usable, h, w)],
                     [(2, g.ph, g.pw), (2, g.ph, g.pw), (g.ph, g.pw)])
    return tuple(g.crop_padded(a) for a in outs)


def unwrap_kde(rt, hyp_depth, hyp_residual, amplitude):
    """numpy form of `depth.kde_vote`."""
    amplitude = _as_f32(amplitude, "amplitude", 2)
    g = DepthGeometry(*amplitude.shape)
    outs = run_numpy(rt, lambda *b: launch_unwrap_kde(rt, *b, g),
                      [g.padded(_as_f32(hyp_depth, "hypothesis depth", 3)),
                       g.padded(_as_f32(hyp_residual, "hypothesis residual", 3)),
                       g.padded(amplitude)], [(g.ph, g.pw)] * 3)
    return tuple(g.crop_padded(a) for a in outs)


def depth_confidence(rt, kde_depth, margin, residual, amplitude, calibration, min_confidence):
    """numpy form of `depth.confidence`, the threshold and `depth.refine`: -> (depth,
    confidence, valid)."""
    amplitude = _as_f32(amplitude, "amplitude", 2)
    g = DepthGeometry(*amplitude.shape)
    d, c, v = run_numpy(
        rt, lambda *b: launch_depth_confidence(rt, *b, min_confidence, g),
        [g.padded(_as_f32(kde_depth, "depth", 2)), g.padded(_as_f32(margin, "margin", 2)),
         g.padded(_as_f32(residual, "residual", 2)), g.padded(amplitude),
         calibration_array(calibration)], [(g.h, g.ow)] * 3)
    return g.crop_output(d), g.crop_output(c), g.crop_output(v) > 0.5


def temporal_confidence(rt, kde_depth, margin, residual, amplitude, calibration, min_confidence,
                        previous=None, motion=None, cell: float = 64.0):
    """numpy form of depth_confidence's temporal form followed by temporal_confidence:
    previous (H, W) state or None (a first frame), motion the region motion (2, rh, rw) ->
    (depth, confidence, valid, state)."""
    amplitude = _as_f32(amplitude, "amplitude", 2)
    g = DepthGeometry(*amplitude.shape)
    first = previous is None
    prev = np.zeros((g.h, g.ow), np.float32)
    if not first:
        prev[:, :g.w] = _as_f32(previous, "previous state", 2)
    regions = np.zeros((2, 1, 1), np.float32) if motion is None else _as_f32(motion, "motion", 3)

    def build(kd, m, r, a, cal, pv, mo, d, logit, v, c, st):
        return [launch_depth_confidence(rt, kd, m, r, a, cal, d, logit, v, min_confidence, g,
                                        temporal=True),
                launch_temporal_confidence(rt, logit, pv, mo, st, d, c, v, regions.shape[1:],
                                           cell, calibration.temporal, min_confidence,
                                           not first, g)]
    d, _, v, c, st = run_numpy(
        rt, build,
        [g.padded(_as_f32(kde_depth, "depth", 2)), g.padded(_as_f32(margin, "margin", 2)),
         g.padded(_as_f32(residual, "residual", 2)), g.padded(amplitude),
         calibration_array(calibration), prev, regions], [(g.h, g.ow)] * 5)
    return g.crop_output(d), g.crop_output(c), g.crop_output(v) > 0.5, g.crop_output(st)
