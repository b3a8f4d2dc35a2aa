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
    assert counts == {"glrun": 279_200, "giga-tof": 300_890, "giga-tof-paper": 299_124,
                      "giga-tof-st": 300_890 + 96 * 2 * 9 + 2 + 2 * 2 * 9 + 2 + 2}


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


# ---------------------------------------------------------------- tampered files

def _tampered(tmp_path, arch="glrun", tensors=None, meta=None, edit=None):
    """A model file written around save_model's checks (as a tampered file would be)."""
    from safetensors.numpy import save_file

    meta = json.loads(json.dumps(meta or default_metadata(arch)))
    if edit:
        edit(meta)
    path = tmp_path / "tampered.safetensors"
    save_file(tensors or random_tensors(arch), str(path),
              metadata={"giga_tof": json.dumps(meta)})
    return path


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_load_rejects_non_finite_weights(tmp_path, value):
    tensors = random_tensors("giga-tof")
    tensors["attn.conf.weight"][0, 3] = value
    path = _tampered(tmp_path, "giga-tof", tensors)
    with pytest.raises(ModelFileError, match=r"tensor 'attn.conf.weight' has 1 non-finite"):
        load_model(path)


@pytest.mark.parametrize("log_sigma", [-80.0, -20.5, 20.5, 80.0])
def test_a_gate_width_out_of_float32s_reach_is_refused_at_load_and_save(tmp_path, log_sigma):
    """exp(log_sigma) enters the temporal GLR as 2 sigma^2 in float32: at -80 it flushed to
    0 and the second frame came out NaN, at 80 it overflowed (TENSOR_RANGES)."""
    tensors = random_tensors("giga-tof-st")
    tensors["temporal.log_sigma"] = np.array([-3.8, log_sigma], np.float32)
    path = _tampered(tmp_path, "giga-tof-st", tensors)
    with pytest.raises(ModelFileError, match=r"'temporal.log_sigma' has values outside"):
        load_model(path)
    with pytest.raises(ModelFileError, match=r"'temporal.log_sigma' has values outside"):
        save_model(tmp_path / "out" / "m.safetensors", tensors, default_metadata("giga-tof-st"))
    assert not (tmp_path / "out").exists()
    tensors["temporal.log_sigma"] = np.array([-20.0, 20.0], np.float32)    # the bounds load
    load_model(_tampered(tmp_path, "giga-tof-st", tensors))


def _set(section, key, value):
    def edit(meta):
        (meta[section] if section else meta)[key] = value
    return edit


@pytest.mark.parametrize("section,key,value,message", [
    ("input", "scale", float("inf"), "input scale"),          # json writes Infinity
    ("input", "scale", float("nan"), "input scale"),
    ("input", "scale", 1e-300, "input scale"),
    ("input", "scale", 1e300, "input scale"),
    ("input", "scale", 0, "input scale"),
    ("input", "scale", "0.002", "input scale"),
    ("input", "scale", True, "input scale"),
    ("input", "companding", ["sqrt"], "companding"),
    ("constants", "mu_anchor", float("nan"), "constant mu_anchor"),
    ("constants", "mu_anchor", 0.0, "constant mu_anchor"),
    ("constants", "mu_anchor", "0.1", "constant mu_anchor"),
    ("constants", "lambda_max", float("inf"), "constant lambda_max"),
    ("constants", "lambda_max", -1.0, "constant lambda_max"),
    ("constants", "glr_iterations", "5", "constant glr_iterations"),
    ("constants", "glr_iterations", 5.0, "constant glr_iterations"),
    ("constants", "glr_iterations", True, "constant glr_iterations"),
    ("constants", "glr_iterations", 10**9, "constant glr_iterations"),
    ("constants", "stages", 100000, "constant stages"),
    ("constants", "inner_iterations", 100000, "constant inner_iterations"),
    ("constants", "window", 10**6 + 1, "constant window"),
    ("constants", "window", None, "constant window"),
    (None, "format_version", True, "format_version"),
    (None, "format_version", "1", "format_version"),
    (None, "architecture", ["glrun"], "architecture"),
    (None, "ablation", 5, "ablation"),
    (None, "ablation", [{"a": 1}], "ablation"),
    (None, "provenance", "text", "provenance"),
])
def test_load_rejects_every_bad_metadata_value_naming_its_key(tmp_path, section, key, value,
                                                             message):
    """Each metadata value is checked for type, finiteness and range: an out-of-range
    stage count would make a frame run for hours, a string where a number belongs raised
    a raw error, an input scale of 1e-300 or 1e300 gave an all-invalid frame."""
    arch = "giga-tof-paper" if key in ("stages", "inner_iterations") else "glrun"
    path = _tampered(tmp_path, arch, edit=_set(section, key, value))
    with pytest.raises(ModelFileError, match=message):
        load_model(path)


def test_constant_ranges_hold_the_release_values_and_scale_bounds_the_network_range():
    from giga_tof_cl.engine import MAX_SENSOR_IQ
    from giga_tof_cl.modelfile import (
        CONSTANT_RANGES,
        DEFAULT_CONSTANTS,
        MAX_INPUT_SCALE,
        MAX_NETWORK_IQ,
        MIN_INPUT_SCALE,
        RELEASE_INPUT,
    )

    assert set(CONSTANT_RANGES) == set(DEFAULT_CONSTANTS)
    for name, value in DEFAULT_CONSTANTS.items():
        _, low, high = CONSTANT_RANGES[name]
        assert low <= value <= high, name
    assert MIN_INPUT_SCALE < RELEASE_INPUT["scale"] < MAX_INPUT_SCALE
    # the largest count the engine passes stays inside the network's range
    assert MAX_SENSOR_IQ * MAX_INPUT_SCALE <= MAX_NETWORK_IQ


@pytest.mark.parametrize("companding", ["sqrt", "none"])
def test_input_scales_at_the_bounds_give_finite_results(tmp_path, rt, companding):
    """A scale that passes the check gives finite results (how valid the depth is depends
    on the model: these weights were trained at 0.002); 1e-15 (refused) gave NaN
    amplitudes and an all-invalid frame."""
    from giga_tof_cl import io
    from giga_tof_cl.engine import Engine
    from giga_tof_cl.modelfile import MAX_INPUT_SCALE, MIN_INPUT_SCALE

    tensors, meta = load_model("giga-tof-dvtof")
    rng = np.random.default_rng(0)
    frame = io.Frame((300 * rng.standard_normal((3, 2, 16, 24)) + 500).astype(np.float32),
                     (40e6, 100e6 / 3.3, 100e6 / 1.7))
    for scale in (MIN_INPUT_SCALE, MAX_INPUT_SCALE):
        meta["input"] = {"scale": scale, "companding": companding}
        path = save_model(tmp_path / "m.safetensors", tensors, meta)
        with Engine(path, device=rt) as engine:
            result = engine.denoise(frame)
        for name, a in result.items():
            assert np.all(np.isfinite(a)), (scale, name)


def test_deeply_nested_metadata_is_a_model_file_error(tmp_path):
    from safetensors.numpy import save_file

    path = tmp_path / "nested.safetensors"
    save_file(random_tensors("glrun"), str(path), metadata={"giga_tof": "[" * 100000})
    with pytest.raises(ModelFileError, match="not valid JSON"):
        load_model(path)


def test_pytorch_pickle_checkpoint_is_named_with_the_import_command(tmp_path):
    import pickle
    import zipfile

    legacy = tmp_path / "legacy.pth"
    legacy.write_bytes(pickle.dumps({"model_state_dict": {}}, protocol=2))
    archive = tmp_path / "zipped.pth"         # torch.save's default since 1.6
    with zipfile.ZipFile(archive, "w") as z:
        z.writestr("zipped/data.pkl", pickle.dumps({}, protocol=2))
        z.writestr("zipped/version", "3\n")
    for path in (legacy, archive):
        with pytest.raises(ModelFileError, match=r"PyTorch pickle checkpoint.*giga-tof import"):
            load_model(path)
