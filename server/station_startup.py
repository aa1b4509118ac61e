"""A station whose devices are built on a thread of their own once the API listens.

Building the station imports and starts the device stack (the simulated subject's filters
alone take scipy, most of a second on a small machine), so ``fes-station serve`` answers its
health check first and builds the station afterwards. Until the station is ready the health
check says ``starting`` (HTTP 503, so a load balancer or monitor does not route to it yet)
and no session can be created or armed (409, naming the state). A stop signal during the
build latches it: a station built after :meth:`StationStartup.shut_down` is closed at once,
never handed to the app, so it never stimulates.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from enum import StrEnum
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the device stack is imported by whoever builds the station, when it does
    from server.station_service import Station


class StartupState(StrEnum):
    STARTING = "starting"
    READY = "ready"
    FAILED = "failed"
    STOPPED = "stopped"
    """Shut down (a stop signal, or the server stopping) before or after the station was ready."""


class StationStartup:
    """Builds the station once (:meth:`start`) and hands it to whoever waits for it.

    ``when_ready`` callbacks run on the build thread, in the order they were added, under the
    lock :meth:`shut_down` takes: once ``shut_down`` returns none runs any more and none is
    half-way. ``when_failed`` runs on the build thread with the error of a failed build.
    """

    def __init__(
        self,
        build: Callable[[], Station],
        when_failed: Callable[[BaseException], None] = lambda _error: None,
    ) -> None:
        self._build = build
        self._when_failed = when_failed
        self._when_ready: list[Callable[[Station], None]] = []
        self._lock = threading.Lock()
        self._state = StartupState.STARTING
        self._station: Station | None = None
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        """Why the build failed (state ``failed``), else None."""

    @property
    def state(self) -> StartupState:
        return self._state

    @property
    def station(self) -> Station | None:
        """The station once ready (and after it was stopped, to be closed), else None."""
        return self._station

    def when_ready(self, callback: Callable[[Station], None]) -> None:
        """Call ``callback(station)`` once the station is built (not if it never is)."""
        with self._lock:
            self._when_ready.append(callback)

    def start(self) -> None:
        """Build the station on a thread of its own."""
        self._thread = threading.Thread(target=self._run, name="station-startup", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        if self._state is StartupState.STOPPED:  # stopped before the API even listened
            return
        try:
            station = self._build()
        except BaseException as error:
            with self._lock:
                self.error = error
                if self._state is StartupState.STARTING:
                    self._state = StartupState.FAILED
            self._when_failed(error)
            return
        with self._lock:
            self._station = station
            if self._state is StartupState.STOPPED:
                station.close("the station was stopped while it started")
                return
            self._state = StartupState.READY
            for callback in self._when_ready:
                callback(station)

    def shut_down(self, reason: str) -> None:
        """Stimulation off for good: a station being built is closed when it is, one that is
        ready is shut down (:meth:`Station.shut_down`); idempotent."""
        with self._lock:
            self._state = StartupState.STOPPED
            station = self._station
        if station is not None:
            station.shut_down(reason)

    def close(self, reason: str) -> None:
        """:meth:`shut_down`, wait for a build under way, then close the station if built."""
        self.shut_down(reason)
        if self._thread is not None:
            self._thread.join()
        if self._station is not None:
            self._station.close(reason)
