"""A clinician UI on a test station's services, a clock the test moves, and the UI's tabs opened
by socket tabs, their GUI handles found by label."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from tests.server.station_api import StationApi
from tests.waiting import wait_until
from tests.web.app_context import services_of
from tests.web.socket_tab import SocketTab
from web.clinician_ui import ClinicianUi
from web.panel_context import PanelBuilder
from web.panels import PANELS
from web.ui_tab import UiTab


@dataclass
class FakeClock:
    now: float = 1000.0

    def __call__(self) -> float:
        return self.now


def ui_on(
    api: StationApi, clock: FakeClock, *, live: bool, panels: Sequence[PanelBuilder] = PANELS
) -> ClinicianUi:
    state = api.app.state
    return ClinicianUi(
        services_of(api.app),
        throttle=state.login_throttle,
        directory=state.users,
        live=state.live if live else None,
        port=0,
        clock=clock,
        panels=panels,
    )


def open_tab(ui: ClinicianUi, sockets: list[SocketTab]) -> UiTab:
    """A new tab of ``ui`` (its socket kept in ``sockets``, to close)."""
    socket = SocketTab(ui.server)
    sockets.append(socket)
    client_id = socket.client.client_id
    wait_until(lambda: client_id in ui.tabs, what="the UI's tab")
    return ui.tabs[client_id]


def _walk(container: Any) -> Iterator[Any]:
    for child in list(container._children.values()):
        yield child
        if hasattr(child, "_children"):
            yield from _walk(child)


def handles(tab: UiTab) -> list[Any]:
    """Every GUI handle of the tab, in folders too, and in open modals."""
    gui = tab.client.gui
    found = list(_walk(gui._container_handle_from_uuid["root"]))
    for modal in list(gui._modal_handle_from_uuid.values()):
        found.extend(_walk(modal))
    return found


def labels(tab: UiTab) -> list[str]:
    return [label for handle in handles(tab) if (label := getattr(handle, "label", None))]


def handle(tab: UiTab, label: str) -> Any:
    """The tab's one handle labelled ``label``."""
    [found] = [h for h in handles(tab) if getattr(h, "label", None) == label]
    return found


def click(tab: UiTab, label: str) -> None:
    """Press the button labelled ``label`` (its callbacks run before this returns)."""
    handle(tab, label).value = True


def log_in(tab: UiTab, username: str, password: str) -> None:
    handle(tab, "Username").value = username
    handle(tab, "Password").value = password
    click(tab, "Log in")
