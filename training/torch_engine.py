"""The torch reference behind the Engine's interface (`giga-tof denoise --backend torch`,
`giga-tof validate`): same streams, same sensor-space pipeline, same checks.

For the GIGA forms each frequency index is a stream whose reference is the previous
call's input frame (the first after construction or reset() is its own), as
giga_tof_cl.Engine does (MODEL.md §6); here the reference is simply recomputed.
giga-tof-st also keeps each stream's previous output, which its next frame reads
(MODEL.md §8); the first frame after a reset has none.
"""
from __future__ import annotations

import numpy as np
import torch
from giga_tof_train import load_model
from giga_tof_train.models import pad_input, region_motion, upsample_regions

from giga_tof_cl import depth
from giga_tof_cl.engine import (
    check_network_iq,
    check_stream_frequencies,
    check_stream_shape,
    denoise_frame,
    model_calibration,
)
from giga_tof_cl.layers import TEMPORAL_ARCHITECTURES
from giga_tof_cl.modelfile import DEFAULT_MODEL, resolve_model


class TorchEngine:
    def __init__(self, model=None, module: torch.nn.Module | None = None, metadata=None,
                 unwrap: str = depth.DEFAULT_UNWRAP, min_confidence: float | None = None,
                 max_range: float = depth.tof.DEFAULT_MAX_RANGE):
        """A model file / shipped name, or an already built `module` with its metadata;
        unwrap, min_confidence and max_range as giga_tof_cl.Engine's."""
        self.depth_settings = depth.DepthSettings(unwrap, min_confidence, max_range)
        if module is None:
            model = DEFAULT_MODEL if model is None else model
            self.model_name = str(model)
            module = load_model(resolve_model(model))
            metadata = module.metadata
        else:
            self.model_name = getattr(module, "architecture", "module")
        self.module = module.eval()
        self.metadata = metadata
        self.architecture = module.architecture
        self.input_space = dict(metadata["input"])
        self.calibration = model_calibration(metadata)
        self._prev: dict[int, np.ndarray] = {}
        self._prev_out: dict[int, np.ndarray] = {}     # giga-tof-st: per frequency
        self._stream_shape = self._stream_freqs = None
        # giga-tof-st with a temporal calibration: denoise's confidence state, whose motion
        # is the last frequency's region motion, as the engine's
        self._temporal = (depth.TemporalState() if self.architecture in TEMPORAL_ARCHITECTURES
                          and self.calibration.temporal is not None else None)
        self._depth_primed = False
        self._depth_key = None

    @property
    def streaming(self) -> bool:
        return self.architecture != "glrun"

    def denoise_iq(self, iq) -> np.ndarray:
        out = self._denoise_iq(iq)
        self._depth_primed = False     # denoise's temporal confidence did not see this frame
        return out

    def _denoise_iq(self, iq) -> np.ndarray:
        single = np.ndim(iq) == 3
        x = check_network_iq(iq)
        if self.streaming:
            check_stream_shape(self._stream_shape, x)
        out = np.empty_like(x)
        with torch.no_grad():
            for k in range(x.shape[0]):
                t = torch.from_numpy(x[k])[None]
                if self.streaming:
                    prev = self._prev.get(k)
                    ref = None if prev is None else torch.from_numpy(prev)[None]
                    if self.architecture in TEMPORAL_ARCHITECTURES:
                        prev_out = self._prev_out.get(k)
                        ref_out = None if prev_out is None else torch.from_numpy(prev_out)[None]
                        out[k] = self.module(t, ref, ref_out)[0].numpy()
                        self._prev_out[k] = out[k].copy()
                        if self._temporal is not None and ref is not None:
                            motion = region_motion(pad_input(t)[0], pad_input(ref)[0])
                            self._temporal.motion = upsample_regions(motion, t.shape[-2:])[0].numpy()
                    else:
                        out[k] = self.module(t, ref)[0].numpy()
                    self._prev[k] = x[k].copy()
                else:
                    out[k] = self.module(t)[0].numpy()
        if self.streaming:
            self._stream_shape = (x.shape[0],) + x.shape[2:]
        return out[0] if single else out

    def denoise(self, frame) -> dict:
        if self.streaming:
            check_stream_frequencies(self._stream_freqs, frame.frequencies_hz)
        temporal = self._temporal
        # the engine's depth stage is built per (frequencies, size, settings) and starts its
        # temporal confidence over when rebuilt: so does this one
        key = (tuple(frame.frequencies_hz), frame.iq.shape, self.depth_settings)
        if temporal is not None and (not self._depth_primed or key != self._depth_key):
            temporal.reset()
        out = denoise_frame(self._denoise_iq, frame, self.input_space, self.depth_settings,
                            self.calibration, temporal)
        self._depth_primed, self._depth_key = True, key
        if self.streaming:
            self._stream_freqs = tuple(frame.frequencies_hz)
        return out

    def reset(self) -> None:
        self._prev.clear()
        self._prev_out.clear()
        self._stream_shape = self._stream_freqs = None
        self._depth_primed = False

    def close(self) -> None:
        self.reset()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
