import json

import click
import numpy as np

from giga_tof_cl.errors import InputError


def parse_size(text: str) -> tuple[int, int]:
    """'WxH' -> (W, H)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"size '{text}' is not WxH (e.g. 320x240)") from None
    if not (1 <= w <= 8192 and 1 <= h <= 8192):
        raise InputError(f"size {w}x{h} is outside 1..8192 per side")
    return w, h


def _ms(value: float) -> str:
    """Milliseconds with 2 decimals, or 3 significant digits below 0.1 ms (never "0.00")."""
    return f"{value:.2f}" if value >= 0.1 else f"{value:.3g}"


@click.command()
@click.option("--model", "-m", default=None, help="Model file or shipped name (default: giga-tof-st-dvtof).")
@click.option("--device", "-d", default=None, help="OpenCL device: 'P:D' or a name substring.")
@click.option("--size", default="320x240", show_default=True, help="Frame size WxH.")
@click.option("--frames", default=20, show_default=True, type=click.IntRange(1, 100000),
              help="Frames to profile (after 3 warm-up frames).")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="Write the report as JSON.")
@click.option("--trace", type=click.Path(dir_okay=False), help="Write Chrome trace-event JSON (Perfetto).")
@click.option("--plot", type=click.Path(dir_okay=False), help="Write a bar chart PNG of time per kernel.")
def profile(model, device, size, frames, json_path, trace, plot):
    """Per-kernel device time, share, GFLOP/s and GB/s of the engine on one stream.

    Example: giga-tof profile --model giga-tof-dvtof --size 320x240 --frames 20 --plot prof.png
    """
    from giga_tof_cl.engine import Engine
    from giga_tof_cl.io import atomic_write
    from giga_tof_cl.profiler import Profiler, require_matplotlib

    w, h = parse_size(size)
    if plot:
        require_matplotlib()      # before the run, not after it
    engine = Engine(model, device=device)
    rng = np.random.default_rng(0)
    base = rng.uniform(-0.5, 0.5, (2, h, w)).astype(np.float32)
    stream = [base + 0.01 * rng.standard_normal((2, h, w)).astype(np.float32) for _ in range(4)]
    for i in range(3):  # warm-up: kernels built, buffers allocated, stream state primed
        engine.denoise_iq(stream[i % 4])
    with Profiler(engine.rt) as prof:
        i = 0
        while len(prof.frame_wall_s) < frames:   # a frame with unusable timestamps is redone
            engine.denoise_iq(stream[i % 4])
            prof.frame_done()
            i += 1
    report = prof.report()
    report.update(model=str(engine.model_name), architecture=engine.architecture, size=size,
                  device=engine.rt.device.name.strip(),
                  device_memory_mb=engine.rt.allocated_bytes / 2**20)
    if json_path:
        with atomic_write(json_path) as tmp, open(tmp, "w") as f:
            json.dump(report, f, indent=2)
    if trace:
        prof.write_chrome_trace(trace)
    if plot:
        prof.plot(plot)
    if report["note"]:
        click.echo(f"note: {report['note']}", err=True)
    if report["device_ms"] is None:
        click.echo(f"{report['architecture']} {size} on {report['device']}: "
                   f"{report['frame_ms']:.2f} ms/frame wall, no kernel times "
                   f"({report['device_memory_mb']:.1f} MiB device memory)")
        return
    timed = "device" if report["timing"] == "events" else "in kernels (host-timed)"
    click.echo(f"{report['architecture']} {size} on {report['device']}: "
               f"{report['frame_ms']:.2f} ms/frame wall, {_ms(report['device_ms'])} ms {timed}, "
               f"{report['host_overhead_ms']:.2f} ms host overhead, "
               f"{report['device_memory_mb']:.1f} MiB device memory")
    click.echo(f"{'kernel':32s} {'launches':>8s} {'ms/frame':>9s} {'mean us':>9s} "
               f"{'median us':>9s} {'share':>6s} {'GFLOP/s':>8s} {'(median)':>8s} {'GB/s':>7s}")
    for k in report["kernels"]:
        gf = f"{k['gflops']:.1f}" if k["gflops"] is not None else "-"
        gm = f"{k['gflops_median']:.1f}" if k["gflops_median"] is not None else "-"
        gb = f"{k['gbytes_s']:.1f}" if k["gbytes_s"] is not None else "-"
        click.echo(f"{k['kernel']:32s} {k['launches'] // report['frames']:8d} {k['total_ms']:9.3f} "
                   f"{k['mean_us']:9.1f} {k['median_us']:9.1f} {100 * k['share']:5.1f}% {gf:>8s} "
                   f"{gm:>8s} {gb:>7s}")
