"""The one conv table (giga_tof_cl.layers) against what uses it: model files hold exactly
its convs, and the engine's merged heads are the guide and mu convs side by side."""
import numpy as np
import pytest

from giga_tof_cl import layers
from giga_tof_cl.modelfile import ARCHITECTURES, expected_shapes
from giga_tof_cl.network import decoder_heads


@pytest.mark.parametrize("arch", ARCHITECTURES)
def test_model_file_convs_are_the_table(arch):
    convs = {n.rsplit(".", 1)[0] for n, s in expected_shapes(arch).items() if len(s) == 4}
    assert convs == {c.name for c in layers.model_convs(arch)}


@pytest.mark.parametrize("arch", ARCHITECTURES)
def test_engine_heads_merge_guide_and_mu(arch):
    shapes = expected_shapes(arch)
    tensors = {n: np.zeros(s, np.float32) for n, s in shapes.items()}
    merged = decoder_heads(tensors, with_mu=arch in layers.WITH_MU)
    engine = {c.name: c for c in layers.engine_convs(arch)}
    assert not any(n.startswith(("guide.", "mu.")) for n in engine)
    for name, (weight, bias) in merged.items():
        conv = engine[name]
        assert weight.shape == (conv.cout, conv.cin, 3, 3) and bias.shape == (conv.cout,)
        assert arch in conv.architectures
    # the second head conv reads all of the first one's channels
    assert engine["heads.1"].cin_a == engine["heads.0"].cout
