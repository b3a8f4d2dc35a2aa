"""Sensor profiles: what the engine must know about a camera that its frames do not say.

A profile is a small TOML file (docs/FORMATS.md, "Sensor profiles"): modulation
frequencies, the depth range to decode, phase steps, image size and intrinsics (fx, fy,
cx, cy, optional OpenCV distortion), ADC and noise parameters, and the depth convention of
the depth images written for it. Built-ins ship in giga_tof_cl/profiles/ (`BUILTIN`);
`load_profile(NAME|FILE)` reads either. `frame_frequencies` is the one rule for the
frequencies of a frame: stored in the file, else given, else an error naming the options --
never guessed.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from importlib import resources
from pathlib import Path

import numpy as np

from giga_tof_cl import tof
from giga_tof_cl.errors import InputError

BUILTIN = ("dvtof", "kinect-v2", "generic-1f", "generic-2f", "generic-3f")
DEPTH_CONVENTIONS = ("planar", "radial")
#: The options that give a frame its frequencies, named in every error about missing ones.
FREQUENCY_OPTIONS = "--sensor NAME|FILE or --frequencies F1,F2,... (frequencies_hz= in Python)"
_KEYS = {"name", "description", "frequencies_hz", "max_range_m", "phase_steps", "width",
         "height", "depth_convention", "intrinsics", "noise"}
_INTRINSICS_KEYS = {"fx", "fy", "cx", "cy", "distortion"}
_NOISE_KEYS = {"adc_bits", "read_noise_counts", "shot_noise_gain", "saturation_counts"}


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (pixel (u, v) has its centre at (u, v)), for an image of
    width x height; distortion: OpenCV (k1, k2, p1, p2[, k3]) or ()."""
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple = ()


@dataclass(frozen=True)
class Noise:
    adc_bits: int = 12
    read_noise_counts: float = 9.0
    shot_noise_gain: float = 1.2
    saturation_counts: float = 4095.0


@dataclass(frozen=True)
class SensorProfile:
    name: str
    frequencies_hz: tuple
    max_range_m: float
    phase_steps: int = 4
    width: int | None = None
    height: int | None = None
    intrinsics: Intrinsics | None = None
    depth_convention: str = "radial"
    noise: Noise = field(default_factory=Noise)
    description: str = ""
    source: str = "built-in"

    def record(self) -> dict:
        """What an output records about its sensor (JSON-ready)."""
        d = asdict(self)
        d["frequencies_hz"] = list(self.frequencies_hz)
        return d


def default_max_range(freqs) -> float:
    """The decode range for frequencies without a profile: one frequency decodes within
    its unambiguous range c / (2 f) (there is nothing to unwrap); several decode the
    release's 10 m, or their combined unambiguous range where that is shorter."""
    freqs = tuple(freqs)
    if len(freqs) == 1:
        return tof.unit_range(freqs[0])
    return min(tof.DEFAULT_MAX_RANGE, tof.unambiguous_range(freqs))


def decode_range(freqs, max_range=None) -> float:
    """The range a frame of frequencies `freqs` is decoded within: `max_range` (a
    sensor's), else default_max_range."""
    return float(max_range) if max_range else default_max_range(freqs)


def unwrap_iq(iq, freqs, max_range=None):
    """Per-pixel depth of sensor I/Q (F, 2, H, W): (depth, confidence, valid) of
    tof.unwrap, within decode_range(freqs, max_range)."""
    phases, amplitudes = [], []
    for k, f in enumerate(freqs):
        phase, _, amp = tof.iq_to_phase_depth_amplitude(iq[k, 0], iq[k, 1], f)
        phases.append(phase)
        amplitudes.append(amp)
    return tof.unwrap(np.stack(phases), np.stack(amplitudes), freqs,
                      decode_range(freqs, max_range))


def denoise_within_range(engine, frame, max_range=None):
    """engine.denoise(frame) (an Engine or the torch reference) decoded within
    decode_range(frame.frequencies_hz, max_range); a range other than the engine's last
    one rebuilds its depth stage (the depth settings are part of its key)."""
    wanted = decode_range(frame.frequencies_hz, max_range)
    if engine.depth_settings.max_range != wanted:
        engine.depth_settings = replace(engine.depth_settings, max_range=wanted)
    return engine.denoise(frame)


def profile_from_frequencies(freqs) -> SensorProfile:
    """The profile `--frequencies` alone describes: no intrinsics (radial depth)."""
    freqs = check_frequencies(freqs, "--frequencies")
    return SensorProfile("custom", freqs, default_max_range(freqs), source="--frequencies",
                         description="frequencies given on the command line")


def check_frequencies(freqs, where: str) -> tuple:
    try:
        freqs = tuple(float(f) for f in freqs)
    except (TypeError, ValueError):
        raise InputError(f"{where}: frequencies must be numbers of Hz, got {freqs!r}") from None
    if not freqs:
        raise InputError(f"{where}: no frequencies")
    if not all(math.isfinite(f) and f > 0 for f in freqs):
        raise InputError(f"{where}: frequencies must be positive and finite, got {freqs}")
    if len(set(freqs)) != len(freqs):
        raise InputError(f"{where}: frequencies {freqs} repeat one")
    return freqs


def parse_frequencies(text: str) -> tuple:
    """'40e6,30.3MHz,58.8 MHz' -> Hz. A number is Hz unless it ends in kHz, MHz or GHz."""
    scale = {"ghz": 1e9, "mhz": 1e6, "khz": 1e3, "hz": 1.0}
    freqs = []
    for item in str(text).split(","):
        token = item.strip().lower().replace(" ", "")
        unit = next((u for u in scale if token.endswith(u)), None)
        number = token[:-len(unit)] if unit else token
        try:
            freqs.append(float(number) * scale[unit or "hz"])
        except ValueError:
            raise InputError(f"--frequencies {text!r}: '{item.strip()}' is not a frequency "
                             f"(Hz, or a number with kHz, MHz or GHz)") from None
    return check_frequencies(freqs, f"--frequencies {text}")


def load_profile(spec) -> SensorProfile:
    """A built-in profile by name (BUILTIN) or a profile file (.toml) by path."""
    spec = str(spec)
    if spec in BUILTIN:
        text = resources.files("giga_tof_cl.profiles").joinpath(f"{spec}.toml").read_text()
        return parse_profile(text, spec, "built-in")
    path = Path(spec)
    if not path.is_file():
        raise InputError(f"--sensor {spec}: neither a built-in sensor ({', '.join(BUILTIN)}) "
                         f"nor a profile file")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read the sensor profile ({e})") from None
    return parse_profile(text, str(path), str(path))


def parse_profile(text: str, where: str, source: str) -> SensorProfile:
    try:
        import tomllib
    except ModuleNotFoundError:          # Python 3.10
        import tomli as tomllib

    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"{where}: not a TOML sensor profile ({e})") from None
    _no_unknown(data, _KEYS, where)
    if "frequencies_hz" not in data:
        raise InputError(f"{where}: the sensor profile has no frequencies_hz")
    freqs = check_frequencies(_list(data["frequencies_hz"], "frequencies_hz", where), where)
    max_range = _number(data.get("max_range_m", default_max_range(freqs)), "max_range_m", where)
    try:
        tof.unwrap_plan(freqs, max_range)
    except InputError as e:
        raise InputError(f"{where}: {e}") from None
    width = _integer(data.get("width"), "width", where)
    height = _integer(data.get("height"), "height", where)
    intrinsics = None
    if "intrinsics" in data:
        k = data["intrinsics"]
        if not isinstance(k, dict):
            raise InputError(f"{where}: [intrinsics] must be a table of fx, fy, cx, cy")
        _no_unknown(k, _INTRINSICS_KEYS, where, "[intrinsics] ")
        missing = [n for n in ("fx", "fy", "cx", "cy") if n not in k]
        if missing:
            raise InputError(f"{where}: [intrinsics] lacks {', '.join(missing)}")
        if width is None or height is None:
            raise InputError(f"{where}: intrinsics need the image size they are for "
                             f"(width and height)")
        distortion = tuple(_number(v, "distortion", where, positive=False)
                           for v in _list(k.get("distortion", []), "distortion", where))
        if len(distortion) not in (0, 4, 5):
            raise InputError(f"{where}: distortion has {len(distortion)} coefficients; "
                             f"OpenCV's k1, k2, p1, p2[, k3] are 4 or 5")
        intrinsics = Intrinsics(_number(k["fx"], "fx", where), _number(k["fy"], "fy", where),
                                _number(k["cx"], "cx", where, positive=False),
                                _number(k["cy"], "cy", where, positive=False),
                                width, height, distortion)
    convention = data.get("depth_convention", "planar" if intrinsics else "radial")
    if convention not in DEPTH_CONVENTIONS:
        raise InputError(f"{where}: depth_convention '{convention}' is not one of "
                         f"{', '.join(DEPTH_CONVENTIONS)}")
    if convention == "planar" and intrinsics is None:
        raise InputError(f"{where}: depth_convention 'planar' needs [intrinsics]")
    noise_table = data.get("noise", {})
    if not isinstance(noise_table, dict):
        raise InputError(f"{where}: [noise] must be a table")
    _no_unknown(noise_table, _NOISE_KEYS, where, "[noise] ")
    defaults = Noise()
    noise = Noise(_integer(noise_table.get("adc_bits", defaults.adc_bits), "adc_bits", where),
                  *(_number(noise_table.get(n, getattr(defaults, n)), n, where)
                    for n in ("read_noise_counts", "shot_noise_gain", "saturation_counts")))
    steps = _integer(data.get("phase_steps", 4), "phase_steps", where)
    if steps < 3:
        raise InputError(f"{where}: phase_steps must be at least 3, got {steps}")
    name = data.get("name", Path(where).stem)
    if not isinstance(name, str) or not name:
        raise InputError(f"{where}: name must be a non-empty string")
    return SensorProfile(name, freqs, max_range, steps, width, height, intrinsics, convention,
                         noise, str(data.get("description", "")), source)


def _no_unknown(table: dict, known: set, where: str, prefix: str = "") -> None:
    unknown = sorted(set(table) - known)
    if unknown:
        raise InputError(f"{where}: {prefix}unknown key(s) {', '.join(unknown)} "
                         f"(known: {', '.join(sorted(known))})")


def _list(value, name, where) -> list:
    if not isinstance(value, list):
        raise InputError(f"{where}: {name} must be a list, got {value!r}")
    return value


def _number(value, name, where, positive=True) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or \
            not math.isfinite(value) or (positive and value <= 0):
        kind = "a positive number" if positive else "a finite number"
        raise InputError(f"{where}: {name} must be {kind}, got {value!r}")
    return float(value)


def _integer(value, name, where) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise InputError(f"{where}: {name} must be a positive integer, got {value!r}")
    return value


def frame_frequencies(stored, count: int, given, where) -> tuple:
    """The one rule for a frame's frequencies: `stored` (in the file) or `given` (a
    sensor's or --frequencies'); both: they must agree; neither: an InputError naming
    the options. `count` is the number of I/Q pairs the frame holds."""
    if given is not None:
        given = tuple(float(f) for f in given)
        if len(given) != count:
            raise InputError(f"{where}: holds {count} frequenc{'y' if count == 1 else 'ies'} "
                             f"of I/Q but {len(given)} frequencies were given")
    if stored is not None:
        stored = tuple(float(f) for f in stored)
        if len(stored) != count:
            raise InputError(f"{where}: {count} frequencies of I/Q but the file stores "
                             f"{len(stored)} frequencies_hz")
        if given is not None and not all(math.isclose(a, b, rel_tol=1e-9)
                                         for a, b in zip(stored, given)):
            raise InputError(f"{where}: stores frequencies {format_mhz(stored)} MHz, but "
                             f"{format_mhz(given)} MHz were given; drop the sensor or "
                             f"frequencies option, or choose the matching one")
        return stored
    if given is None:
        raise InputError(f"{where}: stores {count} frequenc{'y' if count == 1 else 'ies'} "
                         f"of I/Q but not their modulation frequencies; pass "
                         f"{FREQUENCY_OPTIONS}")
    return given


def format_mhz(freqs) -> str:
    """Frequencies in Hz as 'a, b, c' in MHz."""
    return ", ".join(f"{f / 1e6:.6g}" for f in freqs)
