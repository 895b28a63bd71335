"""How a process stops: signals, a supervisor's lifeline, and a deadline.

- Starting up, SIGINT and SIGTERM terminate at once (nothing worth saving exists yet, and a
  blocking connect would otherwise hold a Python handler back for seconds).
- Running, the first signal sets the stop event and the main loop winds down; a second signal,
  or a shutdown that outlasts `grace_s`, ends the process at once (exit 128 + signal).
- A supervised child (the demo's follower) gets the read end of a pipe (`--lifeline-fd`): the
  supervisor holds the only write end, so the read returns EOF when the supervisor is gone,
  however it died (SIGKILL included), and the child stops the same way.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time

log = logging.getLogger("ar_puppeteer.process")
_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopSignals:
    """`with StopSignals() as stop: ...start...; stop.running(event); ...loop until event...`

    Only the main thread can own signals; elsewhere (a test driving `run_leader` from a thread)
    this does nothing. Previous handlers come back on exit."""

    def __init__(self, grace_s: float = 2.0):
        self.grace_s = grace_s
        self.event = threading.Event()
        self.signum: int | None = None
        self._old: dict = {}
        self._owner = threading.current_thread() is threading.main_thread()

    def __enter__(self) -> "StopSignals":
        if self._owner:
            for sig in _SIGNALS:
                self._old[sig] = signal.signal(sig, signal.SIG_DFL)
        return self

    def running(self, event: threading.Event | None = None) -> threading.Event:
        """From now on a signal sets `event` (default: this object's) instead of terminating."""
        if event is not None:
            self.event = event
        if self._owner:
            for sig in _SIGNALS:
                signal.signal(sig, self._handle)
        return self.event

    def _handle(self, signum, _frame) -> None:
        if self.signum is not None:
            os._exit(128 + signum)
        self.signum = signum
        self.event.set()
        self.deadline(f"signal {signal.Signals(signum).name}", 128 + signum)

    def deadline(self, why: str, code: int) -> None:
        """End the process with `code` if it is still running `grace_s` from now."""
        def expire():
            time.sleep(self.grace_s)
            log.error("still stopping %.1f s after %s: exiting now", self.grace_s, why)
            logging.shutdown()
            os._exit(code)
        threading.Thread(target=expire, name="stop-deadline", daemon=True).start()

    def __exit__(self, *exc) -> None:
        if self._owner:
            for sig, old in self._old.items():
                signal.signal(sig, old)


def watch_lifeline(fd: int, stop: StopSignals) -> threading.Thread:
    """Stop (as on SIGTERM) when the supervisor holding the pipe's write end is gone."""
    def wait():
        try:
            while os.read(fd, 64):
                pass
        except OSError:
            pass
        if not stop.event.is_set():
            log.warning("the supervising process is gone: stopping")
            stop.event.set()
            stop.deadline("the supervisor exited", 1)
    thread = threading.Thread(target=wait, name="lifeline", daemon=True)
    thread.start()
    return thread


def lifeline_pipe() -> tuple[int, int]:
    """(read end for the child, write end the supervisor keeps; neither inherited by default)."""
    return os.pipe()
