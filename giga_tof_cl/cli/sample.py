"""`giga-tof sample OUT`: copy the sample sequence shipped in the package (4 synthetic
dvtof frames at 64x48 as .npz, with ground-truth depth, and the sensor profile
`sensor.toml` of their optics) into OUT, so that the engine-only install has something
to denoise: `giga-tof denoise OUT -o DENOISED --sensor OUT/sensor.toml --write exr,png16,ply`."""
from __future__ import annotations

from importlib import resources
from pathlib import Path

import click

from giga_tof_cl import io
from giga_tof_cl.errors import OutputError


def sample_files() -> list:
    root = resources.files("giga_tof_cl.samples")
    return sorted((p for p in root.iterdir() if p.name.endswith((".npz", ".toml"))),
                  key=lambda p: p.name)


@click.command("sample")
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
def sample(out):
    """Write the shipped sample sequence (frames + sensor.toml) into OUT.

    Example: giga-tof sample scans

    Then: giga-tof denoise scans -o den --sensor scans/sensor.toml
    """
    from giga_tof_cl.cli import is_quiet

    if out.exists() and not out.is_dir():
        raise OutputError(f"{out} is a file; the sample goes into a folder")
    files = sample_files()
    clash = [p.name for p in files if (out / p.name).exists()]
    if clash:
        raise OutputError(f"{out / clash[0]} exists; choose an empty folder")
    out.mkdir(parents=True, exist_ok=True)
    for p in files:
        with io.atomic_write(out / p.name) as tmp:
            tmp.write_bytes(p.read_bytes())
    if not is_quiet():
        click.echo(f"wrote {len(files) - 1} sample frames and sensor.toml to {out}; try: "
                   f"giga-tof denoise {out} -o {out}-denoised --sensor {out}/sensor.toml "
                   f"--write exr,png16,ply,preview")
