"""The streaming inference engine: `Engine(model, device=None)`.

    engine = Engine("giga-tof-dvtof")          # a shipped name or a model file path
    out = engine.denoise_iq(iq)                 # network space, (2, H, W) or (F, 2, H, W)
    result = engine.denoise(frame)              # sensor-space giga_tof_cl.io.Frame
    engine.reset(); engine.close()

Streams (MODEL.md §6). For the GIGA forms each frequency index is its own stream: the
first call after construction or `reset()` uses the frame as its own reference, later
calls the previous call's *input* frame of that frequency. The reference's contribution
(k = Lk e3 and the reference graph W_c) is handed over from the previous call, never
recomputed; the result is identical to recomputing it (tests/test_engine.py).
A frame of another size (or another number of frequencies) in the middle of a GIGA
stream is an InputError: call `reset()` first, then any size is accepted. glrun has no
stream state and takes any size at any time (buffers are rebuilt on a size change).

Bad input: `denoise_iq` raises InputError for a wrong rank, shape or dtype and for
non-finite values. `denoise` (sensor space) instead replaces unusable input pixels
(non-finite, |I| or |Q| above 2^24 counts, or I = Q = 0 at every frequency) by 0 before
the network and marks them invalid (depth 0, confidence 0) in the output; NaN never
spreads.
"""
from __future__ import annotations

import numpy as np

from giga_tof_cl import depth, ops, tof, tof_ops
from giga_tof_cl.errors import InputError
from giga_tof_cl.giga_ops import REGION_CELL
from giga_tof_cl.io import Frame
from giga_tof_cl.modelfile import DEFAULT_MODEL, MAX_NETWORK_IQ, load_model, resolve_model
from giga_tof_cl.network import GIGA_ARCHITECTURES, Network
from giga_tof_cl.runtime import Runtime, get_runtime
from giga_tof_cl.sensors import format_mhz


def check_network_iq(iq) -> np.ndarray:
    """(2, H, W) or (F, 2, H, W) finite float -> float32 (F, 2, H, W); InputError otherwise."""
    return check_network_values(check_network_shape(iq))


def check_network_shape(iq) -> np.ndarray:
    """check_network_iq's rank, shape and dtype part -> C-contiguous float32 (F, 2, H, W)."""
    if (type(iq) is np.ndarray and iq.dtype == np.float32 and iq.ndim in (3, 4)
            and iq.shape[-3] == 2 and iq.flags.c_contiguous and 0 not in iq.shape):
        return iq if iq.ndim == 4 else iq[None]     # a frame as it comes: one test a frame
    a = np.asarray(iq)
    if a.dtype.kind != "f":
        raise InputError(f"network-space I/Q must be a float array, got dtype {a.dtype}")
    if a.ndim not in (3, 4) or a.shape[-3] != 2:
        raise InputError(f"network-space I/Q has shape {a.shape}; expected (2, H, W) "
                         f"or (F, 2, H, W)")
    if a.shape[-1] < 1 or a.shape[-2] < 1 or (a.ndim == 4 and a.shape[0] < 1):
        raise InputError(f"network-space I/Q has an empty dimension: shape {a.shape}")
    a = np.ascontiguousarray(a, dtype=np.float32)
    return a if a.ndim == 4 else a[None]


def check_network_values(a: np.ndarray) -> np.ndarray:
    """check_network_iq's value part: float32 `a` itself, else InputError for non-finite
    values or values beyond MAX_NETWORK_IQ (where the network would overflow float32). Per
    frame it costs two passes without temporaries (a NaN fails both comparisons)."""
    low, high = float(a.min()), float(a.max())
    if -MAX_NETWORK_IQ <= low and high <= MAX_NETWORK_IQ:
        return a
    if not np.all(np.isfinite(a)):
        bad = int(np.count_nonzero(~np.isfinite(a)))
        raise InputError(f"network-space I/Q has {bad} non-finite values (NaN/Inf); "
                         f"replace them or use Engine.denoise, which masks them")
    raise InputError(f"network-space I/Q reaches {max(-low, high):.3g}, beyond the engine's "
                     f"range of +-{MAX_NETWORK_IQ:g} (the network would overflow float32)")


def check_stream_shape(stream_shape, x: np.ndarray) -> None:
    """InputError when frame x (F, 2, H, W) does not continue a stream of `stream_shape`
    (F, H, W) (None: no stream running)."""
    f, _, h, w = x.shape
    if stream_shape not in (None, (f, h, w)):
        raise InputError(f"frame of shape {(f, 2, h, w)} in the middle of a stream of "
                         f"{stream_shape[0]} x (2, {stream_shape[1]}, {stream_shape[2]}) "
                         f"frames: call reset() to start a new stream")


def check_stream_frequencies(stream_freqs, freqs) -> None:
    """InputError when a frame of modulation frequencies `freqs` does not continue a sensor
    stream of `stream_freqs` (None: none running): each frequency index is its own stream,
    so another sensor mode's frame would go on against this one's references."""
    if stream_freqs not in (None, tuple(freqs)):
        raise InputError(f"frame of modulation frequencies {format_mhz(freqs)} MHz in the "
                         f"middle of a stream of {format_mhz(stream_freqs)} MHz frames: call "
                         f"reset() to start a new stream")


# No ToF sensor's I/Q counts come near this (ADCs have 11-16 bits; a few phase steps are
# summed); a larger |I| or |Q| is a corrupt value, and would overflow float32 on the way
# through the network and back (sqrt companding squares it).
MAX_SENSOR_IQ = float(2 ** 24)


def unusable_pixels(iq) -> np.ndarray:
    """(H, W) bool of sensor I/Q (F, 2, H, W): any non-finite value, any |I| or |Q| above
    MAX_SENSOR_IQ, or no signal at all (I = Q = 0 at every frequency: a dead or saturated
    pixel, whose equal clipped correlation samples cancel)."""
    with np.errstate(invalid="ignore"):
        out_of_range = ~np.all(np.abs(iq) <= MAX_SENSOR_IQ, axis=(0, 1))   # NaN fails <=
    return out_of_range | np.all(iq == 0, axis=(0, 1))


def sensor_input(frame):
    """A Frame's sensor I/Q checked and masked: (iq float32 (F, 2, H, W) with unusable
    pixels (`unusable_pixels`) replaced by 0, frequencies tuple, bad (H, W) bool: the
    masked pixels)."""
    iq = np.asarray(frame.iq, dtype=np.float32)
    freqs = tuple(frame.frequencies_hz)
    if iq.ndim != 4 or iq.shape[1] != 2 or iq.shape[0] != len(freqs):
        raise InputError(f"frame I/Q has shape {iq.shape}; expected ({len(freqs)}, 2, H, W)")
    bad = unusable_pixels(iq)
    if bad.any():
        iq = np.where(bad[None, None], np.float32(0), iq)
    return np.ascontiguousarray(iq), freqs, bad


def frame_result(den, depth, confidence, valid, amplitude, bad) -> dict:
    """The denoise() dict from the denoised sensor I/Q (F, 2, H, W) and the depth stage's
    outputs (H, W); masked (`bad`) pixels come out invalid with depth, confidence,
    amplitude and I/Q 0."""
    den[:, :, bad] = 0.0
    valid = valid & ~bad
    amplitude = np.where(bad, np.float32(0), amplitude).astype(np.float32)
    return {"depth": np.where(valid, depth, np.float32(0)).astype(np.float32),
            "amplitude": amplitude,
            "valid": valid,
            "confidence": np.where(bad, np.float32(0), confidence).astype(np.float32),
            "iq": den}


DEFAULT_DEPTH_SETTINGS = depth.DepthSettings()


def denoise_frame(denoise_iq, frame, input_space: dict,
                  settings: depth.DepthSettings = DEFAULT_DEPTH_SETTINGS,
                  calibration: depth.Calibration = depth.DEFAULT_CALIBRATION,
                  temporal: depth.TemporalState | None = None) -> dict:
    """Sensor-space Frame -> dict(depth, amplitude, valid, confidence, iq) through a
    network-space `denoise_iq` ((F, 2, H, W) -> same), on the host (numpy; the torch
    backend's path; Engine.denoise runs the same steps on the device): radial depth (m)
    of the denoised I/Q by `depth.trusted_depth` (unwrapping, confidence, validity), the
    mean amplitude over frequencies, and the denoised sensor-space I/Q (F, 2, H, W).
    Unusable input pixels (`unusable_pixels`) are zeroed before the network and come out
    invalid with depth 0 and confidence 0 (their denoised I/Q is 0 too). `temporal`: the
    stream's temporal-confidence state (its motion set by `denoise_iq`), or None."""
    iq, freqs, bad = sensor_input(frame)
    scale, companding = input_space["scale"], input_space["companding"]
    den = tof.from_network(denoise_iq(tof.to_network(iq, scale, companding)), scale, companding)
    den[:, :, bad] = 0.0
    d, conf, valid, amplitude = depth.trusted_depth(den, freqs, settings, calibration, temporal)
    return frame_result(den, d, conf, valid, amplitude, bad)


def model_calibration(metadata: dict) -> depth.Calibration:
    """The model file's confidence calibration, else the default one."""
    meta = metadata.get("confidence")
    return depth.DEFAULT_CALIBRATION if meta is None else depth.Calibration.from_metadata(meta)


class SensorChain:
    """Engine.denoise's device work for one (frequencies, H, W, depth settings): the I/Q buffer
    (converted in place: sensor -> network space -> denoised -> sensor space), the depth
    stage's buffers (tof_ops.DepthGeometry), and the launches before and after the
    network, built once."""

    def __init__(self, rt, freqs, h, w, input_space: dict, settings: depth.DepthSettings,
                 calibration: depth.Calibration, motion=None):
        """motion: (buffer, regions) of the network's region motion [2][rh][rw], read by the
        temporal confidence (a calibration with `temporal`, KDE unwrapping); None: none."""
        f = len(freqs)
        self.key, self.rt = (freqs, h, w, settings), rt
        self.bound = ops.BoundChains(rt)
        self.geometry = g = tof_ops.DepthGeometry(h, w)
        plan = tof.unwrap_plan(freqs, settings.max_range)
        scale, companding = input_space["scale"], input_space["companding"]
        self._buffers = []
        self.iq = self._alloc(f * 2 * h * w + g.vw)       # + the depth stage's read slack
        usable = self._alloc(h * w + g.vw)
        self.depth, self.confidence, self.valid = (self._alloc(g.output_floats)
                                                   for _ in range(3))
        # padded planes: their zero border is written once, here
        self.amplitude = self._alloc(g.padded_floats, zero=True)
        hyp_depth, hyp_residual = (self._alloc(2 * g.padded_floats, zero=True)
                                   for _ in range(2))
        self.before = [tof_ops.launch_input_usable(rt, self.iq, usable, plan, g),
                       tof_ops.launch_to_network(rt, self.iq, self.iq, scale, companding, f, h, w)]
        after = [tof_ops.launch_from_network(rt, self.iq, self.iq, scale, companding, f, h, w),
                 tof_ops.launch_unwrap_hypotheses(rt, self.iq, usable, hyp_depth, hyp_residual,
                                                  self.amplitude, plan, g)]
        threshold = settings.threshold(calibration)
        first = nexts = None   # where they differ: a stream's first frame, then odd / even
        if settings.unwrap == "pixel":
            after.append(tof_ops.launch_phase_unwrap_iq(rt, self.iq, usable, self.depth,
                                                        self.confidence, self.valid, plan, g,
                                                        threshold))
        else:
            kde_depth, margin, residual = (self._alloc(g.padded_floats, zero=True)
                                           for _ in range(3))
            calib = rt.upload(tof_ops.calibration_array(calibration))
            self._buffers.append(calib)
            temporal = motion is not None and calibration.temporal is not None
            # temporal: the logit plane takes the confidence's place until temporal_confidence
            logit = self._alloc(g.output_floats) if temporal else self.confidence
            after += [tof_ops.launch_unwrap_kde(rt, hyp_depth, hyp_residual, self.amplitude,
                                                kde_depth, margin, residual, g),
                      tof_ops.launch_depth_confidence(rt, kde_depth, margin, residual,
                                                      self.amplitude, calib, self.depth, logit,
                                                      self.valid, threshold, g, temporal)]
            if temporal:
                # two state planes, read and written in turn (the warp reads anywhere, so a
                # frame's state cannot overwrite the previous one in place)
                states = [self._alloc(g.output_floats) for _ in range(2)]

                def step(read, write, has_previous):
                    return tof_ops.launch_temporal_confidence(
                        rt, logit, states[read], motion[0], states[write], self.depth,
                        self.confidence, self.valid, motion[1], REGION_CELL,
                        calibration.temporal, threshold, has_previous, g)
                first = after + [step(1, 0, False)]
                nexts = (after + [step(0, 1, True)], after + [step(1, 0, True)])
        self.first = first or after
        self.nexts = nexts or (after, after)

    def after(self, frames: int) -> list:
        """The launches after the network for a stream's frame number `frames` (0: its first)."""
        return self.first if frames == 0 else self.nexts[(frames - 1) % 2]

    def _alloc(self, floats: int, zero: bool = False):
        buf = self.rt.alloc(floats * 4, zero=zero)
        self._buffers.append(buf)
        return buf

    def download(self, f: int):
        """Non-blocking copies of the results, one wait -> (den (F, 2, H, W), depth,
        confidence, valid, amplitude (H, W))."""
        g, cl, q = self.geometry, self.rt.cl, self.rt.queue
        den = np.empty((f, 2, g.h, g.w), np.float32)
        planes = [np.empty((g.h, g.ow), np.float32) for _ in range(3)]
        amplitude = np.empty((g.ph, g.pw), np.float32)
        events = [cl.enqueue_copy(q, host, buf, is_blocking=False) for host, buf in
                  zip([den, *planes, amplitude],
                      (self.iq, self.depth, self.confidence, self.valid, self.amplitude))]
        cl.wait_for_events(events)
        d, conf, valid = (g.crop_output(a) for a in planes)
        return den, d, conf, valid > 0.5, g.crop_padded(amplitude)

    def release(self):
        for buf in self._buffers:
            self.rt.free(buf)
        self._buffers = []


class Engine:
    """OpenCL inference for one model (any architecture of layers.ARCHITECTURES)."""

    def __init__(self, model=None, device=None, unwrap: str = depth.DEFAULT_UNWRAP,
                 min_confidence: float | None = None, max_range: float = tof.DEFAULT_MAX_RANGE):
        """model: shipped name or file; device: see giga_tof_cl.runtime; unwrap: "kde"
        (default) or "pixel" (per-pixel, the earlier method); min_confidence: the validity
        threshold (None: the model's calibrated default; docs/DEPTH.md); max_range: the
        decode range in metres (a sensor's unambiguous range at most)."""
        self.depth_settings = depth.DepthSettings(unwrap, min_confidence, max_range)
        model = DEFAULT_MODEL if model is None else model
        self.model_name = str(model)
        self.model_path = resolve_model(model)
        self.tensors, self.metadata = load_model(self.model_path)
        self.architecture = self.metadata["architecture"]
        self.input_space = dict(self.metadata["input"])
        self.calibration = model_calibration(self.metadata)
        self.rt = device if isinstance(device, Runtime) else get_runtime(device)
        self._net: Network | None = None
        self._sensor: SensorChain | None = None
        self._stream_shape = None        # (F, H, W) of the running stream
        self._stream_freqs = None        # its modulation frequencies, once denoise() ran
        self._depth_frames = 0           # frames the sensor chain's temporal state has seen

    @property
    def streaming(self) -> bool:
        return self.architecture in GIGA_ARCHITECTURES

    # -- network space -----------------------------------------------------------------
    def _network(self, h: int, w: int) -> Network:
        net = self._net
        if net is not None and (net.h, net.w) == (h, w):
            return net
        if net is not None:
            net.release()
            self._net = None
        self._net = Network(self.rt, self.architecture, self.tensors, self.metadata, h, w)
        return self._net

    def denoise_iq(self, iq) -> np.ndarray:
        """Network-space (2, H, W) or (F, 2, H, W) float32 -> the same shape."""
        single = np.ndim(iq) == 3
        x = check_network_shape(iq)
        f, _, h, w = x.shape
        if self.streaming:
            check_stream_shape(self._stream_shape, x)
        net = self._network(h, w)
        # The values are checked on the device, by the input's padding, where a refused
        # call can be undone: its frame ran, but all it wrote for the next is a spare
        # reference set, so the stream is put back as it was (Network.checks_values; else
        # the host checks first).
        on_device = net.checks_values(f)
        if not on_device:
            check_network_values(x)
        state = net.stream_state(f) if on_device else None    # only a 1-frame call is undone
        out = np.empty_like(x)
        if net.denoise_frames(x, out):
            net.restore_stream_state(state)
            check_network_values(x)     # raises, naming what is wrong
            raise InputError("network-space I/Q has values the engine cannot take")
        if self.streaming:
            self._stream_shape = (f, h, w)
        self._depth_frames = 0         # denoise's temporal confidence did not see this frame
        return out[0] if single else out

    def denoise_pair(self, iq, iq_ref=None, ref_out=None) -> np.ndarray:
        """Recompute one GIGA step explicitly: frame iq against reference iq_ref (None: its
        own) and, giga-tof-st only, the previous frame's output ref_out as denoise_iq
        returned it (None: no temporal term, as after a reset), with no stream state used
        or changed. Same shapes as denoise_iq."""
        single = np.ndim(iq) == 3
        x = check_network_iq(iq)
        given = {name: None if a is None else check_network_iq(a)
                 for name, a in (("reference", iq_ref), ("previous output", ref_out))}
        for name, a in given.items():
            if a is not None and a.shape != x.shape:
                raise InputError(f"{name} shape {a.shape} differs from the frame's {x.shape}")
        ref, prev = given["reference"], given["previous output"]
        net = self._network(*x.shape[2:])
        out = np.empty_like(x)
        for k in range(x.shape[0]):
            out[k] = net.run_pair(x[k], None if ref is None else ref[k],
                                  None if prev is None else prev[k])
        return out[0] if single else out

    def reset(self) -> None:
        """Start new streams: the next frame is its own reference; any size is accepted."""
        if self._net is not None:
            self._net.reset()
        self._stream_shape = self._stream_freqs = None
        self._depth_frames = 0

    # -- sensor space ------------------------------------------------------------------
    def denoise(self, frame) -> dict:
        """Sensor-space Frame -> dict(depth, amplitude, valid, confidence, iq); the steps of
        `denoise_frame`, as one chain on the device (giga_tof_cl.tof_ops: to_network, the
        network per frequency, from_network, the depth stage), one upload, non-blocking
        downloads and one wait. Each frequency continues its own stream."""
        if not isinstance(frame, Frame):
            raise InputError(f"Engine.denoise takes a giga_tof_cl.io.Frame (sensor-space I/Q "
                             f"with its frequencies), got {type(frame).__name__}; for "
                             f"network-space arrays use Engine.denoise_iq")
        iq, freqs, bad = sensor_input(frame)
        f, _, h, w = iq.shape
        if self.streaming:
            check_stream_shape(self._stream_shape, iq)
            check_stream_frequencies(self._stream_freqs, freqs)
        net = self._network(h, w)
        # the settings are part of the key: changing engine.depth_settings rebuilds
        if self._sensor is None or self._sensor.key != (freqs, h, w, self.depth_settings):
            if self._sensor is not None:
                self._sensor.release()
                self._sensor = None
            # the host copies of one frame here and in frame_result: ~10 floats a pixel
            # per frequency and 12 more
            self.rt.check_memory(f"a {w}x{h} frame", host_bytes=4 * h * w * (10 * f + 12))
            self._sensor = SensorChain(self.rt, freqs, h, w, self.input_space,
                                       self.depth_settings, self.calibration,
                                       (net.region_motion, net.regions) if net.temporal
                                       else None)
            self._depth_frames = 0
        chain, rt, q = self._sensor, self.rt, self.rt.queue
        # held until the download: a dropped pyopencl copy event would wait for its copy
        upload = rt.cl.enqueue_copy(q, chain.iq, iq, is_blocking=False)
        chain.bound.enqueue(chain.before)
        for k in range(f):
            offset = k * 2 * h * w * 4
            net.enqueue_device(chain.iq, offset, chain.iq, offset, stream=k)
        # the temporal confidence continues the stream's previous frame, if it had one here
        chain.bound.enqueue(chain.after(self._depth_frames))
        den, d, conf, valid, amplitude = chain.download(f)
        del upload
        self._depth_frames += 1
        if self.streaming:
            self._stream_shape, self._stream_freqs = (f, h, w), tuple(freqs)
        return frame_result(den, d, conf, valid, amplitude, bad)

    # -- lifetime ----------------------------------------------------------------------
    def close(self) -> None:
        """Release every device buffer of this engine (programs stay cached)."""
        if self._net is not None:
            self._net.release()
            self._net = None
        if self._sensor is not None:
            self._sensor.release()
            self._sensor = None
        self.reset()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
