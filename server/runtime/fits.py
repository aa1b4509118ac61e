"""The runtime's fit worker: the pipeline's fit requests, computed off the control thread.

A calibration's analysis (``control_core.fitting``) takes longer than a period, so the control
thread never computes it: after each tick the runtime hands the pipeline's new fit request to
this worker, and at a later tick boundary (with the commands) hands the value back. On the
wall clock the request runs on a worker thread and its value applies at the first tick
boundary after it finished. On a virtual clock it is computed at once, on the caller's thread,
and applied exactly :data:`VIRTUAL_FIT_DELAY_TICKS` tick boundaries later, so runs stay
deterministic (the same ticks, bit for bit, whatever the machine's speed).
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

from control_core.fitting import FitRequest
from devices.realtime import lower_to_background

VIRTUAL_FIT_DELAY_TICKS = 1
"""Virtual clock: tick boundaries between a request and its value: the next one, the earliest
a value computed off the tick can apply on the wall clock too."""


@dataclass(frozen=True, slots=True)
class _Pending:
    request: FitRequest
    future: Future[Any]
    due_tick: int


class FitWorker:
    """Computes fit requests on a worker thread (wall clock) or at once (virtual clock)."""

    def __init__(self, *, virtual: bool) -> None:
        self.virtual = virtual
        self._executor: ThreadPoolExecutor | None = None
        self._pending: list[_Pending] = []

    def submit(self, request: FitRequest, tick: int) -> None:
        """Start ``request``, issued by tick ``tick`` (control thread)."""
        if self.virtual:
            future: Future[Any] = Future()
            try:
                future.set_result(request.run())
            except Exception as error:  # re-raised where the value is applied
                future.set_exception(error)
            self._pending.append(_Pending(request, future, tick + VIRTUAL_FIT_DELAY_TICKS))
            return
        if self._executor is None:
            # Started from the control thread, the worker would inherit its SCHED_FIFO: a
            # fit of hundreds of milliseconds would then starve the device threads. It runs
            # below them, at the background priority of the process's other threads.
            self._executor = ThreadPoolExecutor(
                max_workers=1, thread_name_prefix="fes-fit", initializer=lower_to_background
            )
        self._pending.append(_Pending(request, self._executor.submit(request.run), tick + 1))

    def ready(self, tick: int) -> list[tuple[FitRequest, Future[Any]]]:
        """The requests whose values apply at the boundary before tick ``tick`` (removed)."""
        if not self._pending:
            return []
        due = [p for p in self._pending if p.due_tick <= tick and p.future.done()]
        if due:
            self._pending = [p for p in self._pending if p not in due]
        return [(p.request, p.future) for p in due]

    @property
    def busy(self) -> bool:
        """True while a request has not been handed back."""
        return bool(self._pending)

    def close(self) -> None:
        """Forget pending requests and end the worker thread (it finishes a running fit)."""
        self._pending = []
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
            self._executor = None
