"""`giga-tof import`: public GLRUN / GIGA-ToF checkpoints -> our model file (needs torch)."""
from pathlib import Path

import click

from giga_tof_cl.cli import is_quiet, require_torch


@click.command("import")
@click.argument("checkpoint", type=click.Path(dir_okay=False, path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Model file to write (.safetensors).")
def import_checkpoint(checkpoint, output):
    """Convert a torch checkpoint in the public GLRUN or GIGA-ToF release layout.

    The layout is recognised from the keys; every key and shape is checked, subnormal
    weights are flushed to zero, and the input space of those releases (scale 1/500,
    sqrt companding) is recorded with the provenance.

    Example: giga-tof import glrun.pth -o glrun-dvtof.safetensors
    """
    require_torch("giga-tof import")  # the importer reads torch pickles
    from giga_tof_train.checkpoint_import import import_checkpoint as convert

    metadata = convert(checkpoint, output)
    if not is_quiet():
        prov = metadata["provenance"]
        click.echo(f"{output}: {metadata['architecture']} ({prov['layout']} layout), "
                   f"{prov['parameters']:,} parameters, "
                   f"{prov['subnormals_flushed']:,} subnormal weights flushed to zero")
