"""giga_tof_cl.sensors: built-in profiles, profile files, --frequencies parsing, and the
rule that a frame's frequencies are stored or given, never guessed."""
import math

import pytest

from giga_tof_cl import sensors, tof
from giga_tof_cl.errors import InputError


@pytest.mark.parametrize("name", sensors.BUILTIN)
def test_builtin_profiles_load_and_their_range_decodes(name):
    p = sensors.load_profile(name)
    assert p.name == name and p.source == "built-in"
    plan = tof.unwrap_plan(p.frequencies_hz, p.max_range_m)   # within the unambiguous range
    assert plan.max_range == p.max_range_m
    assert (p.depth_convention == "planar") == (p.intrinsics is not None)


def test_builtin_frequencies_equal_the_presets_exactly():
    for name in ("dvtof", "kinect-v2"):
        assert sensors.load_profile(name).frequencies_hz == tof.PRESETS[name].frequencies_hz


def test_single_frequency_decodes_its_unambiguous_range_without_unwrapping():
    p = sensors.load_profile("generic-1f")
    assert math.isclose(p.max_range_m, tof.C_LIGHT / (2 * p.frequencies_hz[0]))
    assert tof.unwrap_plan(p.frequencies_hz, p.max_range_m).num_candidates == 1
    assert sensors.default_max_range((20e6,)) == tof.unit_range(20e6)
    assert sensors.default_max_range(tof.PRESETS["dvtof"].frequencies_hz) == 10.0


def test_profile_file_round_trip_and_clear_errors(tmp_path):
    path = tmp_path / "cam.toml"
    path.write_text('name = "cam"\nfrequencies_hz = [60e6, 100e6]\nwidth = 8\nheight = 6\n'
                    '[intrinsics]\nfx = 5.0\nfy = 5.0\ncx = 3.5\ncy = 2.5\n')
    p = sensors.load_profile(path)
    assert p.frequencies_hz == (60e6, 100e6) and p.depth_convention == "planar"
    assert p.max_range_m == min(10.0, tof.unambiguous_range((60e6, 100e6)))
    for text, message in [
            ("frequencies_hz = [0.0]", "positive"),
            ("name = 'x'", "no frequencies_hz"),
            ("frequencies_hz = [20e6]\nmax_range_m = 9.0", "unambiguous range"),
            ("frequencies_hz = [20e6]\nfrequency = 3", "unknown key"),
            ("frequencies_hz = [20e6]\ndepth_convention = 'planar'", "needs \\[intrinsics\\]"),
            ("frequencies_hz = [20e6]\n[intrinsics]\nfx = 1.0", "lacks fy, cx, cy"),
            ("frequencies_hz = [", "not a TOML")]:
        path.write_text(text)
        with pytest.raises(InputError, match=message):
            sensors.load_profile(path)
    with pytest.raises(InputError, match="neither a built-in sensor"):
        sensors.load_profile(tmp_path / "absent.toml")


def test_frequencies_parse_hz_and_unit_suffixes():
    assert sensors.parse_frequencies("80MHz, 16e6,0.12 GHz") == (80e6, 16e6, 120e6)
    for bad in ("", "abc", "20MHz,-1", "20MHz,20MHz"):
        with pytest.raises(InputError, match="--frequencies"):
            sensors.parse_frequencies(bad)


def test_frame_frequencies_are_stored_or_given_never_guessed():
    dv = tof.PRESETS["dvtof"].frequencies_hz
    with pytest.raises(InputError, match="--sensor NAME|FILE or --frequencies"):
        sensors.frame_frequencies(None, 3, None, "f.npz")
    assert sensors.frame_frequencies(None, 3, dv, "f.npz") == dv
    assert sensors.frame_frequencies(dv, 3, None, "f.exr") == dv
    with pytest.raises(InputError, match="were given"):
        sensors.frame_frequencies(dv, 3, (80e6, 16e6, 120e6), "f.exr")
    with pytest.raises(InputError, match="2 frequencies were given"):
        sensors.frame_frequencies(None, 3, (80e6, 16e6), "f.npz")
