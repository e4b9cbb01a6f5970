"""Orbax's log lines and tracebacks that a reader of a checkpoint should not see: its notes
on read-only managers, and the other threads' reports of a read that failed. It imports
nothing of jaxuav, so every layer that reads checkpoints can use it."""

from __future__ import annotations

import contextlib
import gc
import io
import logging
import sys
import threading
import time
import warnings


@contextlib.contextmanager
def quiet_read_only():
    """Drop orbax's warnings that a read-only manager turns off creating and saving (restoring
    is read-only on purpose, and those warnings on every read look like a fault), and that a
    step directory written by an older orbax has no `_CHECKPOINT_METADATA` (it restores without
    it)."""

    def keep(record):
        msg = record.getMessage()
        return ("read_only=True" not in msg and "Given directory is read only" not in msg
                and "_CHECKPOINT_METADATA" not in msg)

    log = logging.getLogger("absl")
    log.addFilter(keep)
    try:
        yield
    finally:
        log.removeFilter(keep)


class MainThreadStderr(io.TextIOBase):
    """stderr while a restore runs: the main thread's writes pass; other threads' are dropped
    (and timed), see `failed_reads_muted`."""

    def __init__(self, target):
        self.target = target
        self.last_drop = time.monotonic()

    def write(self, text):
        if threading.current_thread() is threading.main_thread():
            return self.target.write(text)
        self.last_drop = time.monotonic()
        return len(text)

    def flush(self):
        self.target.flush()

    def __getattr__(self, name):
        return getattr(self.target, name)

    def drain(self, quiet_s: float = 1.0, limit_s: float = 10.0):
        """Wait until a failed restore's other reads have all reported (no dropped write for
        `quiet_s`, at most `limit_s`), then collect their coroutines (never awaited, or with an
        error nobody read) while still muted."""
        t0 = time.monotonic()
        while time.monotonic() - self.last_drop < quiet_s and time.monotonic() - t0 < limit_s:
            time.sleep(0.05)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "coroutine .* was never awaited", RuntimeWarning)
            gc.collect()


@contextlib.contextmanager
def failed_reads_muted():
    """When one array of a checkpoint cannot be read, orbax raises and closes its event loop
    while TensorStore's other reads are still in flight; each of them then prints a traceback
    from its own thread ("Event loop is closed", thousands of lines) and leaves a coroutine
    whose error nobody retrieved (printed when it is collected). Under this context those
    threads' stderr and the unraisable errors of orbax's coroutines are dropped, so a corrupt
    checkpoint reads as the one-line error its reader raises. So are asyncio's
    reports of tasks and futures whose exception nobody retrieved (the only event loop that
    runs meanwhile is the restore's)."""
    stderr, unraisable = sys.stderr, sys.unraisablehook

    def hook(u):
        code = getattr(u.object, "cr_code", None)
        late = isinstance(u.exc_value, RuntimeError) and str(u.exc_value) == "Event loop is closed"
        if not late and (code is None or "orbax" not in code.co_filename):
            unraisable(u)

    def unretrieved(record):
        return "exception was never retrieved" not in record.getMessage()

    log = logging.getLogger("asyncio")
    sys.stderr, sys.unraisablehook = MainThreadStderr(stderr), hook
    log.addFilter(unretrieved)
    try:
        yield sys.stderr
    finally:
        sys.stderr, sys.unraisablehook = stderr, unraisable
        log.removeFilter(unretrieved)
