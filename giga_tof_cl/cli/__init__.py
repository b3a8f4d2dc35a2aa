"""`giga-tof` command line. Commands live one family per module: the engine's (devices,
denoise, profile) in this package, the torch-side and data commands in giga_tof_train.cli.
A module is imported only when its command is invoked (or described by --help), so a warm
start stays fast and the engine's commands load no training code.

Exit codes: 0 ok, 1 failure (one-line error; traceback with --verbose), 2 usage error.
"""
from __future__ import annotations

import contextlib
import importlib
import logging
import sys

import click

from giga_tof_cl.errors import GigaTofError, InputError, Terminated

# command name -> "module:attribute" (a click.Command)
# The torch-side and data commands live in the training package (giga_tof_train.cli): the
# engine's own commands import no training code.
COMMANDS = {
    "calibrate": "giga_tof_train.cli.calibrate:calibrate",
    "reliability": "giga_tof_train.cli.calibrate:reliability",
    "import": "giga_tof_train.cli.importer:import_checkpoint",
    "devices": "giga_tof_cl.cli.devices:devices",
    "denoise": "giga_tof_cl.cli.denoise:denoise",
    "validate": "giga_tof_train.cli.validate:validate",
    "profile": "giga_tof_cl.cli.profile:profile",
    "tune": "giga_tof_cl.cli.tune:tune",
    "sample": "giga_tof_cl.cli.sample:sample",
    "make-gt": "giga_tof_cl.cli.make_gt:make_gt",
    "train": "giga_tof_train.cli.train:train",
    "synth": "giga_tof_train.cli.data:synth",
    "synth-dataset": "giga_tof_train.cli.data:synth_dataset",
    "eval": "giga_tof_train.cli.data:evaluate",
    "demo": "giga_tof_train.cli.demo:demo",
}


class LazyGroup(click.Group):
    def list_commands(self, ctx):
        return sorted(COMMANDS)

    def get_command(self, ctx, name):
        target = COMMANDS.get(name)
        if target is None:
            return None
        module, attr = target.split(":")
        return getattr(importlib.import_module(module), attr)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("-v", "--verbose", is_flag=True, help="More output; tracebacks on errors.")
@click.option("-q", "--quiet", is_flag=True, help="Only errors.")
@click.version_option(package_name="giga-tof-cl")
@click.pass_context
def cli(ctx, verbose, quiet):
    """GIGA-ToF depth denoising on OpenCL.

    Example: giga-tof demo
    """
    ctx.ensure_object(dict)
    ctx.obj["verbose"] = verbose
    ctx.obj["quiet"] = quiet
    logging.basicConfig(level=logging.DEBUG if verbose else logging.ERROR if quiet else logging.INFO,
                        format="%(message)s")


def main(argv=None):
    verbose = any(a in ("-v", "--verbose") for a in (argv if argv is not None else sys.argv[1:]))
    try:
        rv = cli.main(args=argv, prog_name="giga-tof", standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("error: interrupted", err=True)
        sys.exit(130)
    except click.ClickException as e:  # usage errors
        e.show()
        sys.exit(e.exit_code)
    except GigaTofError as e:
        if verbose:
            raise
        # one line; a longer message (e.g. a compiler's build log) is shown with --verbose
        first, *more = str(e).strip().splitlines() or [type(e).__name__]
        hint = f" ({len(more)} more lines with --verbose)" if more else ""
        click.echo(f"error: {first}{hint}", err=True)
        sys.exit(1)
    except KeyboardInterrupt:
        click.echo("error: interrupted", err=True)
        sys.exit(130)
    except Terminated as e:      # SIGTERM / SIGHUP, where a command turned them into this
        click.echo(f"error: interrupted ({e.name})", err=True)
        sys.exit(128 + e.signum)
    except OSError as e:     # what the file system refused (read-only, a file in the way)
        if verbose:
            raise
        reason = (e.strerror or str(e)).strip().lower()
        where = " -> ".join(str(f) for f in (e.filename, e.filename2) if f is not None)
        click.echo(f"error: {where}: {reason}" if where else f"error: {reason}", err=True)
        sys.exit(1)
    except Exception as e:  # an unexpected failure still gets one line unless --verbose
        if verbose:
            raise
        first = (str(e).strip().splitlines() or [""])[0]
        click.echo(f"error: {type(e).__name__}: {first} (run with --verbose for the traceback)",
                   err=True)
        sys.exit(1)
    sys.exit(rv if isinstance(rv, int) else 0)


# module -> the name users know it by, for the modules of the `train` extra
TRAIN_EXTRA = {"torch": "PyTorch", "moderngl": "moderngl", "matplotlib": "matplotlib",
               "PIL": "Pillow"}


def require_training_extra(what: str, *modules: str) -> None:
    """One clear error where a feature needs modules of the `train` extra that are not
    installed (checked without importing them: the engine never imports torch)."""
    import importlib.util

    missing = [TRAIN_EXTRA.get(m, m) for m in modules if importlib.util.find_spec(m) is None]
    if missing:
        raise GigaTofError(f"{what} needs {' and '.join(missing)}: "
                           f"pip install 'giga-tof-cl[train]'")


def require_torch(what: str) -> None:
    require_training_extra(what, "torch")


def torch_backend(device) -> None:
    """--backend torch: the torch reference, which runs on the CPU; a --device (an OpenCL
    device) with it is a contradiction, not something to ignore silently."""
    if device is not None:
        raise InputError(f"--device {device} selects an OpenCL device, but --backend torch "
                         f"runs the torch reference on the CPU: drop one of them")
    require_torch("--backend torch")


def is_quiet() -> bool:
    ctx = click.get_current_context(silent=True)
    return bool(ctx and ctx.find_root().obj and ctx.find_root().obj.get("quiet"))


@contextlib.contextmanager
def progress_bar(total: int, desc: str | None = None, unit: str = "frame", leave: bool = False,
                 disable: bool = False):
    """A tqdm bar on stderr (none with --quiet) while log messages (a later kernel build's
    note) go through it, on lines of their own, never spliced into the bar. Start it only
    after the first unit of work has built what it needs (the first frame's kernels), so
    the bar's rate is the steady one."""
    from tqdm import tqdm
    from tqdm.contrib.logging import logging_redirect_tqdm

    from giga_tof_cl.io import UncollectedStream

    with logging_redirect_tqdm(), tqdm(total=total, desc=desc, unit=unit, leave=leave,
                                       disable=disable or is_quiet(),
                                       file=UncollectedStream(sys.stderr)) as bar:
        yield bar
