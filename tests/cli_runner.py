"""The real `giga-tof` entry point run in-process, for the CLI tests."""
import contextlib
import io

from giga_tof_cl.cli import main


def run_main(*args):
    """-> (exit code, stdout, stderr) of `giga-tof ARGS`."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            main([str(a) for a in args])
            code = 0
        except SystemExit as e:
            code = e.code
    return code, out.getvalue(), err.getvalue()
