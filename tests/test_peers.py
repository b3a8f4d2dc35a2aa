"""bench/peers.py's streaming form of the torch GIGA modules (what it exports to ONNX for
the peers) against the modules' own pair forward."""
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import peers  # a bench script, not a package


@pytest.mark.parametrize("architecture", ["giga-tof", "giga-tof-paper", "giga-tof-st"])
def test_the_torch_peer_streams_as_the_pair_forward(models, architecture):
    module = models[architecture].model
    run, _ = peers._runner("torch", str(models[architecture].path), None,
                           torch.get_num_threads(), None, "stream")
    rng = np.random.default_rng(0)
    frames = [rng.normal(0, 0.3, (2, 20, 27)).astype(np.float32) for _ in range(4)]
    temporal = architecture == "giga-tof-st"
    previous = None
    for i, x in enumerate(frames):
        ref = frames[max(i - 1, 0)]       # the first frame is its own reference
        got = run(x, ref)
        with torch.inference_mode():
            extra = {"ref_out": previous} if temporal and i else {}
            want = module(torch.from_numpy(x)[None], torch.from_numpy(ref)[None], **extra)
        np.testing.assert_allclose(got, want[0].numpy(), rtol=0, atol=2e-5)
        previous = want
    if temporal:     # the previous output mattered: a restart gives another output
        with torch.inference_mode():
            restart = module(torch.from_numpy(frames[-1])[None], torch.from_numpy(frames[-2])[None])
        assert float((restart - previous).abs().max()) > 1e-4


def test_the_default_models_are_the_shipped_ones_the_giga_form_can_run():
    """Streaming runs every shipped model, the default giga-tof-st-dvtof too; the pair form
    leaves out giga-tof-st, which has none."""
    from giga_tof_cl.modelfile import DEFAULT_MODEL

    assert DEFAULT_MODEL in peers.default_models("stream")
    assert peers.default_models("stream") == list(peers.DEFAULT_MODELS)
    assert peers.default_models("pair") == [m for m in peers.DEFAULT_MODELS
                                            if m != DEFAULT_MODEL]
