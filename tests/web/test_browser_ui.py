"""The clinician UI in a real browser: Debian's chromium (Playwright) on the UI of the real app.

A person's view, on the app's simulated station on the virtual clock and its live publisher
feeding the tabs: the login form alone before login; a clinician logs in through the form and
sees the EMERGENCY STOP; a viewer's ``Arm`` is disabled; during a session the live ``θ (rad)``
moves on screen, and the EMERGENCY STOP aborts the session (read back over REST) and says so.

And a therapist's whole guided session on ``fes-station serve``, its station on the wall
clock: a subject registered with its limits, both calibrations and the gain tuning accepted,
angle control steered with the target slider until θ follows, then the EMERGENCY STOP.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from playwright.sync_api import Browser, Locator, Page, expect

from bench.browser_tabs import enter
from server.db import make_engine, make_session_factory
from server.security import Role
from tests.server.http_api import HttpApi, create_users
from tests.server.serve_process import Served, serving
from tests.server.station_api import USERS, StationApi, identify, limits
from tests.waiting import wait_until
from tests.web.browser import (
    arm_and_start,
    button,
    choose,
    chromium,
    folder,
    labelled_input,
    logged_in,
    login_page,
    screenshot,
)
from tests.web.ui_harness import FakeClock, ui_on
from web.clinician_ui import ClinicianUi
from web.panels.subject import DEFAULT_CHANNELS
from web.panels.subject_record import LIMIT_LABELS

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
    page = login_page(browser, ui.port)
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


def test_before_login_the_page_shows_the_login_form_only(page: Page, session_id: int) -> None:
    expect(labelled_input(page, "Username")).to_be_visible()
    password = labelled_input(page, "Password")
    expect(password).to_be_visible()
    # The password is drawn as dots, the username is not.
    mask = "getComputedStyle(el).webkitTextSecurity"
    assert password.evaluate(f"el => {mask}") == "disc"
    assert labelled_input(page, "Username").evaluate(f"el => {mask}") == "none"
    for label in ("EMERGENCY STOP", "Arm", "Start", "Log out"):
        expect(page.get_by_role("button", name=label, exact=True)).to_have_count(0)
    expect(page.get_by_text("θ (rad)", exact=True)).to_have_count(0)
    expect(page.get_by_text(f"#{session_id}")).to_have_count(0)
    screenshot(page, "login")


def test_a_clinician_logs_in_through_the_form_and_sees_the_emergency_stop_and_can_arm(
    page: Page, session_id: int
) -> None:
    logged_in(page, Role.CLINICIAN)
    expect(page.get_by_role("button", name="EMERGENCY STOP", exact=True)).to_be_visible()
    expect(page.get_by_role("button", name="Arm", exact=True)).to_be_enabled()
    expect(labelled_input(page, "Username")).to_have_count(0)  # the form is gone


def test_a_viewer_sees_arm_disabled(page: Page, session_id: int) -> None:
    logged_in(page, Role.VIEWER)
    expect(page.get_by_role("button", name="EMERGENCY STOP", exact=True)).to_be_enabled()
    for label in ("Arm", "Start", "Stop"):
        expect(page.get_by_role("button", name=label, exact=True)).to_be_disabled()


def test_theta_moves_on_screen_during_a_session_and_the_emergency_stop_aborts_it(
    api: StationApi, page: Page, session_id: int
) -> None:
    logged_in(page, Role.CLINICIAN)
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


# -- a therapist's whole guided session, on the station `fes-station serve` runs ------------------

TARGET_RAD = 0.15
"""Where the target-angle slider is moved in angle control: 0.15 rad from the reference the
protocol holds (0 rad), inside the simulated subject's safe range (-2.24, 0.68) rad."""
SETTLED_RAD = 0.02
"""How close the shown θ must come to the target."""
SESSION_TIMEOUT_MS = 60_000
"""Bound on a step's session on the wall clock: a calibration runs 166 ticks (6 s), the tuning
one; the λ- and angle loops settle within seconds."""


@pytest.fixture
def served(tmp_path: Path) -> Iterator[Served]:
    """``fes-station serve`` (simulated station, wall clock) with one user per role."""
    with serving(tmp_path, "station-e2e") as served:
        engine = make_engine(served.database_url)
        try:
            create_users(make_session_factory(engine))
        finally:
            engine.dispose()
        yield served


@pytest.fixture
def rest(served: Served) -> Iterator[HttpApi]:
    """The served station's REST API, logged in per role."""
    with httpx.Client(base_url=served.base_url, timeout=30.0) as http:
        api = HttpApi(http)
        api.log_in(USERS)
        yield api


@pytest.fixture
def served_page(browser: Browser, served: Served) -> Iterator[Page]:
    page = login_page(browser, served.ui_port)
    yield page
    page.close()


def _register_with_limits(page: Page, code: str) -> None:
    """Register ``code`` in the subject panel and save its first set-up with the limits the
    simulated subject's calibration needs (with the form's first proposal, 10 mA, 200 µs and
    2000 nC, its calibration fails); a first set-up is a raise, confirmed in the modal."""
    subject = folder(page, "Subject")
    enter(labelled_input(subject, "New subject code"), code)
    button(subject, "Register subject").click()
    expect(page.get_by_role("alert").filter(has_text=f"{code} is registered.")).to_be_visible()
    expect(button(subject, "Save set-up")).to_be_visible()  # the limits form is built
    raises = []
    for channel, muscle in DEFAULT_CHANNELS.items():
        values = limits(channel, muscle)
        for key, label in LIMIT_LABELS.items():
            number = subject.get_by_label(f"Channel {channel} ({muscle}): {label}", exact=True)
            enter(number, f"{values[key]:g}")
            expect(number).to_have_value(f"{values[key]:g}")
            raises.append(f"Channel {channel}: {label}: none -> {values[key]:g}")
    button(subject, "Save set-up").click()
    confirmation = page.get_by_role("dialog")
    expect(confirmation).to_contain_text("Raise the limits?")
    for line in raises:  # what the station received, not only what was typed
        expect(confirmation).to_contain_text(line)
    button(confirmation, "Confirm and save").click()
    saved = page.get_by_role("alert").filter(has_text=f"Set-up v1 of {code} is now active.")
    expect(saved).to_be_visible()


def _run_step(page: Page, step: Locator, start: str) -> int:
    """Press ``start`` in the folder of a guided ``step``, then arm and start the session it
    created in the session control; returns the session's id."""
    button(step, start).click()
    created = step.get_by_text(re.compile(r"^Session \d+ is created\.$"))
    expect(created).to_be_visible()
    session_id = int(created.inner_text().split()[1])
    arm_and_start(page, session_id)
    return session_id


def _finished(step: Locator, session_id: int, *, then: str) -> None:
    expect(step).to_contain_text(
        f"Session {session_id} finished: the protocol completed. {then}",
        timeout=SESSION_TIMEOUT_MS,
    )


def test_a_clinician_runs_a_guided_session_to_angle_control_steers_it_and_stops_it(
    served_page: Page, rest: HttpApi
) -> None:
    """A therapist's session from login to the EMERGENCY STOP, on ``fes-station serve``.

    The station ticks on the wall clock, as a therapist sees it: each step's session takes the
    time it takes with a person, so the page is watched live, never stepped. That fits the time
    a browser test may take: on the simulated subject a calibration lasts 166 ticks (6 s) per
    muscle, the tuning designs the gains in one tick, and angle control is stopped once θ has
    followed the target, so the station ticks for about 20 s; the rest of the test's time is
    the browser's (each wait is bounded, none sleeps). The subject's model is stored over
    REST and the identification step is skipped, which keeps the active model (the step has
    its own tests through viser handles, tests/web/test_guided_identification.py).
    """
    page = served_page
    logged_in(page, Role.CLINICIAN)
    code = "E2E-1"
    _register_with_limits(page, code)
    identify(rest, code)
    guided = folder(page, "Guided session")
    button(guided, "Reload subjects").click()
    choose(page, guided, "Subject", code)
    expect(folder(page, "1. Set-up and limits")).to_contain_text(
        "Set-up v1 with limits for both muscles, and a model: ready."
    )
    for muscle, title in ((1, "2. Calibrate muscle 1"), (2, "3. Calibrate muscle 2")):
        step = folder(page, title)
        session_id = _run_step(page, step, f"Calibrate muscle {muscle}")
        _finished(step, session_id, then="Accept it or redo it.")
        button(step, f"Accept the calibration of muscle {muscle}").click()
        _finished(step, session_id, then="Accepted.")
    tuning = folder(page, "4. Gain tuning")
    session_id = _run_step(page, tuning, "Tune the λ-gains")
    _finished(tuning, session_id, then="Accept it or redo it.")
    expect(tuning).to_contain_text("Designed on the calibrated curves: muscle 1: λ-gain")
    button(tuning, "Accept the gain tuning").click()
    _finished(tuning, session_id, then="Accepted.")

    control = folder(page, "6. Angle control")
    choose(page, control, "Reference", "Steps")
    enter(labelled_input(control, "Levels (rad, comma-separated)"), "0")
    enter(control.get_by_label("Duration (s)", exact=True), "120")  # stopped long before
    session_id = _run_step(page, control, "Create angle-control session")
    live = folder(page, "Live control")
    expect(live).to_contain_text("Steering the running session.", timeout=SESSION_TIMEOUT_MS)
    theta = page.get_by_label("θ (rad)", exact=True)
    assert abs(float(theta.input_value()) - TARGET_RAD) > 0.1  # θ has the way to go
    enter(labelled_input(live, "Target angle (rad)"), str(TARGET_RAD))
    expect(live).to_contain_text(f"Setpoints: manual, θ_ref {TARGET_RAD:.3f} rad")

    def settled() -> bool:
        return abs(float(theta.input_value()) - TARGET_RAD) < SETTLED_RAD

    wait_until(settled, SESSION_TIMEOUT_MS / 1000, what="θ on screen to reach the target")
    live.evaluate("folder => folder.scrollIntoView()")  # the slider, and the live plots below
    screenshot(page, "guided-angle-control")
    button(page, "EMERGENCY STOP").click()
    ended = rest.wait_for_end(session_id)
    assert (ended["state"], ended["end_reason"]) == ("aborted", "emergency stop by clin")
    expect(control).to_contain_text(f"Session {session_id} aborted: emergency stop by clin.")
