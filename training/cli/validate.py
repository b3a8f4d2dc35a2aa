"""`giga-tof validate`: the engine's kernels and networks against the torch reference."""
from __future__ import annotations

import json
import sys

import click

from giga_tof_cl.cli import require_torch
from giga_tof_cl.errors import InputError

HEADER = ("check", "shape", "max abs err", "err / max|ref|", "tolerance", "pass")


def parse_sizes(text: str) -> list[tuple[int, int]]:
    """'30x17,40x24' (WxH each) -> [(H, W), ...]."""
    sizes = []
    for item in text.split(","):
        try:
            w, h = (int(v) for v in item.strip().lower().split("x"))
        except ValueError:
            raise InputError(f"size '{item}' is not WxH (e.g. 320x240)") from None
        if not (1 <= w <= 4096 and 1 <= h <= 4096):
            raise InputError(f"size {w}x{h} is outside 1..4096 per side")
        sizes.append((h, w))
    return sizes


def format_row(r) -> str:
    return (f"{r.check:46s} {r.shape:>12s} {r.max_abs_err:12.3e} {r.rel_err:14.3e} "
            f"{r.tolerance:9.0e}  {'ok' if r.passed else 'FAIL'}")


@click.command()
@click.option("--device", "-d", default=None, help="OpenCL device: 'P:D' or a name substring.")
@click.option("--model", "-m", "models", multiple=True,
              help="Model file or shipped name to check end to end as well (repeatable).")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="Write the rows as JSON.")
@click.option("--sizes", default="1x1,30x17,40x24,320x240", show_default=True,
              help="Input sizes WxH (kernels run at every network level of each).")
@click.option("--seed", default=0, show_default=True, help="Seed of inputs and random weights.")
def validate(device, models, json_path, sizes, seed):
    """Check every kernel and every architecture against the torch reference.

    Per kernel: max error <= 1e-5 of max|ref|; end to end (GIGA forms over a 3-frame
    stream): <= 1e-4. Exits 1 if any check fails.

    Example: giga-tof validate --json validate.json
    """
    require_torch("validate")
    from giga_tof_train.validate import validate as run_validation

    from giga_tof_cl.cli import is_quiet
    from giga_tof_cl.io import atomic_write
    from giga_tof_cl.runtime import get_runtime

    sizes = parse_sizes(sizes)           # a bad --sizes fails before anything prints
    rt = get_runtime(device)
    quiet = is_quiet()
    if not quiet:
        click.echo(f"device: {rt.device.name.strip()} ({rt.device.platform.name.strip()})")
        click.echo(f"{HEADER[0]:46s} {HEADER[1]:>12s} {HEADER[2]:>12s} {HEADER[3]:>14s} "
                   f"{HEADER[4]:>9s}  {HEADER[5]}")
    rows = []
    for row in run_validation(rt, models=models, sizes=sizes, seed=seed):
        rows.append(row)
        if not quiet or not row.passed:
            click.echo(format_row(row))
            sys.stdout.flush()
    failed = [r for r in rows if not r.passed]
    if json_path:
        with atomic_write(json_path) as tmp, open(tmp, "w") as f:
            json.dump({"device": rt.device.name.strip(), "rows": [r.as_dict() for r in rows],
                       "failed": len(failed)}, f, indent=2)
    click.echo(f"{len(rows) - len(failed)}/{len(rows)} checks passed"
               + (f"; {len(failed)} FAILED" if failed else ""))
    return 1 if failed else 0
