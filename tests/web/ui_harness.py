"""A clinician UI on a test station's services, and a clock the test moves."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from tests.server.station_api import StationApi
from web.clinician_ui import ClinicianUi
from web.panel_context import PanelBuilder, UiServices
from web.panels import PANELS


@dataclass
class FakeClock:
    now: float = 1000.0

    def __call__(self) -> float:
        return self.now


def services_of(api: StationApi) -> UiServices:
    state = api.app.state
    return UiServices(state.settings, state.session_factory, state.sessions, state.station)


def ui_on(
    api: StationApi, clock: FakeClock, *, live: bool, panels: Sequence[PanelBuilder] = PANELS
) -> ClinicianUi:
    state = api.app.state
    return ClinicianUi(
        services_of(api),
        throttle=state.login_throttle,
        directory=state.users,
        live=state.live if live else None,
        port=0,
        clock=clock,
        panels=panels,
    )
