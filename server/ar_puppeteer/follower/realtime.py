"""Real-time scheduling for the follower's own threads, where the OS allows it.

libfranka runs its control thread SCHED_FIFO at the highest priority; a Python follower on a
shared machine is preempted for 20-100 ms otherwise (measured on this 2-core VM under load). The
control thread and the state publisher ask for SCHED_FIFO (the state publisher one priority
below the control loop); a refusal (no CAP_SYS_NICE, RLIMIT_RTPRIO 0, not Linux) is logged once
in one line and the thread runs as before.

The follower's other threads (zenoh's runtime and callback threads, the main thread) cannot be
FIFO safely (zenoh's threads are not ours to audit for spinning), but they hold the GIL the FIFO
threads need: a callback preempted by a CPU hog while holding it stalled the FIFO state thread
for 170 ms under 4 hogs (bench/load.py). So the process also asks for a raised nice value
(`raise_nice`, -10: ~10x the CPU share of a nice-0 hog, and wake-up preemption) before it opens
its zenoh session, which every thread created afterwards inherits.

A FIFO thread that never sleeps would own a core (Linux throttles real-time tasks only at 95 %
of the CPU time), so both loops sleep on every iteration, however late they are
(`Controller.run` keeps a minimum sleep): they can be late, never spin.
"""

from __future__ import annotations

import logging
import os
import threading

log = logging.getLogger("ar_puppeteer.follower")

DEFAULT_PRIORITY = 80   # below the kernel's own FIFO 99 threads (migration, watchdog)


def request_fifo(priority: int, what: str) -> str:
    """Make the calling thread SCHED_FIFO at `priority`; returns a one-line note of the outcome
    (logged: INFO when granted, WARNING when refused). priority <= 0 leaves the thread alone."""
    if priority <= 0:
        return f"{what}: normal scheduling (real-time not requested)"
    setter = getattr(os, "sched_setscheduler", None)
    if setter is None:
        note = f"{what}: real-time scheduling is not available on this OS; normal scheduling"
        log.warning("%s", note)
        return note
    try:
        prio = min(priority, os.sched_get_priority_max(os.SCHED_FIFO))
        setter(0, os.SCHED_FIFO, os.sched_param(prio))   # 0: the calling thread
    except OSError as exc:
        note = (f"{what}: SCHED_FIFO {priority} refused ({exc.strerror}); normal scheduling. "
                f"Grant it with CAP_SYS_NICE or `ulimit -r {priority}` (limits.conf rtprio)")
        log.warning("%s", note)
        return note
    note = f"{what}: SCHED_FIFO priority {prio} (thread {threading.get_native_id()})"
    log.info("%s", note)
    return note


def current_policy() -> str:
    """'fifo', 'rr' or 'other' for the calling thread."""
    getter = getattr(os, "sched_getscheduler", None)
    if getter is None:
        return "other"
    policy = getter(0)
    return {getattr(os, "SCHED_FIFO", -1): "fifo", getattr(os, "SCHED_RR", -2): "rr"}.get(policy, "other")


def raise_nice(nice: int, what: str) -> str:
    """Set the calling thread's nice value (Linux: per thread, inherited by threads it creates
    later); returns a one-line note (WARNING when refused)."""
    setter = getattr(os, "setpriority", None)
    if setter is None or nice >= 0:
        return f"{what}: default nice"
    try:
        setter(os.PRIO_PROCESS, 0, nice)
    except OSError as exc:
        note = f"{what}: nice {nice} refused ({exc.strerror}); default nice"
        log.warning("%s", note)
        return note
    note = f"{what}: nice {nice}"
    log.info("%s", note)
    return note
