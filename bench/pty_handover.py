"""The kernel's share of a serial stream's delay: a pty against a socket pair, no Python lock.

Two processes, each one thread, for each transport at the same time: a writer under SCHED_FIFO
(priority 40, as an emulator's thread) sends 20 bytes every 5 ms, a reader under SCHED_FIFO
(45, as the station's serial reader) timestamps each read. Neither process has another thread,
so no interpreter lock is waited for. A pty hands the writer's bytes to the reader's side on a
kernel worker thread of the default policy; a socket pair wakes the reader directly. Gaps that
the pty shows and the socket pair does not are that worker waiting for a CPU.

    .venv/bin/python bench/pty_handover.py [--duration-s 15]
"""

from __future__ import annotations

import argparse
import os
import select
import socket
import time
import tty
from collections.abc import Callable

import numpy as np

from devices.realtime import DEVICE_IO_FIFO_PRIORITY, EMULATOR_FIFO_PRIORITY, request_fifo

PERIOD_S = 0.005
MESSAGE = b"x" * 20
THRESHOLDS_MS = (25.0, 40.0, 60.0)
_SELECT_S = 0.05


def write_every_period(write: Callable[[bytes], object], duration_s: float) -> None:
    """The writer process: ``MESSAGE`` every ``PERIOD_S`` on absolute deadlines."""
    request_fifo(EMULATOR_FIFO_PRIORITY)
    deadline = time.monotonic()
    end = deadline + duration_s
    while deadline < end:
        write(MESSAGE)
        deadline += PERIOD_S
        time.sleep(max(0.0, deadline - time.monotonic()))


def read_times(fd: int, duration_s: float) -> list[float]:
    """The reader process: the time of every read from ``fd``."""
    request_fifo(DEVICE_IO_FIFO_PRIORITY)
    times: list[float] = []
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        if select.select([fd], [], [], _SELECT_S)[0] and os.read(fd, 4096):
            times.append(time.monotonic())
    return times


def measure(name: str, read_fd: int, write: Callable[[bytes], object], duration_s: float) -> int:
    """Fork the writer and the reader of one transport; the reader's pid (it prints its line)."""
    if os.fork() == 0:
        write_every_period(write, duration_s + 0.5)
        os._exit(0)
    reader = os.fork()
    if reader == 0:
        gaps = np.diff(read_times(read_fd, duration_s)) * 1e3
        over = ", ".join(f">{limit:.0f} ms {int((gaps > limit).sum())}" for limit in THRESHOLDS_MS)
        line = (
            f"{name:>11}: {gaps.size + 1} reads, gap p50 {np.percentile(gaps, 50):.1f} ms, "
            f"p99 {np.percentile(gaps, 99):.1f} ms, max {gaps.max():.1f} ms; {over}\n"
        )
        os.write(1, line.encode())  # one write: the other transport's reader prints too
        os._exit(0)
    return reader


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration-s", type=float, default=15.0, help="seconds measured (15)")
    args = parser.parse_args()
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    ours, theirs = socket.socketpair()
    measure("pty", slave, lambda data: os.write(master, data), args.duration_s)
    measure("socket pair", theirs.fileno(), ours.send, args.duration_s)
    for _ in range(4):
        os.wait()
    print(f"load average {os.getloadavg()[0]:.1f} (1 min), {os.cpu_count()} CPUs")


if __name__ == "__main__":
    main()
