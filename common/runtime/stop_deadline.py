"""A stop that hangs still ends: after SIGINT/SIGTERM the process exits with status 0 at a deadline.

A Python signal handler runs only when the main thread is back in the interpreter. A main thread
blocked inside a native call that never returns (a Zenoh undeclare or close waiting on a callback, a
put blocked on a congested link) would so never see the signal, and a deadline armed by that handler
would never start. :class:`StopDeadline` therefore hears the signal through Python's wakeup fd
(:func:`signal.set_wakeup_fd`): the C-level handler writes the signal's number to a pipe the moment
the signal arrives, wherever the main thread is, and a watching thread blocked on that pipe counts
the deadline from there.

At the deadline the watcher writes every thread's stack to stderr (where the stop hung) and exits 0.
A hang that no Python thread outlives (a native call that blocks holding the GIL) is left to the
supervisor's SIGKILL; before it, the supervisor sends :data:`DUMP_SIGNAL`, on which
:func:`dump_stacks_on_signal` has :mod:`faulthandler` write every thread's stack from its C-level
handler, which needs no GIL (``kill -USR1 <pid>`` shows where a running service is, too).
"""

from __future__ import annotations

import faulthandler
import os
import signal
import threading
import time

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
STOP_DEADLINE_S = 3.0
"""Longest a process takes from SIGINT/SIGTERM to its exit before it exits anyway (status 0), s."""
DUMP_SIGNAL = signal.SIGUSR1
"""The signal on which a service writes every thread's stack to stderr and runs on."""
_CANCEL = b"\0"  # not a signal number: the byte :meth:`StopDeadline.cancel` writes


class StopDeadline:
    """From the first SIGINT/SIGTERM the process has ``after_s`` seconds to exit, then it exits 0.

    Construct it in the main thread (the wakeup fd can only be set there), with the stop signals
    handled by Python handlers (the wakeup fd is written only for those). :meth:`cancel` ends the
    watch of a node closed without a stop signal and restores the previous wakeup fd; a stop
    signal that came first keeps the deadline running (the process is on its way out)."""

    def __init__(self, after_s: float, name: str) -> None:
        self._read, self._write = os.pipe()
        os.set_blocking(self._write, False)  # the C handler must never block (a full pipe drops bytes)
        self._previous = signal.set_wakeup_fd(self._write, warn_on_full_buffer=False)
        self._restored: bool | None = None  # None: not cancelled
        self._name = name
        threading.Thread(target=self._watch, args=(after_s,), name=f"{name}:stop-deadline", daemon=True).start()

    def cancel(self) -> None:
        if self._restored is not None:
            return
        try:
            current = signal.set_wakeup_fd(self._previous)
            if current != self._write:  # a node made after this one is still open: its fd stays
                signal.set_wakeup_fd(current)
            self._restored = True
        except ValueError:  # not the main thread: the fd stays set (the pipe stays open, unread)
            self._restored = False
        os.write(self._write, _CANCEL)  # after the byte of any stop signal that came first
        if self._restored:
            os.close(self._write)

    def _watch(self, after_s: float) -> None:
        stop_bytes = {sig.value for sig in STOP_SIGNALS}
        while True:
            for byte in os.read(self._read, 512):
                if byte in stop_bytes:
                    time.sleep(after_s)
                    _exit_now(self._name)
                if byte == _CANCEL[0]:
                    if self._restored:
                        os.close(self._read)
                    return


def dump_stacks_on_signal() -> None:
    """On :data:`DUMP_SIGNAL` write every thread's stack to stderr (main thread only)."""
    faulthandler.register(DUMP_SIGNAL, file=2, all_threads=True)  # fd 2: sys.stderr may be a capture


def _exit_now(name: str) -> None:
    """The end of a stop that hangs: say so and where, and exit 0 (the stop was asked for).

    Straight to file descriptor 2 and without flushing Python's stdio buffers: a hung stop may be
    one whose thread holds a stream's lock (blocked mid-write), and waiting for that lock here would
    hang the exit too. Services print with ``flush=True``, so nothing of theirs is lost."""
    try:
        os.write(2, f"[{name}] the stop did not finish in time: exiting; where each thread was:\n".encode())
        faulthandler.dump_traceback(2, all_threads=True)
    finally:
        os._exit(0)
