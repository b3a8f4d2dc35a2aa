"""File formats: EXR, npy/npz, FLAT raw, sequences, atomic writes, and their bad inputs."""
import os

import numpy as np
import pytest

from giga_tof_cl import io
from giga_tof_cl.errors import InputError, OutputError
from giga_tof_cl.tof import PRESETS

DVTOF = PRESETS["dvtof"].frequencies_hz


def make_frame(h=12, w=20, freqs=DVTOF, seed=0):
    rng = np.random.default_rng(seed)
    iq = rng.normal(0, 1500, (len(freqs), 2, h, w)).astype(np.float32)
    iq[0, 0, 0, 0] = np.nan  # readers pass NaN through
    channels = {"depth": rng.uniform(0, 10, (h, w)).astype(np.float32),
                "valid": (rng.random((h, w)) > 0.5).astype(np.float32),
                "gt.flow.u": rng.normal(size=(h, w)).astype(np.float32)}
    return io.Frame(iq, freqs, channels)


def assert_frames_equal(a, b):
    np.testing.assert_array_equal(a.iq, b.iq)  # NaN == NaN here
    assert a.frequencies_hz == b.frequencies_hz
    assert sorted(a.channels) == sorted(b.channels)
    for name in a.channels:
        np.testing.assert_array_equal(a.channels[name], b.channels[name])


def leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


# --- EXR -------------------------------------------------------------------------------------

def test_exr_frame_round_trip_is_bit_exact(tmp_path):
    frame = make_frame()
    frame.iq[1, 1, 3, 4] = -0.0
    frame.iq[2, 0, 5, 6] = 1e-40  # a float32 denormal survives too
    path = tmp_path / "frame.exr"
    io.write_frame(path, frame)
    back = io.read_frame(path)
    assert back.iq.dtype == np.float32
    assert back.iq.view(np.uint32).tobytes() == frame.iq.view(np.uint32).tobytes()
    assert_frames_equal(back, frame)
    assert back.frequencies_hz == DVTOF  # float64 frequencies round-trip exactly


def test_exr_channel_names_and_attrs(tmp_path):
    path = tmp_path / "frame.exr"
    io.write_frame(path, make_frame())
    channels, attrs = io.read_exr(path)
    assert {"f0.I", "f0.Q", "f1.I", "f1.Q", "f2.I", "f2.Q", "depth", "valid",
            "gt.flow.u"} == set(channels)
    assert [float(s) for s in attrs["frequencies_hz"].split(",")] == list(DVTOF)


def test_exr_half_channels_within_half_precision(tmp_path):
    rng = np.random.default_rng(1)
    full = rng.uniform(-100, 100, (9, 11)).astype(np.float32)
    halfc = rng.uniform(0, 10, (9, 11)).astype(np.float32)
    path = tmp_path / "h.exr"
    io.write_exr(path, {"a": full, "b": halfc}, half=("b",), attrs={"note": "x", "n": 3})
    channels, attrs = io.read_exr(path)
    np.testing.assert_array_equal(channels["a"], full)
    assert channels["b"].dtype == np.float32
    np.testing.assert_allclose(channels["b"], halfc, rtol=2 ** -11)
    assert not np.array_equal(channels["b"], halfc)  # it really was stored as half
    assert attrs["note"] == "x" and attrs["n"] == 3


@pytest.mark.parametrize("compression", io.EXR_COMPRESSIONS)
def test_exr_compressions_round_trip(tmp_path, compression):
    rng = np.random.default_rng(2)
    full = rng.uniform(-100, 100, (19, 11)).astype(np.float32)
    halfc = rng.normal(0, 3000, (19, 11)).astype(np.float16)
    path = tmp_path / "c.exr"
    io.write_exr(path, {"a": full, "b": halfc}, half=("b",), compression=compression)
    channels, _ = io.read_exr(path)
    np.testing.assert_array_equal(channels["b"], halfc.astype(np.float32))
    if compression == "pxr24":  # float32 rounded to 16 significant bits, never more
        np.testing.assert_allclose(channels["a"], full, rtol=2 ** -16)
    else:
        np.testing.assert_array_equal(channels["a"], full)
    with pytest.raises(InputError, match="compression"):
        io.write_exr(tmp_path / "x.exr", {"a": full}, compression="lzw")


def test_zip_compression_level_trades_size_and_stays_lossless(tmp_path):
    y, x = np.mgrid[:64, :96]
    noisy = (1000 * np.sin(x / 7.0) * np.cos(y / 5.0)
             + np.random.default_rng(3).normal(0, 3, x.shape)).astype(np.float16)
    sizes = {}
    try:
        for level in (1, 9):
            assert io.set_zip_compression_level(level)
            path = tmp_path / f"l{level}.exr"
            io.write_exr(path, {"a": noisy}, half=("a",))
            np.testing.assert_array_equal(io.read_exr(path)[0]["a"], noisy.astype(np.float32))
            sizes[level] = path.stat().st_size
    finally:
        io.set_zip_compression_level(4)  # OpenEXR's default
    assert sizes[9] < sizes[1]
    for bad in (0, 10, 2.5, "1"):
        with pytest.raises(InputError, match="level"):
            io.set_zip_compression_level(bad)


def test_exr_writer_rejects_bad_channels(tmp_path):
    path = tmp_path / "bad.exr"
    with pytest.raises(InputError, match="shape"):
        io.write_exr(path, {"a": np.zeros((2, 3)), "b": np.zeros((3, 2))})
    with pytest.raises(InputError, match=r"\(H, W\)"):
        io.write_exr(path, {"a": np.zeros((2, 3, 4))})
    with pytest.raises(InputError, match="numeric"):
        io.write_exr(path, {"a": np.array([["x"]])})
    with pytest.raises(InputError, match="reserved"):
        io.write_exr(path, {"a": np.zeros((2, 2))}, attrs={"compression": 1})
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("damage", ["truncate-header", "truncate-half", "garbage", "flip-data"])
def test_damaged_exr_gives_one_input_error(tmp_path, damage):
    path = tmp_path / "frame.exr"
    io.write_frame(path, make_frame(h=40, w=48))
    data = bytearray(path.read_bytes())
    if damage == "truncate-header":
        data = data[:100]
    elif damage == "truncate-half":
        data = data[:len(data) // 2]
    elif damage == "garbage":
        data = bytearray(b"not an exr file at all" * 10)
    else:
        data[len(data) // 2:len(data) // 2 + 64] = b"\xff" * 64
    path.write_bytes(bytes(data))
    with pytest.raises(InputError, match="frame.exr"):
        io.read_frame(path)


def test_exr_without_iq_channels_is_rejected(tmp_path):
    path = tmp_path / "d.exr"
    io.write_exr(path, {"depth": np.zeros((4, 4))})
    with pytest.raises(InputError, match="no I/Q channels"):
        io.read_frame(path)
    io.write_exr(path, {"f0.I": np.zeros((4, 4)), "f0.Q": np.zeros((4, 4)),
                        "f1.I": np.zeros((4, 4))})
    with pytest.raises(InputError, match="f1.Q"):
        io.read_frame(path)


def test_exr_frequency_count_mismatch_is_rejected(tmp_path):
    path = tmp_path / "f.exr"
    io.write_exr(path, {"f0.I": np.zeros((4, 4)), "f0.Q": np.zeros((4, 4))},
                 attrs={"frequencies_hz": "40e6,30e6"})
    with pytest.raises(InputError, match="frequencies"):
        io.read_frame(path)
    io.write_exr(path, {"f0.I": np.zeros((4, 4)), "f0.Q": np.zeros((4, 4))},
                 attrs={"frequencies_hz": "forty"})
    with pytest.raises(InputError, match="comma-separated"):
        io.read_frame(path)


# --- npz / npy -------------------------------------------------------------------------------

def test_npz_frame_round_trip(tmp_path):
    frame = make_frame(freqs=(80e6, 16e6, 120e6))
    path = tmp_path / "frame.npz"
    io.write_frame(path, frame)
    with np.load(path) as z:
        assert {"iq", "frequencies_hz", "depth", "valid", "gt.flow.u"} == set(z.files)
        assert z["iq"].shape == (3, 2, 12, 20)
    assert_frames_equal(io.read_frame(path), frame)


def test_npy_frame_takes_given_frequencies_and_never_guesses(tmp_path):
    frame = make_frame()
    path = tmp_path / "iq.npy"
    io.write_npy(path, frame.iq)
    with pytest.raises(InputError, match="--sensor NAME|FILE or --frequencies"):
        io.read_frame(path)                    # 3 frequencies are not taken to be dvtof's
    back = io.read_frame(path, frequencies_hz=DVTOF)
    np.testing.assert_array_equal(back.iq, frame.iq)
    assert back.frequencies_hz == DVTOF
    one = tmp_path / "one.npy"
    io.write_npy(one, frame.iq[0])  # (2, H, W)
    assert io.read_frame(one, frequencies_hz=(20e6,)).iq.shape == (1, 2, 12, 20)
    with pytest.raises(InputError, match="--frequencies"):
        io.read_frame(one)


@pytest.mark.parametrize("suffix", [".npy", ".npz"])
def test_truncated_numpy_files_give_input_error(tmp_path, suffix):
    path = tmp_path / f"frame{suffix}"
    if suffix == ".npy":
        io.write_npy(path, make_frame().iq)
    else:
        io.write_frame(path, make_frame())
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])
    with pytest.raises(InputError, match=f"frame\\{suffix}"):
        io.read_frame(path)


def test_wrong_typed_and_shaped_numpy_frames_are_rejected(tmp_path):
    path = tmp_path / "bad.npy"
    io.write_npy(path, np.zeros((3, 4, 5), np.float32))
    with pytest.raises(InputError, match=r"\(F, 2, H, W\)"):
        io.read_frame(path)
    io.write_npy(path, np.array(["a", "b"]))
    with pytest.raises(InputError):
        io.read_frame(path)
    npz = tmp_path / "bad.npz"
    io.write_npz(npz, {"depth": np.zeros((4, 4))})
    with pytest.raises(InputError, match="no 'iq'"):
        io.read_frame(npz)
    io.write_npz(npz, {"iq": np.zeros((3, 2, 4, 4)), "frequencies_hz": np.array(DVTOF),
                       "depth": np.zeros((5, 4))})
    with pytest.raises(InputError, match="depth"):
        io.read_frame(npz)
    pickled = tmp_path / "obj.npy"
    np.save(pickled, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match="obj.npy"):
        io.read_frame(pickled)


def test_missing_file_and_unknown_format(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        io.read_frame(tmp_path / "absent.exr")
    other = tmp_path / "frame.png"
    other.write_bytes(b"x")
    with pytest.raises(InputError, match="unsupported"):
        io.read_frame(other)
    with pytest.raises(InputError, match="written as"):
        io.write_frame(tmp_path / "frame.png", make_frame())


def test_a_fifo_or_device_is_not_read_as_a_frame(tmp_path):
    """Reading one would block or never end; it was reported as missing."""
    import os

    os.mkfifo(tmp_path / "pipe.npz")
    (tmp_path / "zero.raw").symlink_to("/dev/zero")
    (tmp_path / "folder.exr").mkdir()
    for name in ("pipe.npz", "zero.raw", "folder.exr"):
        with pytest.raises(InputError, match=f"{name}: not a regular file"):
            io.read_frame(tmp_path / name, DVTOF)


# --- FLAT raw --------------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", ["float32", "int32"])
def test_flat_reader_layout_on_a_file_the_test_writes(tmp_path, dtype):
    h, w = 424, 512
    rng = np.random.default_rng(2)
    raw = rng.integers(-3000, 3000, (h, w, 9)).astype(dtype)  # (424, 512, 9), C order
    path = tmp_path / "1520215621736999"  # FLAT names files by timestamp, no suffix
    raw.astype("<" + np.dtype(dtype).str[1:]).tofile(path)
    with pytest.raises(InputError, match="--frequencies"):
        io.read_flat(path, dtype=dtype)        # FLAT stores no frequencies: never guessed
    frame = io.read_flat(path, dtype=dtype, frequencies_hz=DVTOF)
    assert frame.iq.shape == (3, 2, h, w) and frame.iq.dtype == np.float32
    for g in range(3):
        np.testing.assert_array_equal(frame.iq[g, 0], raw[:, :, 3 * g + 1])  # I
        np.testing.assert_array_equal(frame.iq[g, 1], raw[:, :, 3 * g])  # Q
        np.testing.assert_array_equal(frame.channels[f"f{g}.amplitude"], raw[:, :, 3 * g + 2])
    assert frame.frequencies_hz == DVTOF
    # read_frame dispatches suffix-less files to the FLAT reader
    np.testing.assert_array_equal(io.read_frame(path, DVTOF, flat_dtype=dtype).iq, frame.iq)


@pytest.mark.parametrize("dtype", ["float32", "int32"])
def test_flat_writer_inverts_reader(tmp_path, dtype):
    frame = make_frame(h=8, w=10)
    frame.iq[0, 0, 0, 0] = 5.0
    path = tmp_path / "x.raw"
    io.write_flat(path, frame, dtype=dtype)
    back = io.read_flat(path, dtype=dtype, width=10, height=8, frequencies_hz=DVTOF)
    want = np.rint(frame.iq) if dtype == "int32" else frame.iq
    np.testing.assert_array_equal(back.iq, want)


def test_flat_reader_checks_size_exactly(tmp_path):
    path = tmp_path / "short.bin"
    np.zeros(424 * 512 * 9 - 1, np.float32).tofile(path)
    expected = 424 * 512 * 9 * 4
    with pytest.raises(InputError, match=f"needs {expected} bytes, found {expected - 4}"):
        io.read_flat(path)
    with pytest.raises(InputError, match="dtype"):
        io.read_flat(path, dtype="float64")


# --- sequences and atomic writes ------------------------------------------------------------

def test_list_frames_natural_order_skips_hidden_files_and_folders(tmp_path):
    names = ["frame10.exr", "frame2.exr", "frame1.exr", "Frame3.npz", "frame21.npy",
             "frame4.raw", "notes.txt", ".frame0.tmp-1-ab.exr"]
    for n in names:
        (tmp_path / n).write_bytes(b"")
    (tmp_path / "sub.exr").mkdir()
    files, skipped = io.list_frames(tmp_path)
    assert [p.name for p in files] == ["frame1.exr", "frame2.exr", "Frame3.npz", "frame4.raw",
                                       "frame10.exr", "frame21.npy"]
    assert [p.name for p in skipped] == ["notes.txt"]
    files, skipped = io.list_frames(tmp_path, "flat")      # a named format takes every file
    assert "notes.txt" in [p.name for p in files] and skipped == []


def test_list_frames_bad_folders(tmp_path):
    with pytest.raises(InputError, match="not a folder"):
        io.list_frames(tmp_path / "absent")
    (tmp_path / "notes.txt").write_bytes(b"")
    with pytest.raises(InputError, match="no frames"):
        io.list_frames(tmp_path)


@pytest.mark.parametrize("keep_own", [False, True])
def test_stale_temp_files_are_gone_writers_and_this_process_unless_kept(tmp_path, keep_own,
                                                                        dead_pid):
    dead = dead_pid
    names = {"dead": f".f1.tmp-{dead}-0badc0de.npy", "cache": f".{'0' * 64}.tmp-{dead}-0123abcd",
             "own": f".f2.tmp-{os.getpid()}-12345678.exr",
             "live": f".f3.tmp-{os.getppid()}-12345678.exr", "frame": "f4.npy"}
    for n in names.values():
        (tmp_path / n).write_bytes(b"")
    (tmp_path / f".f5.tmp-{dead}-abcdef01.npy").symlink_to(tmp_path / names["frame"])
    io.remove_stale_temp_files(tmp_path, keep_own=keep_own)
    left = {p.name for p in tmp_path.iterdir()}
    kept = {"live", "frame"} | ({"own"} if keep_own else set())
    assert left == {names[k] for k in kept} | {f".f5.tmp-{dead}-abcdef01.npy"}


def test_atomic_write_leaves_nothing_on_exception(tmp_path):
    target = tmp_path / "out.npz"
    with pytest.raises(RuntimeError), io.atomic_write(target) as tmp:
        tmp.write_bytes(b"half a file")
        raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []
    # an existing file survives a failed overwrite untouched
    target.write_bytes(b"old")
    with pytest.raises(KeyboardInterrupt), io.atomic_write(target) as tmp:
        tmp.write_bytes(b"new")
        raise KeyboardInterrupt
    assert target.read_bytes() == b"old" and leftovers(tmp_path) == []


def test_failed_frame_write_leaves_nothing(tmp_path, monkeypatch):
    def broken_savez(fh, **arrays):
        fh.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", broken_savez)
    with pytest.raises(OutputError, match=r"cannot write .*frame\.npz: disk full"):
        io.write_frame(tmp_path / "frame.npz", make_frame())
    assert list(tmp_path.iterdir()) == []


def test_atomic_write_into_missing_folder(tmp_path):
    with pytest.raises(OutputError, match="does not exist"):
        io.write_frame(tmp_path / "nope" / "f.exr", make_frame())


def test_frame_rejects_inconsistent_contents():
    with pytest.raises(InputError, match="frequencies"):
        io.Frame(np.zeros((3, 2, 4, 4)), (40e6,))
    with pytest.raises(InputError, match=r"\(F, 2, H, W\)"):
        io.Frame(np.zeros((3, 3, 4, 4)), DVTOF)
    with pytest.raises(InputError, match="'depth'"):
        io.Frame(np.zeros((3, 2, 4, 4)), DVTOF, {"depth": np.zeros((4, 5))})


def test_atomic_write_gives_the_usual_file_mode_whatever_the_writer_used(tmp_path):
    target = tmp_path / "out.bin"
    with io.atomic_write(target) as tmp:
        fd = os.open(tmp, os.O_CREAT | os.O_WRONLY, 0o600)  # like safetensors' writer
        os.close(fd)
    assert target.stat().st_mode & 0o777 == 0o666 & ~io._UMASK


# ---------------------------------------------------------------- declared sizes

def _npy_header(shape, dtype="<f4") -> bytes:
    import io as pyio
    buf = pyio.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": dtype, "fortran_order": False,
                                              "shape": shape})
    return buf.getvalue()


def test_npz_declaring_a_huge_frame_is_refused_from_its_header(tmp_path):
    """About 1.5 MB of zeros declaring 9000 x 9000 x 3 frequencies: refused before the
    member is decompressed (it grew past 10 GB and crashed the engine)."""
    import time
    import zipfile

    path = tmp_path / "bomb.npz"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z, \
            z.open("iq.npy", "w", force_zip64=True) as fh:
        fh.write(_npy_header((3, 2, 9000, 9000)))
        for _ in range(64):
            fh.write(bytes(1 << 20))              # the start of a 1.9 GB body of zeros
    t0 = time.perf_counter()
    with pytest.raises(InputError, match=r"bomb\.npz: .*\(3, 2, 9000, 9000\).*81,000,000 pixels"):
        io.read_frame(path)
    assert time.perf_counter() - t0 < 1.0


def test_npy_declaring_more_than_it_holds_or_a_huge_frame_is_refused(tmp_path):
    (tmp_path / "huge.npy").write_bytes(_npy_header((2, 20000, 20000)) + bytes(64))
    with pytest.raises(InputError, match="400,000,000 pixels"):
        io.read_npy(tmp_path / "huge.npy")
    (tmp_path / "short.npy").write_bytes(_npy_header((2, 100, 100)) + bytes(1000))
    with pytest.raises(InputError, match="truncated .npy file.*80000 bytes of data, the file "
                                         "has 1000"):
        io.read_npy(tmp_path / "short.npy")


def test_arrays_beyond_the_available_memory_are_refused_before_reading(tmp_path, monkeypatch):
    from giga_tof_cl import runtime
    np.save(tmp_path / "x.npy", np.zeros((2, 64, 64), np.float32))
    io.write_frame(tmp_path / "x.exr", make_frame())
    io.write_frame(tmp_path / "x.npz", make_frame())
    monkeypatch.setattr(runtime, "available_host_memory", lambda: (1024, "a test figure"))
    for name in ("x.npy", "x.exr", "x.npz"):
        with pytest.raises(InputError, match=r"more memory needed.*\(a test figure\)"):
            io.read_frame(tmp_path / name)


def test_exr_declaring_a_huge_data_window_is_refused_from_its_header(tmp_path):
    import struct

    io.write_frame(tmp_path / "f.exr", make_frame())
    raw = bytearray((tmp_path / "f.exr").read_bytes())
    at = raw.index(b"dataWindow\0box2i\0") + len(b"dataWindow\0box2i\0") + 4
    raw[at:at + 16] = struct.pack("<4i", 0, 0, 9999, 9999)
    (tmp_path / "f.exr").write_bytes(bytes(raw))
    with pytest.raises(InputError, match="100,000,000 pixels"):
        io.read_exr(tmp_path / "f.exr")


def test_result_exr_holds_the_result_channels_and_frequencies(tmp_path):
    rng = np.random.default_rng(0)
    result = {"depth": rng.random((4, 5), np.float32), "amplitude": rng.random((4, 5), np.float32),
              "valid": rng.random((4, 5)) > 0.5, "confidence": rng.random((4, 5), np.float32),
              "iq": rng.random((2, 2, 4, 5), np.float32)}
    io.write_result_exr(tmp_path / "r.exr", result, (40e6, 60e6),
                        extra={"gt.depth": result["depth"]}, attrs={"note": "x"})
    channels, attrs = io.read_exr(tmp_path / "r.exr")
    assert set(channels) == {"depth", "amplitude", "valid", "confidence", "gt.depth",
                             "den.f0.I", "den.f0.Q", "den.f1.I", "den.f1.Q"}
    np.testing.assert_array_equal(channels["valid"], result["valid"].astype(np.float32))
    np.testing.assert_array_equal(channels["den.f1.Q"], result["iq"][1, 1])
    assert attrs == {"frequencies_hz": "40000000.0,60000000.0", "note": "x"}


@pytest.mark.parametrize("shape", [(3, 2, 0, 4), (3, 2, 4, 0), (0, 2, 4, 4)])
def test_frame_with_an_empty_dimension_is_an_input_error(tmp_path, shape):
    np.savez(tmp_path / "e.npz", iq=np.ones(shape, np.float32),
             frequencies_hz=np.arange(1, shape[0] + 1) * 1e7)
    with pytest.raises(InputError, match="empty dimension"):
        io.read_frame(tmp_path / "e.npz")
