"""Where a process's time goes, for benchmarks: CPU seconds per thread group (Linux /proc) and
the garbage collector's pauses (every thread waits while one runs: it holds the GIL)."""

from __future__ import annotations

import gc
import os
import re
import threading
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

CLOCK_TICKS_PER_S = os.sysconf("SC_CLK_TCK")


def _group(name: str) -> str:
    """A thread's group: its name without the numbers that tell threads of a pool apart."""
    return re.sub(r"[-_]?\d+", "", name.split(" (", maxsplit=1)[0]) or name


def thread_cpu_s(names: Mapping[int, str] | None = None) -> dict[str, float]:
    """CPU seconds (user + system) so far of this process's threads, summed per group;
    ``names``: native thread id → the name to use instead of the thread's own."""
    own: dict[int, str] = {
        thread.native_id: thread.name
        for thread in threading.enumerate()
        if thread.native_id is not None
    }
    own.update(names or {})
    totals: dict[str, float] = {}
    for task in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{task}/stat") as stat:
                fields = stat.read().rsplit(")", 1)[1].split()
        except OSError:  # the thread ended meanwhile
            continue
        cpu_s = (int(fields[11]) + int(fields[12])) / CLOCK_TICKS_PER_S  # utime, stime
        group = _group(own.get(int(task), "other"))
        totals[group] = totals.get(group, 0.0) + cpu_s
    return totals


def cpu_share(
    before: Mapping[str, float], after: Mapping[str, float], span_s: float
) -> dict[str, float]:
    """Per group, the share of one core used between two :func:`thread_cpu_s` readings."""
    return {group: (after[group] - before.get(group, 0.0)) / span_s for group in after}


@dataclass
class GcPauses:
    """The collections that ran while :meth:`recording`: (monotonic start, generation, s)."""

    pauses: list[tuple[float, int, float]] = field(default_factory=list)
    _started: float = 0.0

    def _callback(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._started = time.perf_counter()
        else:
            now = time.perf_counter()
            start = time.monotonic() - (now - self._started)
            self.pauses.append((start, int(info["generation"]), now - self._started))

    @contextmanager
    def recording(self) -> Iterator[GcPauses]:
        gc.callbacks.append(self._callback)
        try:
            yield self
        finally:
            gc.callbacks.remove(self._callback)

    def within(self, window: tuple[float, float]) -> list[tuple[float, int, float]]:
        return [pause for pause in self.pauses if window[0] <= pause[0] < window[1]]
