"""The one conv table (giga_tof_cl.layers) against what uses it: model files hold exactly
its convs, and the engine's merged heads are the guide, mu and temporal convs side by side."""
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
def test_engine_heads_merge_guide_mu_and_temporal(arch):
    shapes = expected_shapes(arch)
    tensors = {n: np.zeros(s, np.float32) for n, s in shapes.items()}
    merged = decoder_heads(tensors, arch)
    engine = {c.name: c for c in layers.engine_convs(arch)}
    assert not any(n.startswith(tuple(f"{p}." for p in layers.HEAD_PARTS)) for n in engine)
    heads = {n.rsplit(".", 2)[0] for n in shapes if n.endswith(".0.weight")} & set(layers.HEAD_PARTS)
    assert set(layers.head_parts(arch)) == heads
    assert engine["heads.0"].cout == sum(shapes[f"{p}.0.bias"][0] for p in heads)
    for name, (weight, bias) in merged.items():
        conv = engine[name]
        assert weight.shape == (conv.cout, conv.cin, 3, 3) and bias.shape == (conv.cout,)
        assert arch in conv.architectures
    # the second head conv reads all of the first one's channels
    assert engine["heads.1"].cin_a == engine["heads.0"].cout
