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


BACKGROUND_RR_PRIORITY = 1
"""SCHED_RR priority of every other thread of a process that has real-time threads (the
server's web server, request handlers, recorder, publisher and fit worker): the lowest
real-time priority, below every device and control thread, above the host's ordinary processes.

A Python thread runs only while it holds the interpreter lock, and a real-time priority does
not pass to the lock's holder. A thread of the default policy that holds the lock when the host
preempts it for another process keeps every real-time thread of its process waiting until the
scheduler gives it the CPU back: on a 2-CPU host at load 6 to 9, serial readers (SCHED_FIFO) in
a process with two such threads saw gaps of up to 650 ms in the angle encoder's and the Razor's
streams, both at once, while the emulators sent every frame on time (at most 7 ms apart). With
those threads under SCHED_RR here the holder is not preempted by other processes, and in most
runs the gaps stayed within 9 to 23 ms (20 s each, ``bench/sensor_gaps.py``; what is left is
the kernel's hand-over of pty bytes, docs/decisions.md). The interpreter lock bounds what
these threads take from the host: about one CPU, and the switch interval hands it to a device
thread that asks for it."""


def request_fifo(priority: int) -> bool:
    """Put the calling thread under SCHED_FIFO at ``priority``; whether it was granted.

    Threads it starts afterwards inherit the policy (Linux threads do by default).
    """
    return _request("SCHED_FIFO", priority)


def request_background_realtime() -> bool:
    """Put the calling thread under SCHED_RR at :data:`BACKGROUND_RR_PRIORITY`; whether granted.

    For the main thread of a process with real-time threads, before it starts any other: the
    threads it starts inherit the policy, and those that answer on a deadline raise their own.
    """
    return _request("SCHED_RR", BACKGROUND_RR_PRIORITY)


def lower_to_background() -> None:
    """Put the calling thread at the background priority, or the default policy where the host
    refuses real-time scheduling.

    For a worker started from a higher real-time thread, whose priority it would otherwise
    inherit: a long computation (a fit) at the control thread's priority starves the device
    threads the ticks wait on; under the default policy it would hold the interpreter lock
    while preempted (:data:`BACKGROUND_RR_PRIORITY`).
    """
    if not request_background_realtime() and hasattr(os, "sched_setscheduler"):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def _request(policy: str, priority: int) -> bool:
    """The calling thread under ``os.<policy>`` at ``priority``; whether it was granted."""
    if not hasattr(os, "sched_setscheduler"):
        return False  # and the policies' constants may be missing too
    try:
        # pid 0 = the calling thread on Linux.
        os.sched_setscheduler(0, getattr(os, policy), os.sched_param(priority))
    except (PermissionError, OSError):
        return False  # needs CAP_SYS_NICE or RLIMIT_RTPRIO
    return True
