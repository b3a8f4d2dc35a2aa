"""Model files (numpy only): exact round trip, validation with clear errors."""
import json

import numpy as np
import pytest

from giga_tof_cl.errors import ModelFileError
from giga_tof_cl.modelfile import (
    ARCHITECTURES,
    check_tensors,
    default_metadata,
    expected_shapes,
    load_model,
    resolve_model,
    save_model,
)
from giga_tof_cl.padding import pad_to_multiple_of_8, padded_size


def random_tensors(arch, seed=0, metadata=None):
    rng = np.random.default_rng(seed)
    return {name: rng.standard_normal(shape).astype(np.float32)
            for name, shape in expected_shapes(arch, metadata).items()}


def test_parameter_counts_of_layouts():
    counts = {arch: sum(int(np.prod(s)) for s in expected_shapes(arch).values())
              for arch in ARCHITECTURES}
    assert counts == {"glrun": 279_200, "giga-tof": 300_890, "giga-tof-paper": 299_124}


@pytest.mark.parametrize("arch", ARCHITECTURES)
def test_round_trip_is_exact(arch, tmp_path):
    tensors = random_tensors(arch)
    tensors["e0.0.bias"][0] = np.float32(1e-39)  # a subnormal survives bit-exactly
    meta = default_metadata(arch, provenance={"source": "test", "metrics": {"mae": 0.01}})
    path = save_model(tmp_path / "m.safetensors", tensors, meta)
    loaded, loaded_meta = load_model(path)
    assert loaded_meta == meta
    assert set(loaded) == set(tensors)
    for name, value in tensors.items():
        assert loaded[name].dtype == np.float32
        np.testing.assert_array_equal(loaded[name], value)
    assert not list(tmp_path.glob(".*tmp"))  # no temp file left


def test_metadata_is_json_under_giga_tof_key(tmp_path):
    from safetensors import safe_open

    path = save_model(tmp_path / "m.safetensors", random_tensors("glrun"),
                      default_metadata("glrun"))
    with safe_open(str(path), framework="np") as f:
        meta = json.loads(f.metadata()["giga_tof"])
    assert meta["format_version"] == 1 and meta["architecture"] == "glrun"
    assert meta["input"] == {"scale": 0.002, "companding": "sqrt"}
    assert meta["constants"]["glr_iterations"] == 5 and meta["ablation"] is None


def test_paper_lam_shape_follows_stages():
    meta = default_metadata("giga-tof-paper", constants={"stages": 3})
    assert expected_shapes("giga-tof-paper", meta)["glr.lam"] == (2, 2)


def test_check_tensors_names_first_problem():
    tensors = random_tensors("giga-tof")
    del tensors["attn.k.bias"]
    with pytest.raises(ModelFileError, match=r"lacks tensor 'attn.k.bias'"):
        check_tensors("giga-tof", tensors)
    tensors = random_tensors("giga-tof")
    tensors["e1.0.weight"] = np.zeros((32, 16, 3, 1), np.float32)
    with pytest.raises(ModelFileError, match=r"'e1.0.weight': expected shape \[32, 16, 3, 3\], "
                                             r"found \[32, 16, 3, 1\]"):
        check_tensors("giga-tof", tensors)
    tensors = random_tensors("glrun")
    tensors["extra"] = np.zeros(1, np.float32)
    with pytest.raises(ModelFileError, match="unexpected tensor 'extra'"):
        check_tensors("glrun", tensors)


def test_load_rejects_wrong_version_and_architecture(tmp_path):
    from safetensors.numpy import save_file

    tensors = random_tensors("glrun")
    for meta, message in [({**default_metadata("glrun"), "format_version": 2}, "format_version"),
                          ({**default_metadata("glrun"), "architecture": "resnet"}, "architecture")]:
        path = tmp_path / "bad.safetensors"
        save_file(tensors, str(path), metadata={"giga_tof": json.dumps(meta)})
        with pytest.raises(ModelFileError, match=message):
            load_model(path)
    save_file(tensors, str(path))  # no metadata at all
    with pytest.raises(ModelFileError, match="no 'giga_tof' metadata"):
        load_model(path)


def test_load_rejects_garbage_and_missing(tmp_path):
    path = tmp_path / "garbage.safetensors"
    path.write_bytes(b"\x00" * 64)
    with pytest.raises(ModelFileError, match="not a readable safetensors"):
        load_model(path)
    with pytest.raises(ModelFileError, match="neither a file nor a shipped model"):
        resolve_model(tmp_path / "nothing.safetensors")


def test_save_rejects_bad_input_and_writes_nothing(tmp_path):
    tensors = random_tensors("glrun")
    tensors["mu.1.bias"] = np.array([np.nan, 0], np.float32)
    with pytest.raises(ModelFileError, match="non-finite"):
        save_model(tmp_path / "m.safetensors", tensors, default_metadata("glrun"))
    with pytest.raises(ModelFileError, match="unknown ablation"):
        default_metadata("giga-tof", ablation="bogus")
    assert list(tmp_path.iterdir()) == []


def test_padding_rule():
    assert [padded_size(n) for n in (1, 7, 8, 9, 240, 424, 423)] == [8, 8, 8, 16, 240, 424, 424]
    a = np.arange(2 * 3 * 5, dtype=np.float32).reshape(2, 3, 5)
    p = pad_to_multiple_of_8(a)
    assert p.shape == (2, 8, 8)
    np.testing.assert_array_equal(p[:, :3, :5], a)
    np.testing.assert_array_equal(p[:, 7, 7], a[:, 2, 4])        # bottom-right replicates
    np.testing.assert_array_equal(p[:, 1, 5:], np.repeat(a[:, 1, 4:5], 3, axis=1))
    assert pad_to_multiple_of_8(p) is p
