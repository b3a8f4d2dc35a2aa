"""User-facing errors: the CLI prints them as one line and exits 1. And Terminated:
SIGTERM / SIGHUP turned into an exception, so a run ends like Ctrl-C."""
from __future__ import annotations

import contextlib
import signal
import threading


class GigaTofError(Exception):
    """A problem the user can act on (bad input, missing device, bad model file)."""


class InputError(GigaTofError, ValueError):
    """Wrong shape, dtype, value range, or a corrupt/truncated file."""


class DeviceError(GigaTofError, RuntimeError):
    """No OpenCL platform, no matching device, a kernel build failure, too little memory."""


class ModelFileError(GigaTofError, ValueError):
    """A model file that is missing tensors, has wrong shapes, or the wrong architecture/version."""


class OutputError(GigaTofError):
    """An output that cannot be written: a full or read-only file system, no permission,
    a path that is not a folder."""


class Terminated(BaseException):
    """SIGTERM or SIGHUP, raised in the main thread inside `signals_as_exceptions`. A
    BaseException like KeyboardInterrupt: `finally` blocks and atomic writes clean up on
    the way out; the CLI then exits 128 + signum."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name


@contextlib.contextmanager
def signals_as_exceptions():
    """While the block runs, SIGTERM and SIGHUP raise Terminated in the main thread (only
    the first: a second signal during the cleanup is ignored). Outside the main thread
    (where Python cannot set handlers) it changes nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    fired = []

    def handler(signum, _frame):
        if not fired:
            fired.append(signum)
            raise Terminated(signum)

    previous = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
