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


_deferring = 0          # > 0 inside signals_deferred()
_pending: list = []     # the exception a signal raised while deferred


@contextlib.contextmanager
def signals_as_exceptions():
    """While the block runs, SIGTERM and SIGHUP raise Terminated and SIGINT raises
    KeyboardInterrupt in the main thread, at once or, inside `signals_deferred`, when
    that section ends. Only the first signal counts: once one has fired, later ones are
    ignored, during the cleanup and after it (the process is on its way out). Outside the
    main thread (where Python cannot set handlers) it changes nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    fired = []

    def handler(signum, _frame):
        # After the first, a no-op. Not SIG_IGN here: for a signal already on its way
        # Python would raise "signal ignored due to race condition".
        if fired:
            return
        fired.append(signum)
        error = KeyboardInterrupt() if signum == signal.SIGINT else Terminated(signum)
        if _deferring:
            _pending.append(error)
        else:
            raise error

    watched = (signal.SIGTERM, signal.SIGHUP, signal.SIGINT)
    previous = {s: signal.signal(s, handler) for s in watched}
    try:
        yield
    finally:
        # Restored if none fired; else ignored from here on, at the C level, which holds
        # while the interpreter exits (Python puts its own handlers back to the default
        # then, and a late signal would kill the process). signal.signal runs the pending
        # handlers before it changes one.
        for s, h in previous.items():
            signal.signal(s, signal.SIG_IGN if fired else h)


@contextlib.contextmanager
def signals_deferred():
    """A section that a signal must not cut in two (third-party code half-way through
    creating an object, a kernel build): a signal that arrives inside it (under
    `signals_as_exceptions`) raises its exception when the section ends."""
    global _deferring
    _deferring += 1
    try:
        yield
    finally:
        _deferring -= 1
        if not _deferring and _pending:
            raise _pending.pop()
