"""Run the station: the REST/WebSocket API (uvicorn) and the status page (viser).

``fes-station serve`` (``server.cli.serve``) builds the station's devices (all simulated by
default), hands them to the app, whose lifespan migrates the database and runs sessions on
them, and starts the viser status page on its own port. SIGINT and SIGTERM stop uvicorn
gracefully: the lifespan ends the running session (stimulation off first, the recording
flushed), then the station's devices are closed and the page stopped. Stimulation is also
switched off at interpreter exit, whatever else happens (DESIGN.md §6.5: ScienceMode 1 has no
watchdog, so the host must stop it on every exit path).
"""

from __future__ import annotations

import atexit
import signal
import sys
from types import FrameType
from typing import TextIO

import uvicorn

from devices.station import StationConfig
from server.api import create_app
from server.settings import Settings
from server.station_service import Station
from web.status import StatusPage

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _stop_requested(_signal: int, _frame: FrameType | None) -> None:
    """uvicorn re-raises the signal that stopped it once it has shut down; by then everything
    is stopped, so the process ends normally (exit status 0) instead of being killed."""


def serve(settings: Settings, devices: StationConfig, *, out: TextIO = sys.stdout) -> int:
    """Serve until SIGINT/SIGTERM; returns the exit status."""
    station = Station.from_config(settings.station_id, devices)
    atexit.register(station.close, "the station process exited")
    for stop_signal in STOP_SIGNALS:
        signal.signal(stop_signal, _stop_requested)
    app = create_app(settings, station=station)
    server = uvicorn.Server(
        uvicorn.Config(
            app, host=settings.host, port=settings.http_port, log_level="warning", lifespan="on"
        )
    )
    page = StatusPage(station, host=settings.host, port=settings.viser_port)
    try:
        print(f"FES Station {settings.station_id}: devices {devices.source}", file=out)
        print(f"API:         http://{settings.host}:{settings.http_port}/api/v1", file=out)
        print(f"Status page: http://{settings.host}:{page.port}/", file=out, flush=True)
        server.run()
    finally:
        page.stop()
        station.close("the station server stopped")
    return 0 if server.started else 1
