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


def _task_groups(names: Mapping[int, str] | None) -> dict[int, str]:
    """This process's threads (native id) and their groups; ``names``: native thread id → the
    name to use instead of the thread's own."""
    own: dict[int, str] = {
        thread.native_id: thread.name
        for thread in threading.enumerate()
        if thread.native_id is not None
    }
    own.update(names or {})
    return {
        int(task): _group(own.get(int(task), "other")) for task in os.listdir("/proc/self/task")
    }


def thread_cpu_s(names: Mapping[int, str] | None = None) -> dict[str, float]:
    """CPU seconds (user + system) so far of this process's threads, summed per group;
    ``names``: native thread id → the name to use instead of the thread's own."""
    totals: dict[str, float] = {}
    for task, group in _task_groups(names).items():
        try:
            with open(f"/proc/self/task/{task}/stat") as stat:
                fields = stat.read().rsplit(")", 1)[1].split()
        except OSError:  # the thread ended meanwhile
            continue
        cpu_s = (int(fields[11]) + int(fields[12])) / CLOCK_TICKS_PER_S  # utime, stime
        totals[group] = totals.get(group, 0.0) + cpu_s
    return totals


def thread_preemptions(names: Mapping[int, str] | None = None) -> dict[str, float]:
    """How often so far the kernel took a core from this process's threads while they could
    run (involuntary context switches), summed per group (``names`` as for
    :func:`thread_cpu_s`). A thread holding the GIL when preempted keeps every other thread,
    the control loop too, waiting until it runs again."""
    totals: dict[str, float] = {}
    for task, group in _task_groups(names).items():
        try:
            with open(f"/proc/self/task/{task}/status") as status:
                lines = status.read().splitlines()
        except OSError:  # the thread ended meanwhile
            continue
        for line in lines:
            if line.startswith("nonvoluntary_ctxt_switches:"):
                totals[group] = totals.get(group, 0.0) + int(line.split()[1])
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


def process_kind(pid: int) -> str:
    """What a process is: chromium's ``--type=`` of it (``renderer``, ``gpu-process``, …),
    ``browser`` for chromium's main process, else the program's name. (Chromium rewrites its
    children's command lines into one string, so the flag is looked for in all of it.)"""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as cmdline:
            command = cmdline.read().decode(errors="replace").replace("\0", " ")
    except OSError:
        return "gone"
    found = re.search(r"--type=(\S+)", command)
    if found:
        return found.group(1)
    program = os.path.basename(command.split(" ", 1)[0])
    return "browser" if program.startswith("chrom") else program


def process_tree_cpu_s(root: int) -> dict[int, tuple[str, float]]:
    """Per process of ``root`` and its descendants: its kind (:func:`process_kind`) and CPU
    seconds (user + system of all its threads) so far."""
    parents: dict[int, int] = {}
    cpu: dict[int, float] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as stat:
                fields = stat.read().rsplit(")", 1)[1].split()
        except OSError:  # ended meanwhile
            continue
        parents[int(entry)] = int(fields[1])
        cpu[int(entry)] = (int(fields[11]) + int(fields[12])) / CLOCK_TICKS_PER_S
    tree, frontier = {root}, [root]
    while frontier:
        parent = frontier.pop()
        children = [pid for pid, ppid in parents.items() if ppid == parent and pid not in tree]
        tree.update(children)
        frontier += children
    return {pid: (process_kind(pid), cpu[pid]) for pid in tree if pid in cpu}


def process_cpu_share(
    before: Mapping[int, tuple[str, float]], after: Mapping[int, tuple[str, float]], span_s: float
) -> dict[str, float]:
    """Per kind of process, the share of one core its processes used between two
    :func:`process_tree_cpu_s` readings (a process started meanwhile counts from zero)."""
    shares: dict[str, float] = {}
    for pid, (kind, cpu_s) in after.items():
        used = cpu_s - (before[pid][1] if pid in before else 0.0)
        shares[kind] = shares.get(kind, 0.0) + used / span_s
    return shares
