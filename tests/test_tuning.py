"""`giga-tof tune` and giga_tof_cl.tuning: the conv tiles measured fastest are cached per
device (file under GIGA_TOF_CACHE_DIR) and the engine builds its convs with them, with the
same results; without a file, or with a damaged or foreign one, the default tile."""
import json
import weakref

import numpy as np
import pytest
from cli_runner import run_main

from giga_tof_cl import ops, tuning
from giga_tof_cl.engine import Engine
from giga_tof_cl.layers import engine_convs


@pytest.fixture
def tile_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("GIGA_TOF_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(tuning, "_LOADED", weakref.WeakKeyDictionary())
    return tmp_path / "cache"


def _write(rt, tiles, **fields):
    path = tuning.tile_file(rt)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"format": tuning.FORMAT, "device": rt.device.name.strip(),
                                "tiles": tiles, **fields}))
    tuning._LOADED.clear()
    return path


def _weights(rt, cin, cout, width, even=False, height=None):
    rng = np.random.default_rng(0)
    w = rng.standard_normal((cout, cin, 3, 3)).astype(np.float32)
    cw = ops.ConvWeights(rt, w, np.zeros(cout, np.float32), width, even=even, height=height)
    rt.free(cw.weight)
    rt.free(cw.bias)
    return cw.tile


def test_tune_writes_valid_tiles(rt, tile_cache):
    code, out, err = run_main("tune", "--arch", "glrun", "--size", "16x8", "--reps", "1")
    assert code == 0, err
    path = tuning.tile_file(rt)
    assert path.is_file() and str(path) in out and path.is_relative_to(tile_cache)
    data = json.loads(path.read_text())
    assert data["device"] == rt.device.name.strip() and data["format"] == tuning.FORMAT
    keys = {tuning.layer_key(c.cin, c.cout, 16 >> c.level, c.pool) for c in engine_convs("glrun")}
    assert set(data["tiles"]) <= keys
    code, out, _ = run_main("tune", "--reset")
    assert code == 0 and not path.exists()


def test_engine_uses_the_tuned_tile_with_the_same_results(rt, tile_cache, models):
    size = (2, 24, 40)
    x = np.random.default_rng(3).uniform(-0.5, 0.5, size).astype(np.float32)
    with Engine(models["glrun"].path, device=rt) as engine:
        want = engine.denoise_iq(x)
    # e1.0 (16 -> 32 at the half-resolution size 20x12): a tile other than the default, in
    # either kernel
    default = _weights(rt, 16, 32, 20, height=12)
    for forced in (("direct", 1, 8, 4), ("winograd", 1, 4, 4)):
        assert default != forced
        _write(rt, {tuning.layer_key(16, 32, 20, False): list(forced)})
        assert _weights(rt, 16, 32, 20, height=12) == forced
        with Engine(models["glrun"].path, device=rt) as engine:
            got = engine.denoise_iq(x)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-5 * np.abs(want).max())


@pytest.mark.parametrize("content", ["not json", json.dumps({"format": 99, "tiles": {}}),
                                     json.dumps({"format": tuning.FORMAT, "device": "other",
                                                 "tiles": {"16->32 w20": ["direct", 1, 8, 4]}})])
def test_damaged_or_foreign_tile_file_is_ignored(rt, tile_cache, content):
    default = _weights(rt, 16, 32, 20)
    path = tuning.tile_file(rt)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(content)
    tuning._LOADED.clear()
    assert _weights(rt, 16, 32, 20) == default


def test_an_infinite_tile_value_is_ignored_as_damage(rt, tile_cache):
    """json reads Infinity; int() of it raised OverflowError (an error naming Python's type)."""
    default = _weights(rt, 16, 32, 20)
    path = _write(rt, {tuning.layer_key(16, 32, 20, False): ["direct", float("inf"), 8, 4]})
    assert "Infinity" in path.read_text()
    assert _weights(rt, 16, 32, 20) == default


def test_a_file_of_the_format_without_variants_is_ignored(rt, tile_cache):
    default = _weights(rt, 16, 32, 20)
    _write(rt, {tuning.layer_key(16, 32, 20, False): [1, 8, 4]}, format=1)
    assert _weights(rt, 16, 32, 20) == default


@pytest.mark.parametrize("tile", [["direct", 3, 8, 16], ["direct", 1, 7, 16],
                                  ["direct", 1, 0, 16], ["other", 1, 8, 16],
                                  ["winograd", 1, 11, 16], ["direct", 1, 8, 10**9],
                                  ["direct", 1, 8, 0]])
def test_tiles_the_conv_cannot_take_are_ignored(rt, tile_cache, tile):
    """3 blocks do not divide 2 output blocks; an odd XT cannot feed the fused pool; no such
    kernel; more 2x2 tiles than the row has; a work-group wider than tune chooses (10**9
    tiles made denoise run for ever) or empty."""
    default = _weights(rt, 16, 32, 20, even=True, height=12)
    _write(rt, {tuning.layer_key(16, 32, 20, True): tile})
    assert _weights(rt, 16, 32, 20, even=True, height=12) == default


def test_a_winograd_entry_needs_a_known_height(rt, tile_cache):
    """A Winograd entry is taken at any height, but not where the height is unknown (the
    direct default then)."""
    _write(rt, {tuning.layer_key(16, 32, 20, False): ["winograd", 2, 5, 4]})
    assert _weights(rt, 16, 32, 20, height=12) == ("winograd", 2, 5, 4)
    assert _weights(rt, 16, 32, 20, height=11) == ("winograd", 2, 5, 4)
    assert _weights(rt, 16, 32, 20)[0] == "direct"


def test_variants_start_with_the_default_and_include_both_kernels(rt):
    found = tuning.variants(rt, 64, 64, 30, 40, False)
    assert found[0] == tuning.default_tile(rt, 64, 64, 30, 40, False)
    assert {v[0] for v in found} == {"direct", "winograd", "winograd4"}
    assert len(set(found)) == len(found)
    assert {v[0] for v in tuning.variants(rt, 64, 64, None, 40, False)} == {"direct"}


def test_unknown_architecture_is_one_clear_error(tile_cache):
    code, _, err = run_main("tune", "--arch", "resnet")
    assert code == 1 and "unknown architecture resnet" in err
