"""Run the station: the REST/WebSocket API (uvicorn) and the clinician UI (viser).

The composition root, above both ``server`` and ``web``: ``fes-station serve``
(:mod:`fes_station.serve_command`) starts uvicorn at once on a stand-in for the API
(:mod:`fes_station.late_api`: until the API has started its health check answers 503
``starting`` and every other request is refused with 503), which imports and builds the app on
a thread of its own and runs its lifespan: the database is migrated and opened. A migration
that fails stops serve with one line naming the database and the cause (exit status 1). Once
the API has started, the station's devices (all simulated by default) are built on a thread
of their own (:mod:`server.station_startup`: until they are ready the health check still
answers 503 ``starting`` and sessions are refused), then handed to the app, which runs
sessions on them, and the clinician UI (:mod:`web.clinician_ui`) starts on its own host and
port, with the app's services (the API, the device stack and viser each take a second or more
to import and start on a small machine: the health check answers first). A station that fails
to build stops the server and its error is raised. SIGINT and SIGTERM first latch stimulation
off (:meth:`StationStartup.shut_down`: a station not built yet never starts; a ready one's
runtime stops and no new one begins), before uvicorn's graceful drain, which may wait long for
open requests; then uvicorn shuts down as usual: the lifespan ends the running session (the
recording and the audit flushed), the station's devices are closed and the UI stopped.
Stimulation is also switched off at interpreter exit, whatever else happens (ScienceMode 1 has
no watchdog, so the host must stop it on every exit path).
"""

from __future__ import annotations

import atexit
import os
import signal
import sys
import threading
from types import FrameType
from typing import TYPE_CHECKING, TextIO

import uvicorn

from devices.realtime import request_background_realtime
from fes_station.late_api import LateApi
from server.services.health import api_starting_report
from server.settings import Settings
from server.station_startup import StationStartup

# The API, the device stack and viser are imported once uvicorn listens (see the docstring).
if TYPE_CHECKING:
    from fastapi import FastAPI

    from devices.station import StationConfig
    from server.station_service import Station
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
    (whether the station is still starting or ready).

    The latch runs on a thread of its own, because the signal interrupts the event loop's
    thread wherever it is, possibly inside a lock the latch needs.
    """

    def __init__(self, config: uvicorn.Config, station: StationStartup, out: TextIO) -> None:
        super().__init__(config)
        self.station = station
        self.out = out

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

    def __init__(self, out: TextIO) -> None:
        self.out = out
        self._ui: ClinicianUi | None = None
        self._error: BaseException | None = None
        self._thread: threading.Thread | None = None

    def start(self, server: uvicorn.Server, app: FastAPI, station: Station) -> None:
        self._thread = threading.Thread(
            target=self._run, args=(server, app, station), name="clinician-ui-start", daemon=True
        )
        self._thread.start()

    def _run(self, server: uvicorn.Server, app: FastAPI, station: Station) -> None:
        state = app.state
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
    # Before any thread starts, so that all inherit it: the threads that hold the interpreter
    # lock between the device and control threads' turns are not put aside for the host's
    # other processes while they hold it (devices.realtime.BACKGROUND_RR_PRIORITY).
    request_background_realtime()
    # Before numpy loads: OpenBLAS's worker threads would inherit that policy, and after each
    # call they spin for about 0.1 s, which at a real-time priority keeps the kernel's workers
    # of the default policy (the hand-over of serial bytes) off those CPUs. The station's
    # matrices are small: one thread computes them.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

    def stop_server(_error: BaseException) -> None:
        server.should_exit = True

    def build_station() -> Station:
        from server.station_service import Station  # noqa: PLC0415

        return Station.from_config(settings.station_id, devices)

    def build_api() -> FastAPI:
        from server.api import create_app  # noqa: PLC0415

        return create_app(settings, station_startup=station)

    def start_station(app: FastAPI) -> None:
        # After the app's lifespan asked for the station: the API attaches it before the page.
        station.when_ready(lambda ready: page.start(server, app, ready))
        station.start()

    station = StationStartup(build_station, stop_server)
    atexit.register(station.close, "the station process exited")
    for stop_signal in STOP_SIGNALS:
        signal.signal(stop_signal, _stop_requested)
    api = LateApi(
        build_api,
        api_starting_report(settings),
        when_started=start_station,
        when_failed=stop_server,
    )
    page = LateClinicianUi(out)
    server = StationServer(
        uvicorn.Config(
            api,
            host=settings.host,
            port=settings.http_port,
            log_level="warning",
            lifespan="on",
            # A WebSocket message is a request too: held to the body limit (close code 1009).
            ws_max_size=settings.max_body_bytes,
        ),
        station,
        out,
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
    if api.error is not None:
        from server.db import MigrationError  # noqa: PLC0415

        if not isinstance(api.error, MigrationError):
            raise api.error
        print(f"fes-station: error: {api.error}", file=sys.stderr, flush=True)
        return 1
    if station.error is not None:
        raise station.error
    return 0 if server.started else 1
