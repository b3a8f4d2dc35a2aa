import json

import click

from giga_tof_cl.errors import DeviceError
from giga_tof_cl.runtime import choose_device, list_devices


@click.command()
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def devices(as_json):
    """List OpenCL platforms and devices; `*` marks the default, and why it is.

    Example: giga-tof devices --json
    """
    infos = list_devices()
    try:
        (pi, di, _, _), why = choose_device(None)
        default_index, problem = f"{pi}:{di}", None
    except DeviceError as e:     # listed, but none compiles kernels: say so after the list
        default_index, why, problem = None, "", e
    if as_json:
        click.echo(json.dumps([dict(i.as_dict(), default=i.index == default_index,
                                    **({"default_reason": why} if i.index == default_index else {}))
                               for i in infos], indent=2))
        if problem is not None:
            raise problem
        return
    for i in infos:
        mark = "*" if i.index == default_index else " "
        click.echo(f"{mark} {i.index}  {i.platform} | {i.device}"
                   + (f"   <- default ({why})" if i.index == default_index else "") + "\n"
                   f"      type {i.type}"
                   + (" (a simulator or software renderer)" if i.kind == "software" else "")
                   + f", vendor {i.vendor}, "
                   f"{i.compute_units} compute units, "
                   f"{i.global_mem_mb} MiB global memory (max buffer {i.max_alloc_mb} MiB), "
                   f"max work-group {i.max_work_group_size}, fp16 {'yes' if i.fp16 else 'no'}, "
                   f"fp64 {'yes' if i.fp64 else 'no'}, {i.opencl_c_version}, "
                   f"driver {i.driver_version}")
    if problem is not None:
        raise problem
