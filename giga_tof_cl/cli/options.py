"""Options that several commands share, defined once: --sensor and --frequencies (denoise,
eval, synth, make-gt, train), --format (denoise, make-gt; of pairs folders: eval, train).
`sensor_options(purpose)` adds the first two to a command; `resolve_sensor` turns their
values into the one SensorProfile the command uses (or None: the frames' own)."""
from __future__ import annotations

import click

from giga_tof_cl import io, sensors
from giga_tof_cl.errors import InputError


def sensor_options(frequencies_purpose: str):
    """Decorator adding --sensor/-s and --frequencies; `frequencies_purpose` ends the
    --frequencies help (what the frequencies are for in this command)."""
    def decorate(command):
        command = click.option(
            "--frequencies", default=None,
            help=f"Modulation frequencies, e.g. 80MHz,16MHz,120MHz (Hz without a unit): "
                 f"{frequencies_purpose}.")(command)
        return click.option(
            "--sensor", "-s", default=None,
            help=f"Sensor profile: built-in ({', '.join(sensors.BUILTIN)}) or a .toml file "
                 f"(docs/FORMATS.md): frequencies, range, intrinsics, noise.")(command)
    return decorate


def format_option(help: str):
    """Decorator adding --format (parameter `fmt`): a frame format of io.FRAME_FORMATS that
    the command reads its frames in, None by suffix; `help` says which frames."""
    return click.option("--format", "fmt", type=click.Choice(io.FRAME_FORMATS), default=None,
                        help=help)


#: --format: the noisy frames' format in pairs folders (giga_tof_cl.groundtruth).
pairs_format_option = format_option(
    "Read the noisy frames of pairs folders in this format (giga9: the authors' (9, H, W) "
    ".npy) [by suffix].")


def frames_of_folder(folder, fmt=None) -> list:
    """io.list_frames(folder, fmt), with one note on stderr naming the files skipped for
    want of a frame suffix (a README)."""
    from giga_tof_cl.cli import is_quiet

    files, skipped = io.list_frames(folder, fmt)
    if skipped and not is_quiet():
        names = ", ".join(p.name for p in skipped[:3]) + (", ..." if len(skipped) > 3 else "")
        click.echo(f"note: skipped {len(skipped)} file(s) of {folder} without a frame suffix "
                   f"({names}); name the format with --format to read every file", err=True)
    return files


def resolve_sensor(sensor, frequencies) -> sensors.SensorProfile | None:
    """The profile of --sensor NAME|FILE, or the one --frequencies alone describes; None
    when neither is given."""
    if sensor and frequencies:
        raise InputError("--sensor and --frequencies exclude each other (a profile holds its "
                         "frequencies: copy the profile file to change them)")
    if sensor:
        return sensors.load_profile(sensor)
    if frequencies:
        return sensors.profile_from_frequencies(sensors.parse_frequencies(frequencies))
    return None
