"""Real-time scheduling for a thread that answers on a deadline (where the host permits it).

A device answers in hardware time; a thread standing in for one (an emulator's) or waiting on
one on every tick (the control thread) competes for a loaded host's CPUs with everything else,
and under the default policy a wake-up may wait tens of milliseconds for its turn. SCHED_FIFO
runs it as soon as it is ready. Linux grants it to root or with CAP_SYS_NICE or RLIMIT_RTPRIO;
elsewhere the thread keeps the default policy and says so.
"""

from __future__ import annotations

import os

DEVICE_IO_FIFO_PRIORITY = 45
"""SCHED_FIFO priority of the station's device I/O threads (a stimulator session's thread, a
serial sensor's reader): every tick waits on them (an update's acknowledgement, a stimulus
frame), so they come just below the control thread (``server.runtime.runtime.FIFO_PRIORITY``,
50). They block on their port between reads, so they take the CPU only for what arrives."""

EMULATOR_FIFO_PRIORITY = 40
"""SCHED_FIFO priority of a device emulator's serving thread (``PtyEmulator.fifo_priority``):
it stands in for hardware, which answers in its own time whatever the host runs, and comes
below the station's own threads when both share a host. On a 2-CPU host at load 8 an update's
acknowledgement from the emulator process took up to 38 ms under the default policy and up to
6 ms under SCHED_FIFO (400 updates each)."""


def request_fifo(priority: int) -> bool:
    """Put the calling thread under SCHED_FIFO at ``priority``; whether it was granted.

    Threads it starts afterwards inherit the policy (Linux threads do by default).
    """
    if not hasattr(os, "sched_setscheduler"):
        return False
    try:
        # pid 0 = the calling thread on Linux.
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError):
        return False  # needs CAP_SYS_NICE or RLIMIT_RTPRIO
    return True


def drop_realtime() -> None:
    """Put the calling thread back under the default policy (SCHED_OTHER).

    For a worker started from a real-time thread, which it would otherwise inherit: a long
    computation (a fit) at real-time priority starves the device threads the ticks wait on.
    """
    if hasattr(os, "sched_setscheduler"):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
