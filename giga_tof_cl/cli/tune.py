import click

from giga_tof_cl.cli.profile import parse_size


@click.command()
@click.option("--device", "-d", default=None, help="OpenCL device: 'P:D' or a name substring.")
@click.option("--arch", "architectures", default="glrun,giga-tof,giga-tof-paper",
              show_default=True, help="Architectures whose convs are tuned (comma-separated).")
@click.option("--size", default="320x240", show_default=True, help="Frame size WxH.")
@click.option("--reps", default=9, show_default=True, type=click.IntRange(1, 1000),
              help="Timed rounds per variant (interleaved).")
@click.option("--reset", is_flag=True, help="Remove this device's tuned tiles and stop.")
def tune(device, architectures, size, reps, reset):
    """Time the conv kernels (direct, Winograd) and tiles on this device; keep the fastest.

    The choices are cached per device, driver and conv kernel sources; the engine uses
    them from then on (the default where none was measured faster by 5 %).

    Example: giga-tof tune --size 320x240
    """
    from giga_tof_cl import tuning
    from giga_tof_cl.errors import InputError
    from giga_tof_cl.layers import ARCHITECTURES
    from giga_tof_cl.runtime import get_runtime

    w, h = parse_size(size)
    archs = [a.strip() for a in architectures.split(",") if a.strip()]
    unknown = [a for a in archs if a not in ARCHITECTURES]
    if unknown or not archs:
        raise InputError(f"unknown architecture {', '.join(unknown) or '(none)'} "
                         f"(known: {', '.join(ARCHITECTURES)})")
    rt = get_runtime(device)
    path = tuning.tile_file(rt)
    if reset:
        path.unlink(missing_ok=True)
        click.echo(f"removed the tuned tiles of {rt.device.name.strip()} ({path})")
        return
    seen = set()
    for arch in archs:
        for r in tuning.tune(rt, arch, h, w, reps=reps):
            if r["key"] in seen:
                continue
            seen.add(r["key"])
            kept = "default" if r["best"] == r["default"] else tuning.tile_name(r["best"])
            click.echo(f"{r['layer']:12s} {r['key']:22s} default {tuning.tile_name(r['default'])} "
                       f"{r['default_ms']:7.3f} ms, best of {r['variants']}: "
                       f"{r['best_ms']:7.3f} ms -> {kept}")
    click.echo(f"tiles of {rt.device.name.strip()} written to {path}")
