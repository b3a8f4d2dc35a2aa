import json

import click

from giga_tof_cl.runtime import list_devices, select_device


@click.command()
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def devices(as_json):
    """List OpenCL platforms and devices; `*` marks the default.

    Example: giga-tof devices --json
    """
    infos = list_devices()
    default = select_device(None)
    default_name = default.name.strip()
    if as_json:
        click.echo(json.dumps([dict(i.as_dict(), default=i.device == default_name) for i in infos],
                              indent=2))
        return
    for i in infos:
        mark = "*" if i.device == default_name else " "
        click.echo(f"{mark} {i.index}  {i.platform} | {i.device}\n"
                   f"      type {i.type}, {i.compute_units} compute units, "
                   f"{i.global_mem_mb} MiB global memory (max buffer {i.max_alloc_mb} MiB), "
                   f"max work-group {i.max_work_group_size}, fp16 {'yes' if i.fp16 else 'no'}, "
                   f"fp64 {'yes' if i.fp64 else 'no'}, {i.opencl_c_version}, "
                   f"driver {i.driver_version}")
