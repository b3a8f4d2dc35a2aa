"""Robustness of every entry point: fuzzed readers and manifests, hostile paths, unusable
pixels, sizes, device failures, bad model files, SIGINT during `denoise` and --resume,
memory over a long stream, and the no-unpickling rules."""
import ast
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from cli_runner import run_main
from giga_tof_train.models import build_model, to_tensors
from giga_tof_train.synth import dataset
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from giga_tof_cl import io, runtime
from giga_tof_cl.cli import main
from giga_tof_cl.cli.denoise import RECORD_NAME
from giga_tof_cl.engine import MAX_SENSOR_IQ, Engine
from giga_tof_cl.errors import GigaTofError, InputError, ModelFileError
from giga_tof_cl.modelfile import METADATA_KEY, default_metadata
from giga_tof_cl.tof import PRESETS

REPO = Path(__file__).resolve().parents[1]
DVTOF = PRESETS["dvtof"].frequencies_hz
# GIGA_TOF_FUZZ_EXAMPLES=500 for a deeper (slower) search
FUZZ = settings(max_examples=int(os.environ.get("GIGA_TOF_FUZZ_EXAMPLES", "40")), deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def sensor_frame(h=12, w=20, seed=0):
    rng = np.random.default_rng(seed)
    iq = (300 * rng.standard_normal((3, 2, h, w)) + 500).astype(np.float32)
    return io.Frame(iq, DVTOF, {"gt.depth": rng.uniform(0.5, 5, (h, w)).astype(np.float32)})


cli = run_main  # the real entry point in-process -> (exit code, stdout, stderr)


def assert_one_line_error(code, err, pattern=None):
    assert code == 1, err
    # progress-bar redraws (tqdm, on stderr) aside, the error is one line
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip() and "%|" not in ln]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    if pattern:
        assert pattern in lines[0], lines[0]


def read_or_input_error(path, **kw):
    try:
        return io.read_flat(path, **kw) if kw else io.read_frame(path)
    except InputError:
        return None


# ---------------------------------------------------------------- fuzzed readers

def _valid_bytes(suffix):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"f{suffix}"
        if suffix == ".npy":
            io.write_npy(path, sensor_frame(4, 5).iq)
        elif suffix == ".raw":
            io.write_flat(path, sensor_frame(4, 5))
        else:
            io.write_frame(path, sensor_frame(4, 5))
        return path.read_bytes()


@pytest.mark.parametrize("suffix", [".exr", ".npz", ".npy", ".raw"])
@FUZZ
@given(data=st.data())
def test_damaged_files_give_frame_or_input_error(suffix, data):
    raw = bytearray(_valid_bytes(suffix))
    kind = data.draw(st.sampled_from(["truncate", "flip", "garbage"]))
    if kind == "truncate":
        raw = raw[:data.draw(st.integers(0, len(raw) - 1))]
    elif kind == "flip":
        for _ in range(data.draw(st.integers(1, 8))):
            raw[data.draw(st.integers(0, len(raw) - 1))] ^= data.draw(st.integers(1, 255))
    else:
        raw = data.draw(st.binary(max_size=2048))
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"f{suffix}"
        path.write_bytes(bytes(raw))
        frame = read_or_input_error(path, width=5, height=4) if suffix == ".raw" \
            else read_or_input_error(path)
    if frame is not None:   # a flip that left a readable file must still give a valid Frame
        assert frame.iq.dtype == np.float32 and frame.iq.ndim == 4


def test_exr_attribute_of_a_corrupt_type(tmp_path):
    """Found by the fuzzer: a damaged attribute type name reads back as an opaque object,
    whose str() raised UnicodeDecodeError."""
    raw = bytearray(_valid_bytes(".exr"))
    at = raw.index(b"frequencies_hz\0string\0") + len(b"frequencies_hz\0")
    raw[at + 1] ^= 0x80                       # "string" -> "\xf3tring"
    (tmp_path / "f.exr").write_bytes(bytes(raw))
    with pytest.raises(InputError, match="frequencies_hz is not a string"):
        io.read_frame(tmp_path / "f.exr")


@FUZZ
@given(arr=hnp.arrays(dtype=st.one_of(hnp.scalar_dtypes(), hnp.byte_string_dtypes(),
                                      hnp.unicode_string_dtypes()),
                      shape=hnp.array_shapes(min_dims=0, max_dims=5, max_side=4)),
       container=st.sampled_from(["npy", "npz-iq", "npz-channel", "npz-freqs"]))
def test_wrong_typed_numpy_frames_give_frame_or_input_error(arr, container):
    with tempfile.TemporaryDirectory() as d:
        if container == "npy":
            path = Path(d) / "f.npy"
            np.save(path, arr)
        else:
            path = Path(d) / "f.npz"
            good = sensor_frame(4, 4).iq
            content = {"npz-iq": {"iq": arr},
                       "npz-channel": {"iq": good, "depth": arr},
                       "npz-freqs": {"iq": good, "frequencies_hz": arr}}[container]
            np.savez(path, **content)
        frame = read_or_input_error(path)
    if frame is not None:
        assert frame.iq.dtype == np.float32
        assert all(np.isfinite(f) and f > 0 for f in frame.frequencies_hz)


def test_pickled_numpy_content_is_refused(tmp_path):
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match="not a readable"):
        io.read_frame(tmp_path / "obj.npy")
    np.savez(tmp_path / "obj.npz", iq=np.array([None], dtype=object))
    with pytest.raises(InputError):
        io.read_frame(tmp_path / "obj.npz")


@FUZZ
@given(header=st.dictionaries(st.text(min_size=1, max_size=12),
                              st.one_of(st.text(max_size=20), st.integers(), st.floats()),
                              max_size=3),
       freqs=st.one_of(st.none(), st.text(max_size=30),
                       st.lists(st.floats(allow_nan=True), min_size=1, max_size=4).map(
                           lambda v: ",".join(map(repr, v)))))
def test_exr_hostile_header_attributes(header, freqs):
    attrs = {k: v for k, v in header.items() if k not in io._EXR_STANDARD_ATTRS
             and k != io.FREQUENCIES_ATTR}
    if freqs is not None:
        attrs[io.FREQUENCIES_ATTR] = freqs
    frame = sensor_frame(3, 4)
    channels = {f"f{k}.{c}": frame.iq[k, j] for k in range(3) for j, c in enumerate("IQ")}
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "f.exr"
        try:
            io.write_exr(path, channels, attrs=attrs)
        except (InputError, TypeError, ValueError, OverflowError, RuntimeError):
            return   # the binding refuses some attribute values; nothing to read then
        got = read_or_input_error(path)
    if got is not None:
        assert len(got.frequencies_hz) == 3 and all(f > 0 for f in got.frequencies_hz)


# ---------------------------------------------------------------- manifests and paths

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=10),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner,
                                                                max_size=3),
    max_leaves=10)
hostile_names = st.sampled_from(["../secret.exr", "/etc/passwd", "sub/../../secret.exr",
                                 "..", ".", "", "a/b.exr", "frame\0.exr"]) | json_values


@FUZZ
@given(manifest=st.one_of(
    json_values,
    st.fixed_dictionaries({"frames": json_values}),
    st.fixed_dictionaries({"frames": st.lists(st.fixed_dictionaries({"file": hostile_names}),
                                              min_size=1, max_size=3)})))
def test_hostile_manifests_give_input_error(manifest):
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        io.write_frame(root / "secret.exr", sensor_frame(4, 4))   # outside the sequence
        seq = root / "seq"
        seq.mkdir()
        (seq / "manifest.json").write_text(json.dumps(manifest))
        with pytest.raises(InputError):
            dataset.load_sequence(seq)


@pytest.mark.parametrize("content", [b'{"broken', b"\xff\xfe not text", b"[" * 100000])
def test_an_unreadable_manifest_is_a_plain_line_naming_it(tmp_path, content):
    """It named Python's JSONDecodeError / UnicodeDecodeError."""
    seq = tmp_path / "split" / "seq"
    seq.mkdir(parents=True)
    (seq / "manifest.json").write_bytes(content)
    code, _, err = cli("eval", tmp_path / "split", "-m", "noisy")
    assert_plain_line(code, err, f"{seq / 'manifest.json'}: unreadable manifest")


def test_manifest_cannot_read_outside_its_folder(tmp_path):
    io.write_frame(tmp_path / "secret.exr", sensor_frame(4, 4))
    seq = tmp_path / "seq"
    seq.mkdir()
    for name in ("../secret.exr", str(tmp_path / "secret.exr")):
        (seq / "manifest.json").write_text(json.dumps({"frames": [{"file": name}]}))
        with pytest.raises(InputError, match="inside the sequence folder"):
            dataset.load_sequence(seq)
    (seq / "manifest.json").write_text(b"\xff\xfe garbage".decode("latin-1"))
    with pytest.raises(InputError, match="unreadable manifest"):
        dataset.read_manifest(seq)
    (seq / "manifest.json").write_text(json.dumps({"frames": [{"file": "a.exr"}]}))
    with pytest.raises(InputError, match="frame 3 is not in"):
        dataset.load_sequence(seq, [3])


@pytest.mark.parametrize("name", ["../escape.exr", "/abs/escape.exr"])
def test_outputs_stay_in_the_output_folder(tmp_path, models, name):
    """denoise names outputs by the input's file name only: a symlinked or oddly named
    input cannot place a file outside -o."""
    src = tmp_path / "in"
    src.mkdir()
    io.write_frame(src / "frame.exr", sensor_frame())
    out = tmp_path / "deep" / "out"
    code, _, err = cli("-q", "denoise", src, "-o", out, "--model", models["glrun"].path)
    assert code == 0, err
    written = sorted(p for p in tmp_path.rglob("*") if p.is_file() and src not in p.parents)
    assert written == [out / RECORD_NAME, out / "frame.exr"]
    from giga_tof_cl.cli.denoise import output_path
    assert output_path(out, Path(name)).parent == out


def test_two_inputs_never_share_an_output(tmp_path, models):
    seq = tmp_path / "seq"
    seq.mkdir()
    io.write_frame(seq / "a.exr", sensor_frame())
    io.write_frame(seq / "a.npz", sensor_frame(seed=1))
    code, _, err = cli("denoise", seq, "-o", tmp_path / "out", "--model", models["glrun"].path)
    assert_one_line_error(code, err, "a.exr and a.npz would both be written")
    assert not (tmp_path / "out").exists()
    # an output onto its own input (same folder, --overwrite) is refused, input intact
    x = np.ones((2, 8, 8), np.float32)
    np.save(tmp_path / "x.npy", x)
    code, _, err = cli("denoise", tmp_path / "x.npy", "-o", tmp_path, "--overwrite",
                       "--model", models["glrun"].path)
    assert_one_line_error(code, err, "is an input")
    assert np.array_equal(np.load(tmp_path / "x.npy"), x)


# ---------------------------------------------------------------- unusable pixels

def unusable_frame(h=16, w=24):
    frame = sensor_frame(h, w, seed=3)
    iq = frame.iq.copy()
    bad = {(1, 1): np.nan, (2, 3): np.inf, (3, 5): -np.inf,
           (4, 7): np.finfo(np.float32).max, (5, 9): -np.finfo(np.float32).max,
           (6, 11): 2 * MAX_SENSOR_IQ}
    for (y, x), v in bad.items():
        iq[:, :, y, x] = v
    iq[0, 1, 7, 2] = np.nan          # one component of one frequency is enough
    iq[:, :, 8, 8] = 0               # no signal: dead or saturated (clipped samples cancel)
    return io.Frame(iq, DVTOF), list(bad) + [(7, 2), (8, 8)]


@pytest.mark.parametrize("arch", ["glrun", "giga-tof"])
def test_unusable_pixels_come_out_invalid_and_never_nan(rt, models, arch):
    frame, bad = unusable_frame()
    with Engine(models[arch].path, device=rt) as engine:
        for _ in range(2):          # GIGA: own reference, then the previous frame's
            with np.errstate(all="raise"):   # no overflow anywhere on the way
                out = engine.denoise(frame)
            for name, a in out.items():
                assert np.all(np.isfinite(a)), name
            for y, x in bad:
                assert not out["valid"][y, x] and out["depth"][y, x] == 0, (y, x)
                assert out["confidence"][y, x] == 0 and np.all(out["iq"][:, :, y, x] == 0)
            assert out["valid"].mean() > 0.5


@pytest.mark.parametrize("arch", ["glrun", "giga-tof"])
@settings(max_examples=15, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(iq=hnp.arrays(np.float32, (3, 2, 6, 9),
                     elements=st.floats(width=32, allow_nan=True, allow_infinity=True)))
def test_any_float32_input_gives_finite_output(rt, models, arch, iq):
    with Engine(models[arch].path, device=rt) as engine, np.errstate(over="raise", invalid="raise"):
        out = engine.denoise(io.Frame(iq, DVTOF))
    for name, a in out.items():
        assert np.all(np.isfinite(a)), name
    unusable = ~np.all(np.abs(iq) <= MAX_SENSOR_IQ, axis=(0, 1)) | np.all(iq == 0, axis=(0, 1))
    assert not out["valid"][unusable].any()


def test_denoise_cli_with_unusable_pixels(tmp_path, models):
    frame, bad = unusable_frame()
    io.write_frame(tmp_path / "bad.exr", frame)
    code, _, err = cli("-q", "denoise", tmp_path / "bad.exr", "-o", tmp_path / "out",
                       "--model", models["giga-tof"].path)
    assert code == 0, err
    channels, _ = io.read_exr(tmp_path / "out" / "bad.exr")
    for name, a in channels.items():
        assert np.all(np.isfinite(a)), name
    for y, x in bad:
        assert channels["valid"][y, x] == 0 and channels["depth"][y, x] == 0
    # network-space input with NaN: refused, one line, nothing written
    x = np.zeros((2, 8, 8), np.float32)
    x[0, 1, 1] = np.nan
    np.save(tmp_path / "nan.npy", x)
    code, _, err = cli("denoise", tmp_path / "nan.npy", "-o", tmp_path / "out2",
                       "--model", models["glrun"].path)
    assert_one_line_error(code, err, "non-finite")
    assert not list((tmp_path / "out2").glob("*.npy"))


@pytest.mark.parametrize("fill", [np.nan, np.inf, 0.0, 1e30])
def test_a_frame_without_one_usable_pixel_is_an_error_naming_it(tmp_path, models, fill):
    """It gave an all-invalid output and exit 0; the frames before it keep their results."""
    (tmp_path / "in").mkdir()
    for i in range(3):
        frame = sensor_frame(seed=i)
        if i == 1:
            frame = io.Frame(np.full_like(frame.iq, fill), DVTOF)
        io.write_frame(tmp_path / "in" / f"f{i}.exr", frame)
    out = tmp_path / "out"
    code, _, err = cli("denoise", tmp_path / "in", "-o", out, "--model", models["glrun"].path)
    assert_plain_line(code, err, f"{tmp_path / 'in' / 'f1.exr'}: no usable pixel")
    assert sorted(p.name for p in out.iterdir()) == [RECORD_NAME, "f0.exr"]


# ---------------------------------------------------------------- sizes

@pytest.mark.parametrize("arch", ["glrun", "giga-tof"])
@pytest.mark.parametrize("h,w", [(1, 1), (1, 9), (7, 1), (8, 8), (13, 21)])
def test_small_sizes(rt, models, arch, h, w):
    with Engine(models[arch].path, device=rt) as engine:
        for seed in range(2):
            out = engine.denoise(sensor_frame(h, w, seed))
            assert out["depth"].shape == (h, w) and out["iq"].shape == (3, 2, h, w)
            assert all(np.all(np.isfinite(a)) for a in out.values())


@pytest.mark.slow
@pytest.mark.parametrize("arch", ["glrun", "giga-tof"])
def test_largest_size(rt, models, arch):
    with Engine(models[arch].path, device=rt) as engine:
        out = engine.denoise(sensor_frame(960, 1280))
    assert out["depth"].shape == (960, 1280)
    assert all(np.all(np.isfinite(a)) for a in out.values())


def test_size_change_in_a_sequence(rt, models, tmp_path):
    """Documented (engine.py): glrun takes any size at any time; a GIGA stream refuses a
    new size until reset(); the denoise CLI names the frame file."""
    a, b = sensor_frame(12, 20), sensor_frame(16, 24)
    with Engine(models["glrun"].path, device=rt) as engine:
        assert engine.denoise(b)["depth"].shape == (16, 24)
        assert engine.denoise(a)["depth"].shape == (12, 20)
    with Engine(models["giga-tof"].path, device=rt) as engine:
        engine.denoise(a)
        with pytest.raises(InputError, match="reset"):
            engine.denoise(b)
        engine.reset()
        assert engine.denoise(b)["depth"].shape == (16, 24)
    seq = tmp_path / "seq"
    seq.mkdir()
    io.write_frame(seq / "f1.exr", a)
    io.write_frame(seq / "f2.exr", b)
    code, _, err = cli("denoise", seq, "-o", tmp_path / "out", "--model", models["giga-tof"].path)
    assert_one_line_error(code, err, "f2.exr: frames of different sizes in one sequence: 24x16 "
                                     "with 3 frequencies here, 20x12 with 3 frequencies in "
                                     "f1.exr before it")
    assert "reset()" not in err                    # API words stay out of the CLI
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [RECORD_NAME, "f1.exr"]
    code, _, err = cli("-q", "denoise", seq, "-o", tmp_path / "out2",
                       "--model", models["glrun"].path)
    assert code == 0, err


# ---------------------------------------------------------------- devices

@pytest.fixture
def fresh_runtimes(monkeypatch):
    monkeypatch.setattr(runtime, "_RUNTIMES", {})


def test_no_opencl_platform(monkeypatch, fresh_runtimes, tmp_path, models):
    import pyopencl
    monkeypatch.setattr(pyopencl, "get_platforms", list)
    code, _, err = cli("devices")
    assert_one_line_error(code, err, "no OpenCL platform")
    np.save(tmp_path / "x.npy", np.zeros((2, 8, 8), np.float32))
    code, _, err = cli("denoise", tmp_path / "x.npy", "-o", tmp_path / "out", "--model",
                       models["glrun"].path)
    assert_one_line_error(code, err, "pocl-binary-distribution")


def test_device_spec_that_matches_nothing(tmp_path, models):
    np.save(tmp_path / "x.npy", np.zeros((2, 8, 8), np.float32))
    code, _, err = cli("denoise", tmp_path / "x.npy", "-o", tmp_path / "out", "--model",
                       models["glrun"].path, "--device", "no-such-device-xyz")
    assert_one_line_error(code, err, "no OpenCL device matches 'no-such-device-xyz'")
    code, _, err = cli("devices")
    assert code == 0
    code, _, err = cli("denoise", tmp_path / "x.npy", "-o", tmp_path / "out", "--model",
                       models["glrun"].path, "--device", "9:9")
    assert_one_line_error(code, err, "no OpenCL device matches '9:9'")


def test_kernel_build_failure(monkeypatch, fresh_runtimes, tmp_path, models):
    real = runtime.kernel_source
    monkeypatch.setattr(runtime, "kernel_source",
                        lambda name: real(name) + "\n__kernel void broken( { syntax error\n")
    monkeypatch.setenv("GIGA_TOF_CACHE_DIR", str(tmp_path / "cache"))
    np.save(tmp_path / "x.npy", np.zeros((2, 8, 8), np.float32))
    args = ("denoise", tmp_path / "x.npy", "-o", tmp_path / "out", "--model", models["glrun"].path)
    code, _, err = cli(*args)
    assert_one_line_error(code, err, "kernel build failed")
    assert "more lines with --verbose" in err
    assert not (tmp_path / "out" / "x.npy").exists()
    with pytest.raises(GigaTofError, match="kernel build failed"):   # -v: the exception
        main(["-v", *map(str, args)])


class SmallDevice:
    """The real device, reporting 4 MiB of global memory."""

    global_mem_size = 4 << 20

    def __init__(self, device):
        self._device = device

    def __getattr__(self, name):
        return getattr(self._device, name)


def test_request_larger_than_device_memory(monkeypatch, fresh_runtimes, tmp_path, models):
    rt = runtime.get_runtime(None)
    real_alloc, device = rt.alloc, rt.device

    def alloc(nbytes, zero=False):     # the real check, against a 4 MiB device
        rt.device = SmallDevice(device)
        try:
            return real_alloc(nbytes, zero)
        finally:
            rt.device = device

    monkeypatch.setattr(rt, "alloc", alloc)
    np.save(tmp_path / "x.npy", np.zeros((2, 240, 320), np.float32))
    code, _, err = cli("denoise", tmp_path / "x.npy", "-o", tmp_path / "out", "--model",
                       models["giga-tof"].path)
    assert_one_line_error(code, err, "not enough device memory")
    assert not (tmp_path / "out" / "x.npy").exists()
    assert rt.allocated_bytes == 0 or rt.allocated_bytes < (4 << 20)


# ---------------------------------------------------------------- model files

def test_bad_model_files_at_the_cli(tmp_path, models):
    from safetensors.numpy import save_file
    np.save(tmp_path / "x.npy", np.zeros((2, 8, 8), np.float32))
    glrun = to_tensors(build_model("glrun"))

    def attempt(name, tensors, meta):
        path = tmp_path / f"{name}.safetensors"
        save_file(tensors, str(path), metadata={METADATA_KEY: json.dumps(meta)})
        with pytest.raises(ModelFileError):
            Engine(path)
        code, _, err = cli("denoise", tmp_path / "x.npy", "-o", tmp_path / name,
                           "--model", path)
        assert code == 1 and "Traceback" not in err and len(err.strip().splitlines()) == 1
        return err

    assert "ref_graph.0.weight" in attempt("wrong-arch", glrun, default_metadata("giga-tof"))
    missing = {k: v for k, v in glrun.items() if k != "e1.0.bias"}
    assert "e1.0.bias" in attempt("missing", missing, default_metadata("glrun"))
    extra = {**glrun, "attn.q.weight": np.zeros((64, 64), np.float32)}
    assert "attn.q.weight" in attempt("extra", extra, default_metadata("glrun"))
    meta = default_metadata("glrun")
    meta["format_version"] = 2
    assert "format_version" in attempt("version", glrun, meta)
    meta = default_metadata("glrun")
    del meta["input"]
    assert "input" in attempt("no-input", glrun, meta)
    wrong = dict(glrun, **{"e0.0.weight": np.zeros((16, 2, 5, 5), np.float32)})
    assert "e0.0.weight" in attempt("shape", wrong, default_metadata("glrun"))
    (tmp_path / "garbage.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json")
    code, _, err = cli("denoise", tmp_path / "x.npy", "-o", tmp_path / "g", "--model",
                       tmp_path / "garbage.safetensors")
    assert_one_line_error(code, err, "not a readable safetensors")


def _tamper(tmp_path, name, edit_tensors=None, edit_meta=None, arch="giga-tof"):
    from safetensors.numpy import save_file
    tensors = to_tensors(build_model(arch))
    meta = default_metadata(arch)
    if edit_tensors:
        edit_tensors(tensors)
    if edit_meta:
        edit_meta(meta)
    path = tmp_path / f"{name}.safetensors"
    save_file(tensors, str(path), metadata={METADATA_KEY: json.dumps(meta)})
    return path


@pytest.mark.parametrize("name,edit_tensors,edit_meta,message", [
    ("nan-weight", lambda t: t["e2.1.weight"].__setitem__((0, 0, 1, 1), np.nan), None,
     "non-finite"),
    ("nan-mu-anchor", None, lambda m: m["constants"].__setitem__("mu_anchor", float("nan")),
     "mu_anchor"),
    ("inf-scale", None, lambda m: m["input"].__setitem__("scale", float("inf")), "scale"),
    ("tiny-scale", None, lambda m: m["input"].__setitem__("scale", 1e-300), "scale"),
    ("huge-scale", None, lambda m: m["input"].__setitem__("scale", 1e300), "scale"),
    ("string-constant", None, lambda m: m["constants"].__setitem__("window", "7"), "window"),
])
def test_tampered_models_are_refused_not_an_all_invalid_frame(tmp_path, name, edit_tensors,
                                                              edit_meta, message):
    """These loaded and gave exit 0 with an all-invalid frame."""
    path = _tamper(tmp_path, name, edit_tensors, edit_meta)
    io.write_frame(tmp_path / "f.exr", sensor_frame())
    code, _, err = cli("denoise", tmp_path / "f.exr", "-o", tmp_path / "out", "--model", path)
    assert_one_line_error(code, err, message)
    assert not (tmp_path / "out").exists()


def test_paper_model_with_absurd_stage_counts_is_refused_at_once(tmp_path):
    path = _tamper(tmp_path, "stages", arch="giga-tof-paper",
                   edit_tensors=lambda t: t.__setitem__("glr.lam", np.zeros((99999, 2),
                                                                             np.float32)),
                   edit_meta=lambda m: m["constants"].update(stages=100000,
                                                             inner_iterations=100000))
    np.save(tmp_path / "x.npy", np.zeros((2, 8, 8), np.float32))
    t0 = time.perf_counter()
    code, _, err = cli("denoise", tmp_path / "x.npy", "-o", tmp_path / "out", "--model", path)
    assert_one_line_error(code, err, "constant stages")
    assert time.perf_counter() - t0 < 30


def test_pickle_checkpoint_as_model_says_import_it(tmp_path):
    import torch
    ckpt = tmp_path / "glrun.pth"
    torch.save({"model_state_dict": {"w": torch.zeros(2)}}, ckpt)
    np.save(tmp_path / "x.npy", np.zeros((2, 8, 8), np.float32))
    code, _, err = cli("denoise", tmp_path / "x.npy", "-o", tmp_path / "out", "--model", ckpt)
    assert_one_line_error(code, err, "PyTorch pickle checkpoint")
    assert "giga-tof import" in err


@pytest.mark.parametrize("magnitude", [1e19, 1e30, 1e37])
def test_huge_finite_network_space_values_are_refused(tmp_path, models, rt, magnitude):
    """They gave an all-NaN output with exit 0 (the attention's products overflow)."""
    x = (np.random.default_rng(0).standard_normal((2, 16, 16)) * magnitude).astype(np.float32)
    assert np.all(np.isfinite(x))
    with Engine(models["giga-tof"].path, device=rt) as engine, \
            pytest.raises(InputError, match="range"):
        engine.denoise_iq(x)
    np.save(tmp_path / "x.npy", x)
    code, _, err = cli("denoise", tmp_path / "x.npy", "-o", tmp_path / "out", "--model",
                       models["giga-tof"].path)
    assert_one_line_error(code, err, "x.npy")
    assert not list(tmp_path.glob("out/*.npy"))


def test_largest_accepted_network_values_give_finite_output(rt):
    from giga_tof_cl.modelfile import MAX_NETWORK_IQ
    x = np.random.default_rng(1).uniform(-1, 1, (2, 16, 24)).astype(np.float32)
    x *= np.float32(MAX_NETWORK_IQ) / np.abs(x).max()
    for model in ("glrun-dvtof", "giga-tof-dvtof", "giga-tof-paper-dvtof"):
        with Engine(model, device=rt) as engine:
            assert np.all(np.isfinite(engine.denoise_iq(x))), model


# ---------------------------------------------------------------- messages

TYPE_NAME = re.compile(r"\b[A-Z]\w*(Error|Exception)\b|Errno")


def assert_plain_line(code, err, *patterns):
    """One line, no Python type names (the form docs/CLI.md calls a bug)."""
    assert_one_line_error(code, err)
    assert not TYPE_NAME.search(err), err
    for pattern in patterns:
        assert pattern in err, err


@pytest.fixture
def mounted(tmp_path):
    """mount(size_kb, read_only) -> a fresh tmpfs (skips where mounting is not allowed)."""
    points = []

    def mount(size_kb, read_only=False):
        point = tmp_path / f"fs{len(points)}"
        point.mkdir()
        opts = f"size={size_kb}k" + (",ro" if read_only else "")
        if subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(point)],
                          capture_output=True, check=False).returncode != 0:
            pytest.skip("cannot mount a tmpfs here")
        points.append(point)
        return point

    yield mount
    for point in points:
        subprocess.run(["umount", str(point)], check=False)


def test_messages_of_bad_paths_name_no_python_types(tmp_path, models):
    glrun = models["glrun"].path
    (tmp_path / "zero.npz").write_bytes(b"")
    code, _, err = cli("denoise", tmp_path / "zero.npz", "-o", tmp_path / "o1", "--model", glrun)
    assert_plain_line(code, err, "zero.npz")
    io.write_frame(tmp_path / "f.exr", sensor_frame())
    (tmp_path / "a-file").write_text("")
    code, _, err = cli("denoise", tmp_path / "f.exr", "-o", tmp_path / "a-file", "--model", glrun)
    assert_plain_line(code, err, "a-file is a file")
    code, _, err = cli("denoise", tmp_path / "f.exr", "-o", "/proc/giga-tof-x", "--model", glrun)
    assert_plain_line(code, err, "/proc/giga-tof-x")
    code, _, err = cli("denoise", tmp_path / "f.exr", "-o", tmp_path / "a-file" / "sub",
                       "--model", glrun)
    assert_plain_line(code, err, "a-file is a file")
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    code, _, err = cli("denoise", tmp_path / "f.exr", "-o", tmp_path / "dangling", "--model", glrun)
    assert_plain_line(code, err, "dangling is a broken symbolic link")
    np.save(tmp_path / "scalar.npy", np.float32(1))
    code, _, err = cli("denoise", tmp_path / "scalar.npy", "-o", tmp_path / "o2", "--model",
                       models["giga-tof"].path)
    assert_plain_line(code, err, "scalar.npy", "has shape ()")
    assert not (tmp_path / "o1").exists() and not (tmp_path / "o2").exists()


@pytest.mark.parametrize("suffix", [".exr", ".npy"])
def test_full_disk_names_the_file_and_leaves_nothing(tmp_path, models, mounted, suffix):
    out = mounted(16)
    (out / "filler").write_bytes(b"\0" * 8192)
    src = tmp_path / f"big{suffix}"
    if suffix == ".npy":
        np.save(src, np.random.default_rng(0).standard_normal((2, 64, 96)).astype(np.float32))
    else:
        io.write_frame(src, sensor_frame(64, 96))
    code, _, err = cli("denoise", src, "-o", out, "--model", models["glrun"].path)
    assert_plain_line(code, err, f"cannot write {out / 'big'}", "no space left on device")
    assert sorted(p.name for p in out.iterdir()) == ["filler"]


def test_a_frame_whose_outputs_fail_part_way_leaves_none_of_them(tmp_path, models, monkeypatch):
    """A full disk at the EXR (written last) left the frame's png16 and preview behind."""
    from giga_tof_cl import writers
    from giga_tof_cl.errors import OutputError

    (tmp_path / "in").mkdir()
    for i in range(2):
        io.write_frame(tmp_path / "in" / f"f{i}.exr", sensor_frame(seed=i))
    exr = io.write_result_exr
    frames = []

    def disk_full_at_the_second(path, *a, **kw):
        frames.append(path)
        if len(frames) == 2:
            raise OutputError(f"cannot write {path}: no space left on device")
        return exr(path, *a, **kw)

    monkeypatch.setattr(writers.io, "write_result_exr", disk_full_at_the_second)
    out = tmp_path / "out"
    code, _, err = cli("denoise", tmp_path / "in", "-o", out, "--model", models["glrun"].path,
                       "--write", "exr,png16,preview")
    assert_plain_line(code, err, f"cannot write {out / 'f1.exr'}", "no space left on device")
    assert sorted(p.name for p in out.iterdir()) == [
        RECORD_NAME, "f0.depth.png", "f0.exr", "f0.preview.png"]


@pytest.mark.parametrize("suffix", [".exr", ".npy"])
def test_write_failure_without_errno_names_the_file(tmp_path, models, monkeypatch, suffix):
    """numpy's short write ('N requested and M written') and OpenEXR's RuntimeError carry
    no errno; the message still names the file and the cause."""
    import OpenEXR

    def short_write(self, *a, **kw):
        raise RuntimeError(f"Failed to write pixel data to image file \"{a[0]}\". "
                           f"No space left on device.")

    def short_save(fh, *a, **kw):
        fh.write(b"\x93NUMPY")
        raise OSError("115200 requested and 89056 written")

    src = tmp_path / f"in{suffix}"
    if suffix == ".npy":
        np.save(src, np.zeros((2, 8, 8), np.float32))
    else:
        io.write_frame(src, sensor_frame())
    monkeypatch.setattr(OpenEXR.File, "write", short_write)
    monkeypatch.setattr(np, "save", short_save)
    monkeypatch.setattr(io, "_free_bytes", lambda folder: 0)
    out = tmp_path / "out"
    out.mkdir()
    code, _, err = cli("denoise", src, "-o", out, "--model", models["glrun"].path)
    assert_plain_line(code, err, f"cannot write {out / 'in'}", "no space left on device")
    assert [p.name for p in out.iterdir()] == []


def test_read_only_output_file_system(tmp_path, models, mounted):
    out = mounted(64, read_only=True)
    io.write_frame(tmp_path / "f.exr", sensor_frame())
    for target in (out, out / "sub"):
        code, _, err = cli("denoise", tmp_path / "f.exr", "-o", target, "--model",
                           models["glrun"].path)
        assert_plain_line(code, err, str(target), "read-only file system")


def test_profile_plot_without_matplotlib_is_one_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)     # import fails as if absent
    t0 = time.perf_counter()
    code, _, err = cli("profile", "--plot", "/nonexistent/p.png", "--size", "16x16",
                       "--frames", "1")
    assert_plain_line(code, err, "matplotlib")
    assert time.perf_counter() - t0 < 20                  # refused before profiling


def _cli_process(*args):
    return subprocess.run([sys.executable, "-m", "giga_tof_cl", *map(str, args)],
                          capture_output=True, text=True, check=False, timeout=600)


def _library_lines(err):
    return [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip() and "%|" not in ln]


def _damaged_chunk_table(raw) -> bytes:
    """An EXR whose chunk offset table (right after the header) is zeroed."""
    raw = bytearray(raw)
    at = raw.index(b"scanlineimage") + len(b"scanlineimage") + 1
    raw[at:at + 16] = bytes(16)
    return bytes(raw)


def test_corrupt_and_truncated_exr_print_one_line_naming_the_file(tmp_path):
    """OpenEXR prints its own messages (on stdout and stderr, from C): a corrupt EXR gave
    3 lines ending in a misleading 'file has 0 parts', a truncated one 2."""
    raw = bytearray(_valid_bytes(".exr"))
    (tmp_path / "truncated.exr").write_bytes(bytes(raw[:len(raw) // 2]))
    at = raw.index(b"frequencies_hz")
    corrupt = bytes(raw[:at + 40]) + b"\x7f" * 64 + bytes(raw[at + 104:])
    (tmp_path / "corrupt.exr").write_bytes(corrupt)
    (tmp_path / "chunk.exr").write_bytes(_damaged_chunk_table(raw))
    for name in ("truncated.exr", "corrupt.exr", "chunk.exr"):
        p = _cli_process("denoise", tmp_path / name, "-o", tmp_path / f"out-{name}",
                         "--model", "glrun-dvtof")
        assert p.returncode == 1 and p.stdout == "", (p.stdout, p.stderr)
        lines = _library_lines(p.stderr)
        assert len(lines) == 1 and name in lines[0] and "parts" not in lines[0], p.stderr


def test_bad_frame_mid_folder_prints_one_line(tmp_path):
    seq = tmp_path / "seq"
    seq.mkdir()
    for k in range(6):
        io.write_frame(seq / f"f{k}.exr", sensor_frame(seed=k))
    (seq / "f3.exr").write_bytes(_damaged_chunk_table((seq / "f3.exr").read_bytes()))
    p = _cli_process("denoise", seq, "-o", tmp_path / "out", "--model", "glrun-dvtof")
    assert p.returncode == 1
    lines = _library_lines(p.stderr)
    assert len(lines) == 1 and "f3.exr" in lines[0], p.stderr
    assert sorted(q.name for q in (tmp_path / "out").glob("*.exr")) == [f"f{k}.exr"
                                                                       for k in range(3)]


# ---------------------------------------------------------------- signals and --resume

def _stream_folder(tmp_path, kind, n):
    rng = np.random.default_rng(0)
    seq = tmp_path / "seq"
    seq.mkdir()
    frames = []
    for i in range(n):
        if kind == "npy":
            frames.append((0.5 * rng.standard_normal((2, 96, 128))).astype(np.float32))
            np.save(seq / f"f{i}.npy", frames[-1])
        else:
            frames.append(sensor_frame(96, 128, seed=i))
            io.write_frame(seq / f"f{i}.exr", frames[-1])
    return seq, frames


def _interrupt_after_first_output(cmd, out, sig, n):
    """Start cmd, wait for its first output file (however long the machine takes to get
    there: a concrete event, not a sleep), then send `sig`."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        while not [p for p in out.glob("f*") if not p.name.startswith(".")]:
            assert proc.poll() is None, proc.communicate()[1]
            time.sleep(0.01)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
    done = sorted(p for p in out.iterdir() if not p.name.startswith("."))
    assert len(done) < n, "the run ended before the signal arrived"
    return proc.returncode, err, done


@pytest.mark.parametrize("sig,code,kind", [(signal.SIGINT, 130, "npy"),
                                           (signal.SIGTERM, 143, "exr"),
                                           (signal.SIGHUP, 129, "exr")])
def test_signal_leaves_no_partial_file_and_resume_completes(tmp_path, models, sig, code, kind):
    """SIGTERM and SIGHUP end a run like Ctrl-C: finished outputs stay, whole; no
    temporary file, no lock; --resume then completes, equal to an uninterrupted run."""
    n = 60
    seq, frames = _stream_folder(tmp_path, kind, n)
    out = tmp_path / "out"
    model = models["giga-tof"].path
    cmd = [sys.executable, "-m", "giga_tof_cl", "-q", "denoise", str(seq), "-o", str(out),
           "--model", str(model)]
    rc, err, done = _interrupt_after_first_output(cmd, out, sig, n)
    assert rc == code, err
    assert err.strip().splitlines()[-1].startswith("error: interrupted"), err
    hidden = [p.name for p in out.iterdir() if p.name.startswith(".")]
    assert hidden in ([], [RECORD_NAME]), f"left behind: {hidden}"
    for p in done:                                     # every file there is complete
        if kind == "npy":
            assert np.load(p).shape == (2, 96, 128)
        else:
            assert io.read_exr(p)[0]["depth"].shape == (96, 128)
    rc, _, err = cli("-q", "denoise", seq, "-o", out, "--model", model, "--resume")
    assert rc == 0, err
    with Engine(model) as engine:
        for i, x in enumerate(frames):
            if kind == "npy":
                assert np.array_equal(np.load(out / f"f{i}.npy"), engine.denoise_iq(x)), i
            else:
                want = engine.denoise(x)["depth"]
                assert np.array_equal(io.read_exr(out / f"f{i}.exr")[0]["depth"], want), i
    before = {p: p.stat().st_mtime_ns for p in out.iterdir()}
    rc, out_text, _ = cli("denoise", seq, "-o", out, "--model", model, "--resume")
    assert rc == 0 and "nothing to do" in out_text
    assert {p: p.stat().st_mtime_ns for p in out.iterdir()} == before


TERM = (143, "error: interrupted (SIGTERM)")
INT = (130, "error: interrupted")


@pytest.mark.parametrize("signals,endings", [
    ([(signal.SIGTERM, 0.02), (signal.SIGTERM, 0.05), (signal.SIGTERM, 0.2)], [TERM]),
    # both may be pending at once, and Python takes the lower number first
    ([(signal.SIGTERM, 0.001), (signal.SIGINT, 0.05)], [TERM, INT]),
])
def test_repeated_signals_still_end_cleanly(tmp_path, models, signals, endings):
    """A second and third SIGTERM during the cleanup (or the interpreter's exit) killed
    the process; SIGINT right after SIGTERM printed Python's 'Signal 15 ignored due to
    race condition' traceback. After the first signal, the others are ignored."""
    seq, _ = _stream_folder(tmp_path, "exr", 40)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "giga_tof_cl", "-q", "denoise", str(seq),
                             "-o", str(out), "--model", str(models["giga-tof"].path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        while not list(out.glob("f*.exr")):
            assert proc.poll() is None, proc.communicate()[1]
            time.sleep(0.01)
        for sig, pause in signals:
            proc.send_signal(sig)
            time.sleep(pause)
        _, err = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert (proc.returncode, err.strip()) in endings, err
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] in ([], [RECORD_NAME])


def test_sigterm_during_a_cold_kernel_build_is_one_line_and_removes_the_folder(tmp_path):
    """The signal waits for the build in progress (third-party code cut in two printed
    'Exception ignored ...' tracebacks); nothing was written, so the folder goes too."""
    np.save(tmp_path / "x.npy", np.zeros((2, 16, 16), np.float32))
    cache = tmp_path / "cache"
    env = {**os.environ, "GIGA_TOF_CACHE_DIR": str(cache),
           "POCL_CACHE_DIR": str(tmp_path / "pocl"), "XDG_CACHE_HOME": str(tmp_path / "xdg")}
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "giga_tof_cl", "-q", "denoise",
                             str(tmp_path / "x.npy"), "-o", str(out), "--model",
                             "giga-tof-dvtof"], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    err = _sigterm_once(proc, lambda: list(cache.glob("*.bin")))   # the first program is built
    assert proc.returncode == 143, err
    assert err.strip().splitlines() == ["error: interrupted (SIGTERM)"], err
    assert not out.exists()
    assert not [p for p in cache.iterdir() if p.name.startswith(".")]


def _sigterm_once(proc, ready) -> str:
    """SIGTERM `proc` as soon as ready() is true (it must still run then); -> its stderr."""
    try:
        while not ready():
            assert proc.poll() is None, proc.communicate()[1]
            time.sleep(0.01)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
    return err


def test_synth_dataset_sigterm_leaves_no_partial_folder(tmp_path):
    out = tmp_path / "data"
    cmd = [sys.executable, "-m", "giga_tof_cl", "-q", "synth-dataset", str(out), "--scenes", "2",
           "--test-scenes", "1", "--paths", "1", "--frames", "40", "--size", "64x48"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err = _sigterm_once(proc, lambda: list(tmp_path.glob(".*partial*/**/*.exr")))  # a frame
    assert proc.returncode == 143, err
    assert list(tmp_path.iterdir()) == [], "a partial folder was left"


# ---------------------------------------------------------------- long streams

def rss_bytes():
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


@pytest.mark.slow
def test_thousand_frame_stream_has_flat_memory(rt, models, capsys):
    frames = [sensor_frame(120, 160, seed) for seed in range(4)]
    figures = {}
    with Engine(models["giga-tof"].path, device=rt) as engine:
        for t in range(1, 1001):
            engine.denoise(frames[t % 4])
            if t in (100, 1000):
                figures[t] = (rss_bytes(), rt.allocated_bytes, rt.live_buffers)
    with capsys.disabled():
        print(f"\n1000-frame stream 160x120 giga-tof: RSS {figures[100][0] / 2**20:.1f} MiB at "
              f"frame 100, {figures[1000][0] / 2**20:.1f} MiB at 1000; device "
              f"{figures[100][1] / 2**20:.2f} / {figures[1000][1] / 2**20:.2f} MiB")
    assert figures[1000][1:] == figures[100][1:]          # device: not one byte more
    assert figures[1000][0] - figures[100][0] < 16 * 2**20  # host: no per-frame growth


# ---------------------------------------------------------------- security

def _calls(path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            base = node.func.value
            base_name = base.id if isinstance(base, ast.Name) else getattr(base, "attr", None)
            yield base_name, node.func.attr, {k.arg: k.value for k in node.keywords}, node.lineno


def _sources():
    return [p for d in ("giga_tof_cl", "training", "bench") for p in (REPO / d).rglob("*.py")]


def test_nothing_unpickles():
    problems = []
    for path in _sources():
        for base, attr, kw, line in _calls(path):
            where = f"{path.relative_to(REPO)}:{line}"
            if base in ("np", "numpy") and attr == "load":
                v = kw.get("allow_pickle")
                if not (isinstance(v, ast.Constant) and v.value is False):
                    problems.append(f"{where}: np.load without allow_pickle=False")
            if base == "torch" and attr == "load":
                v = kw.get("weights_only")
                if not (isinstance(v, ast.Constant) and v.value is True):
                    problems.append(f"{where}: torch.load without weights_only=True")
            if base in ("pickle", "cPickle", "dill", "joblib") and attr in ("load", "loads", "Unpickler"):
                problems.append(f"{where}: {base}.{attr}")
        if path.is_relative_to(REPO / "giga_tof_cl"):
            text = path.read_text()
            # the torch-side commands (train, import) import torch when they run
            torch_ok = path.is_relative_to(REPO / "giga_tof_cl" / "cli")
            for banned in ("import pickle",) + (() if torch_ok else ("import torch", "from torch")):
                if banned in text:
                    problems.append(f"{path.relative_to(REPO)}: '{banned}' in the engine")
    assert not problems, "\n".join(problems)


def test_engine_cli_does_not_import_torch(tmp_path, models):
    np.save(tmp_path / "x.npy", np.zeros((2, 8, 8), np.float32))
    code = ("import sys\nfrom giga_tof_cl.cli import main\n"
            "try:\n    main(sys.argv[1:])\nexcept SystemExit as e:\n    assert e.code == 0, e.code\n"
            "assert 'torch' not in sys.modules, 'torch imported'\n")
    r = subprocess.run([sys.executable, "-c", code, "-q", "denoise", str(tmp_path / "x.npy"),
                        "-o", str(tmp_path / "out"), "--model", str(models["glrun"].path)],
                       capture_output=True, text=True, check=False, timeout=300,
                       env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode == 0, r.stderr
