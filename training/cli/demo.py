"""`giga-tof demo`: parses its options, runs giga_tof_train.demo.run_demo (the whole product
on one short held-out synthetic sequence) and prints the metrics table and the paths."""
from __future__ import annotations

import json
from pathlib import Path

import click

from giga_tof_cl.cli import is_quiet, require_training_extra
from giga_tof_cl.depth import UNWRAP_METHODS


@click.command("demo")
@click.option("--out", "-o", "out", default="demo-out", show_default=True,
              type=click.Path(file_okay=False, path_type=Path), help="Output folder.")
@click.option("--frames", "-n", default=30, show_default=True, type=click.IntRange(2, 300),
              help="Frames in the sequence.")
@click.option("--device", "-d", default=None, help="OpenCL device: 'P:D' or a name substring.")
@click.option("--size", default="320x240", show_default=True, help="Frame size WxH.")
@click.option("--seed", type=int, default=None,
              help="Noise and camera-path seed [the test sequence's own].")
@click.option("--json", "as_json", is_flag=True, help="Print the metrics as JSON instead of a table.")
@click.option("--overwrite", is_flag=True, help="Write into an OUT that holds other files.")
@click.option("--model-dir", hidden=True, type=click.Path(file_okay=False, path_type=Path),
              envvar="GIGA_TOF_DEMO_MODEL_DIR",
              help="Folder with glrun-dvtof / giga-tof-dvtof / giga-tof-st-dvtof .safetensors (tests).")
@click.option("--unwrap", type=click.Choice(UNWRAP_METHODS), default=None,
              help="Phase unwrapping of the models [the engine's: kde].")
@click.option("--min-confidence", type=click.FloatRange(0, 1), default=None,
              help="Validity threshold of the depth confidence [the model's calibrated one].")
def demo(out, frames, device, size, seed, as_json, overwrite, model_dir, unwrap, min_confidence):
    """Render a short held-out synthetic sequence, denoise it with the shipped models, and
    write depth EXRs, PNG previews, an x-t slice and a metrics table.

    Example: giga-tof demo --out demo-out --frames 30
    """
    require_training_extra("demo", "moderngl", "matplotlib", "PIL")
    from giga_tof_train import evaluation
    from giga_tof_train.demo import MARKER, run_demo
    from giga_tof_train.synth.dataset import parse_size
    from tqdm import tqdm

    width, height = parse_size(size)
    bars = []    # the bar starts with the first frame: a refusal before it prints one line

    def frame_done():
        if not bars:
            bars.append(tqdm(total=frames, unit="frame", desc="demo", leave=False,
                             disable=is_quiet() or as_json))
        bars[0].update(1)

    options = evaluation.engine_options(unwrap=unwrap, min_confidence=min_confidence)
    try:
        summary = run_demo(out, frames, width, height, seed=seed, device=device,
                           model_dir=model_dir, overwrite=overwrite, engine_options=options,
                           on_frame=frame_done)
    finally:
        for bar in bars:
            bar.close()
    if as_json:
        click.echo(json.dumps(summary, indent=1))
        return
    if is_quiet():
        return
    seq, best = summary["sequence"], summary["methods"][-1]["method"]
    click.echo(f"{frames} frames {seq['width']}x{seq['height']} (dvtof, held-out scene "
               f"{seq['scene_seed']}) on {summary['device']}:")
    click.echo(evaluation.format_table(summary["methods"]))
    click.echo(f"\ndepth EXRs      {out / 'exr'}/frame_*.exr\n"
               f"previews        {out / 'previews'}/frame_*.png (noisy | {best} | "
               f"ground truth | error)\n"
               f"x-t slice       {out / 'xt_slice.png'}\n"
               f"metrics         {out / 'metrics.md'}, {out / MARKER}\n"
               f"done in {summary['wall_s']:.1f} s")
