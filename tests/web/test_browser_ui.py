"""The clinician UI in a real browser: Debian's chromium (Playwright) on the UI of the real app,
its simulated station on the virtual clock and its live publisher feeding the tabs.

A person's view: the login form alone before login; a clinician logs in through the form and
sees the EMERGENCY STOP; a viewer's ``Arm`` is disabled; during a session the live ``θ (rad)``
moves on screen, and the EMERGENCY STOP aborts the session (read back over REST) and says so.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from playwright.sync_api import Browser, Page, expect

from server.security import Role
from tests.server.api_settings import PASSWORD
from tests.server.station_api import USERS, StationApi
from tests.waiting import wait_until
from tests.web.browser import chromium, labelled_input, log_in, open_page, screenshot
from tests.web.ui_harness import FakeClock, ui_on
from web.clinician_ui import ClinicianUi

pytestmark = pytest.mark.browser

STEPS = {
    "phases": [
        {
            "kind": "angle_control",
            "duration_s": 20.0,
            "reference": {"shape": "steps", "levels_rad": [0.1, 0.2], "step_duration_s": 2.0},
        }
    ]
}
"""Angle control for 20 s (556 ticks) towards 0.1 rad, then 0.2 rad: θ moves."""

CHUNK_TICKS = 28
"""About 1 s of control, run at once on the virtual clock between two looks at the page."""


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    with chromium() as launched:
        yield launched


@pytest.fixture
def ui(api: StationApi, clock: FakeClock) -> Iterator[ClinicianUi]:
    """The UI on the app's services, fed by the app's live publisher."""
    ui = ui_on(api, clock, live=True)
    yield ui
    ui.stop()


@pytest.fixture
def page(browser: Browser, ui: ClinicianUi) -> Iterator[Page]:
    page = open_page(browser, ui.port)
    expect(page.get_by_role("button", name="Log in", exact=True)).to_be_visible()
    yield page
    page.close()


@pytest.fixture
def session_id(api: StationApi) -> Iterator[int]:
    """A created session of a new, calibrated subject; stopped (if still open) after the test."""
    session_id = api.session(api.calibrated_subject(), STEPS)
    yield session_id
    api.end(session_id)


def _state(api: StationApi, session_id: int) -> str:
    state: str = api.ok(api.get(f"/sessions/{session_id}"))["state"]
    return state


def _logged_in(page: Page, role: Role) -> None:
    log_in(page, USERS[role], PASSWORD)
    expect(page.get_by_text(f"Logged in as {USERS[role]} ({role.value})")).to_be_visible()


def test_before_login_the_page_shows_the_login_form_only(page: Page, session_id: int) -> None:
    expect(labelled_input(page, "Username")).to_be_visible()
    expect(labelled_input(page, "Password")).to_be_visible()
    for label in ("EMERGENCY STOP", "Arm", "Start", "Log out"):
        expect(page.get_by_role("button", name=label, exact=True)).to_have_count(0)
    expect(page.get_by_text("θ (rad)", exact=True)).to_have_count(0)
    expect(page.get_by_text(f"#{session_id}")).to_have_count(0)
    screenshot(page, "login")


def test_a_clinician_logs_in_through_the_form_and_sees_the_emergency_stop_and_can_arm(
    page: Page, session_id: int
) -> None:
    _logged_in(page, Role.CLINICIAN)
    expect(page.get_by_role("button", name="EMERGENCY STOP", exact=True)).to_be_visible()
    expect(page.get_by_role("button", name="Arm", exact=True)).to_be_enabled()
    expect(labelled_input(page, "Username")).to_have_count(0)  # the form is gone


def test_a_viewer_sees_arm_disabled(page: Page, session_id: int) -> None:
    _logged_in(page, Role.VIEWER)
    expect(page.get_by_role("button", name="EMERGENCY STOP", exact=True)).to_be_enabled()
    for label in ("Arm", "Start", "Stop"):
        expect(page.get_by_role("button", name=label, exact=True)).to_be_disabled()


def test_theta_moves_on_screen_during_a_session_and_the_emergency_stop_aborts_it(
    api: StationApi, page: Page, session_id: int
) -> None:
    _logged_in(page, Role.CLINICIAN)
    page.get_by_role("button", name="Arm", exact=True).click()
    page.get_by_role("button", name="Arm now", exact=True).click()
    start = page.get_by_role("button", name="Start", exact=True)
    expect(start).to_be_enabled()
    start.click()
    wait_until(lambda: _state(api, session_id) == "running", what="the session to run")
    theta = page.get_by_label("θ (rad)", exact=True)  # a number input: its label is wired
    api.station.run_virtual(CHUNK_TICKS)  # θ leaves 0 (the first second rounds to 0.000)
    shown: list[str] = []
    for _ in range(3):
        assert api.station.run_virtual(CHUNK_TICKS) == CHUNK_TICKS
        latest = api.station.status().latest
        assert latest is not None
        expected = str(round(latest["theta"], 3))
        expect(theta).to_have_value(expected)  # the last tick's θ, three decimals
        shown.append(expected)
    assert len(set(shown)) == 3, shown  # it moved on screen, towards the reference
    screenshot(page, "session")
    page.get_by_role("button", name="EMERGENCY STOP", exact=True).click()
    # Confirmed on screen by a notification naming the supervisor's state after the stop (the
    # line under the button says so too, until the next live frame rewrites it in the same words).
    confirmation = page.get_by_role("alert").filter(has_text="EMERGENCY STOP: stimulation off")
    expect(confirmation).to_contain_text("Supervisor faulted: a fault latched stimulation off")
    screenshot(page, "emergency-stop")
    assert api.wait_for_end(session_id)["state"] == "aborted"
