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

from giga_tof_cl import tof, tof_ops
from giga_tof_cl.errors import InputError
from giga_tof_cl.modelfile import DEFAULT_MODEL, MAX_NETWORK_IQ, load_model, resolve_model
from giga_tof_cl.network import GIGA_ARCHITECTURES, Network
from giga_tof_cl.runtime import Runtime, get_runtime


def check_network_iq(iq) -> np.ndarray:
    """(2, H, W) or (F, 2, H, W) finite float -> float32 (F, 2, H, W); InputError otherwise."""
    a = np.asarray(iq)
    if a.dtype.kind != "f":
        raise InputError(f"network-space I/Q must be a float array, got dtype {a.dtype}")
    if a.ndim not in (3, 4) or a.shape[-3] != 2:
        raise InputError(f"network-space I/Q has shape {a.shape}; expected (2, H, W) "
                         f"or (F, 2, H, W)")
    if a.shape[-1] < 1 or a.shape[-2] < 1 or (a.ndim == 4 and a.shape[0] < 1):
        raise InputError(f"network-space I/Q has an empty dimension: shape {a.shape}")
    a = np.ascontiguousarray(a, dtype=np.float32)
    if not np.all(np.isfinite(a)):
        bad = int(np.count_nonzero(~np.isfinite(a)))
        raise InputError(f"network-space I/Q has {bad} non-finite values (NaN/Inf); "
                         f"replace them or use Engine.denoise, which masks them")
    peak = float(np.max(np.abs(a)))
    if peak > MAX_NETWORK_IQ:      # modelfile.MAX_NETWORK_IQ: where float32 overflows
        raise InputError(f"network-space I/Q reaches {peak:.3g}, beyond the engine's range "
                         f"of +-{MAX_NETWORK_IQ:g} (the network would overflow float32)")
    return a if a.ndim == 4 else a[None]


def check_stream_shape(stream_shape, x: np.ndarray) -> None:
    """InputError when frame x (F, 2, H, W) does not continue a stream of `stream_shape`
    (F, H, W) (None: no stream running)."""
    f, _, h, w = x.shape
    if stream_shape not in (None, (f, h, w)):
        raise InputError(f"frame of shape {(f, 2, h, w)} in the middle of a stream of "
                         f"{stream_shape[0]} x (2, {stream_shape[1]}, {stream_shape[2]}) "
                         f"frames: call reset() to start a new stream")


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


def frame_result(den, amplitudes, depth, confidence, valid, bad) -> dict:
    """The denoise() dict from the denoised sensor I/Q (F, 2, H, W), per-frequency
    amplitudes (F, H, W) and the unwrapping outputs; masked (`bad`) pixels come out
    invalid with depth, confidence, amplitude and I/Q 0."""
    den[:, :, bad] = 0.0
    valid = valid & ~bad
    amplitude = amplitudes.mean(axis=0).astype(np.float32)
    amplitude[bad] = 0.0
    return {"depth": np.where(valid, depth, np.float32(0)).astype(np.float32),
            "amplitude": amplitude,
            "valid": valid,
            "confidence": np.where(valid, confidence, np.float32(0)).astype(np.float32),
            "iq": den}


def denoise_frame(denoise_iq, frame, input_space: dict) -> dict:
    """Sensor-space Frame -> dict(depth, amplitude, valid, confidence, iq) through a
    network-space `denoise_iq` ((F, 2, H, W) -> same), on the host (numpy; the torch
    backend's path; Engine.denoise runs the same steps on the device): radial depth (m)
    by phase unwrapping of the denoised I/Q, the mean amplitude over frequencies,
    validity, the unwrapping confidence, and the denoised sensor-space I/Q (F, 2, H, W).
    Unusable input pixels (`unusable_pixels`) are zeroed before the network and come out
    invalid with depth 0 and confidence 0 (their denoised I/Q is 0 too)."""
    iq, freqs, bad = sensor_input(frame)
    scale, companding = input_space["scale"], input_space["companding"]
    den = tof.from_network(denoise_iq(tof.to_network(iq, scale, companding)), scale, companding)
    den[:, :, bad] = 0.0
    phases, amplitudes = [], []
    for k, f in enumerate(freqs):
        phase, _, amplitude = tof.iq_to_phase_depth_amplitude(den[k, 0], den[k, 1], f)
        phases.append(phase)
        amplitudes.append(amplitude)
    phases, amplitudes = np.stack(phases), np.stack(amplitudes)
    depth, confidence, valid = tof.unwrap(phases, amplitudes, freqs)
    return frame_result(den, amplitudes, depth, confidence, valid, bad)


class SensorBuffers:
    """Device buffers of Engine.denoise for one (frequencies, H, W): the I/Q (converted in
    place: sensor -> network space -> denoised -> sensor space), per-frequency phase,
    depth and amplitude, and the unwrapping outputs."""

    def __init__(self, rt, freqs, h, w):
        f = len(freqs)
        self.key, self.rt = (freqs, h, w), rt
        self.plan = tof.unwrap_plan(freqs)
        self.iq = rt.alloc(f * 2 * h * w * 4)
        self.phase, self.fdepth, self.amplitude = (rt.alloc(f * h * w * 4) for _ in range(3))
        self.depth, self.confidence, self.valid = (rt.alloc(h * w * 4) for _ in range(3))

    def release(self):
        for buf in (self.iq, self.phase, self.fdepth, self.amplitude, self.depth,
                    self.confidence, self.valid):
            self.rt.free(buf)


class Engine:
    """OpenCL inference for one model (glrun, giga-tof or giga-tof-paper)."""

    def __init__(self, model=None, device=None):
        model = DEFAULT_MODEL if model is None else model
        self.model_name = str(model)
        self.model_path = resolve_model(model)
        self.tensors, self.metadata = load_model(self.model_path)
        self.architecture = self.metadata["architecture"]
        self.input_space = dict(self.metadata["input"])
        self.rt = device if isinstance(device, Runtime) else get_runtime(device)
        self._net: Network | None = None
        self._sensor: SensorBuffers | None = None
        self._stream_frames = 0          # GIGA frames since reset (per stream, all streams)
        self._stream_shape = None        # (F, H, W) of the running stream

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
        x = check_network_iq(iq)
        f, _, h, w = x.shape
        if self.streaming:
            check_stream_shape(self._stream_shape, x)
        net = self._network(h, w)
        out = np.empty_like(x)
        for k in range(f):
            out[k] = net.run(x[k], stream=k)
        if self.streaming:
            self._stream_shape = (f, h, w)
            self._stream_frames += 1
        return out[0] if single else out

    def denoise_pair(self, iq, iq_ref=None) -> np.ndarray:
        """Recompute one GIGA step explicitly: frame iq against reference iq_ref (None: its
        own) with no stream state used or changed. Same shapes as denoise_iq."""
        single = np.ndim(iq) == 3
        x = check_network_iq(iq)
        ref = None if iq_ref is None else check_network_iq(iq_ref)
        if ref is not None and ref.shape != x.shape:
            raise InputError(f"reference shape {ref.shape} differs from the frame's {x.shape}")
        net = self._network(*x.shape[2:])
        out = np.empty_like(x)
        for k in range(x.shape[0]):
            out[k] = net.run_pair(x[k], None if ref is None else ref[k])
        return out[0] if single else out

    def reset(self) -> None:
        """Start new streams: the next frame is its own reference; any size is accepted."""
        if self._net is not None:
            self._net.reset()
        self._stream_shape = None
        self._stream_frames = 0

    # -- sensor space ------------------------------------------------------------------
    def denoise(self, frame) -> dict:
        """Sensor-space Frame -> dict(depth, amplitude, valid, confidence, iq); the steps of
        `denoise_frame`, as one chain on the device (giga_tof_cl.tof_ops: to_network, the
        network per frequency, from_network, amplitude, unwrapping), one upload and one
        download. Each frequency continues its own stream."""
        iq, freqs, bad = sensor_input(frame)
        f, _, h, w = iq.shape
        if self.streaming:
            check_stream_shape(self._stream_shape, iq)
        net = self._network(h, w)
        if self._sensor is None or self._sensor.key != (freqs, h, w):
            if self._sensor is not None:
                self._sensor.release()
                self._sensor = None
            # the host copies of one frame here and in frame_result: ~10 floats a pixel
            # per frequency and 12 more
            self.rt.check_memory(f"a {w}x{h} frame", host_bytes=4 * h * w * (10 * f + 12))
            self._sensor = SensorBuffers(self.rt, freqs, h, w)
        b, rt, q = self._sensor, self.rt, self.rt.queue
        scale, companding = self.input_space["scale"], self.input_space["companding"]
        rt.cl.enqueue_copy(q, b.iq, iq)
        tof_ops.enqueue_to_network(rt, b.iq, b.iq, scale, companding, f, h, w)
        for k in range(f):
            offset = k * 2 * h * w * 4
            net.enqueue_device(b.iq, offset, b.iq, offset, stream=k)
        tof_ops.enqueue_from_network(rt, b.iq, b.iq, scale, companding, f, h, w)
        tof_ops.enqueue_iq_to_phase_depth_amplitude(rt, b.iq, b.phase, b.fdepth, b.amplitude,
                                                    freqs, h, w)
        tof_ops.enqueue_unwrap_iq(rt, b.iq, b.depth, b.confidence, b.valid, b.plan, h, w)
        den = rt.download(b.iq, (f, 2, h, w))
        amplitudes = rt.download(b.amplitude, (f, h, w))
        depth = rt.download(b.depth, (h, w))
        confidence = rt.download(b.confidence, (h, w))
        valid = rt.download(b.valid, (h, w)) > 0.5
        if self.streaming:
            self._stream_shape = (f, h, w)
            self._stream_frames += 1
        return frame_result(den, amplitudes, depth, confidence, valid, bad)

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
