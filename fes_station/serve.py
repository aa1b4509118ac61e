"""Run the station: the REST/WebSocket API (uvicorn) and the clinician UI (viser).

The composition root, above both ``server`` and ``web``: ``fes-station serve``
(:mod:`fes_station.serve_command`) starts the app, whose lifespan migrates the database, and
once the API listens builds the station's devices (all simulated by default) on a thread of
their own (:mod:`server.station_startup`: until they are ready the health check answers 503
``starting`` and sessions are refused), then hands them to the app, which runs sessions on them,
and starts the clinician UI (:mod:`web.clinician_ui`) on its own host and port, with the app's
services (the device stack and viser take a second or
more to import and start: the API answers first). A station that fails to build stops the
server and its error is raised. SIGINT and SIGTERM first latch stimulation off
(:meth:`StationStartup.shut_down`: a station still being built never starts; a ready one's
runtime stops and no new one begins), before
uvicorn's graceful drain, which may wait long for open requests; then uvicorn shuts down as
usual: the lifespan ends the running session (the recording and the audit flushed), the
station's devices are closed and the UI stopped. Stimulation is also switched off at
interpreter exit, whatever else happens (ScienceMode 1 has no watchdog, so the host must
stop it on every exit path).
"""

from __future__ import annotations

import atexit
import signal
import socket
import sys
import threading
from collections.abc import Callable
from types import FrameType
from typing import TYPE_CHECKING, TextIO

import uvicorn
from fastapi import FastAPI

from devices.station import StationConfig
from server.api import create_app
from server.settings import Settings
from server.station_service import Station
from server.station_startup import StationStartup

if TYPE_CHECKING:
    from web.clinician_ui import ClinicianUi

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _stop_requested(_signal: int, _frame: FrameType | None) -> None:
    """uvicorn re-raises the signal that stopped it once it has shut down; by then everything
    is stopped, so the process ends normally (exit status 0) instead of being killed."""


LATCH_TIMEOUT_S = 2.0
"""How long a stop signal waits for stimulation to be off before the drain starts anyway: the
latch itself takes microseconds; stopping the stimulator (≤ 0.1 s) and joining the control
thread (≤ 1 s) are bounded; the wait only ends early if a lock is held by the very thread the
signal interrupted."""


class StationServer(uvicorn.Server):
    """uvicorn, but a stop signal latches the station's stimulation off before anything else
    (whether the station is still starting or ready),
    and ``when_listening(server)`` is called once its socket listens (not if start-up failed).

    The latch runs on a thread of its own, because the signal interrupts the event loop's
    thread wherever it is, possibly inside a lock the latch needs.
    """

    def __init__(
        self,
        config: uvicorn.Config,
        station: StationStartup,
        out: TextIO,
        when_listening: Callable[[uvicorn.Server], None],
    ) -> None:
        super().__init__(config)
        self.station = station
        self.out = out
        self.when_listening = when_listening

    async def startup(self, sockets: list[socket.socket] | None = None) -> None:
        await super().startup(sockets)
        if self.started:
            self.when_listening(self)

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        name = signal.Signals(sig).name
        latch = threading.Thread(
            target=self.station.shut_down,
            args=(f"the station received {name}",),
            name="stop-signal-latch",
        )
        latch.start()
        latch.join(LATCH_TIMEOUT_S)
        done = "latched off" if not latch.is_alive() else "being latched off"
        print(f"{name}: stimulation {done}; draining connections", file=self.out, flush=True)
        super().handle_exit(sig, frame)


class LateClinicianUi:
    """The clinician UI, imported and started on a thread of its own by :meth:`start` (once the
    station is ready and attached to ``app``, whose services it uses); a UI that fails to start
    asks the API server to exit, and :meth:`stop` raises its error."""

    def __init__(self, app: FastAPI, out: TextIO) -> None:
        self.app = app
        self.out = out
        self._ui: ClinicianUi | None = None
        self._error: BaseException | None = None
        self._thread: threading.Thread | None = None

    def start(self, server: uvicorn.Server, station: Station) -> None:
        self._thread = threading.Thread(
            target=self._run, args=(server, station), name="clinician-ui-start", daemon=True
        )
        self._thread.start()

    def _run(self, server: uvicorn.Server, station: Station) -> None:
        state = self.app.state
        try:
            # viser only once the API answers
            from web.clinician_ui import ClinicianUi  # noqa: PLC0415
            from web.panel_context import UiServices  # noqa: PLC0415

            services = UiServices(state.settings, state.session_factory, state.sessions, station)
            self._ui = ClinicianUi(
                services, throttle=state.login_throttle, directory=state.users, live=state.live
            )
        except BaseException as error:
            self._error = error
            server.should_exit = True
            return
        print(
            f"Clinician UI: http://{state.settings.ui_host}:{self._ui.port}/",
            file=self.out,
            flush=True,
        )

    def stop(self) -> None:
        if self._thread is not None:
            self._thread.join()
        if self._ui is not None:
            self._ui.stop()
        if self._error is not None:
            raise self._error


def serve(settings: Settings, devices: StationConfig, *, out: TextIO = sys.stdout) -> int:
    """Serve until SIGINT/SIGTERM; returns the exit status."""

    def stop_server(_error: BaseException) -> None:
        server.should_exit = True

    def start_station(listening: uvicorn.Server) -> None:
        # After the app's lifespan asked for the station: the API attaches it before the page.
        station.when_ready(lambda ready: page.start(listening, ready))
        station.start()

    station = StationStartup(lambda: Station.from_config(settings.station_id, devices), stop_server)
    atexit.register(station.close, "the station process exited")
    for stop_signal in STOP_SIGNALS:
        signal.signal(stop_signal, _stop_requested)
    app = create_app(settings, station_startup=station)
    page = LateClinicianUi(app, out)
    server = StationServer(
        uvicorn.Config(
            app,
            host=settings.host,
            port=settings.http_port,
            log_level="warning",
            lifespan="on",
            # A WebSocket message is a request too: held to the body limit (close code 1009).
            ws_max_size=settings.max_body_bytes,
        ),
        station,
        out,
        when_listening=start_station,
    )
    try:
        print(f"FES Station {settings.station_id}: devices {devices.source}", file=out)
        print(
            f"API:         http://{settings.host}:{settings.http_port}/api/v1", file=out, flush=True
        )
        server.run()
    finally:
        try:
            page.stop()
        finally:
            station.close("the station server stopped")
    if station.error is not None:
        raise station.error
    return 0 if server.started else 1
