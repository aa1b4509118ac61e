"""A real browser on the clinician UI: Debian's chromium driven by Playwright.

Playwright cannot download its own browsers here, so it launches the system's ``chromium``
(software rendering for viser's WebGL canvas). A machine without it skips the browser tests with
the reason; CI (``FES_REQUIRE_OPTIONAL=1``) turns that skip into a failure.
"""

from __future__ import annotations

import os
import re
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from playwright.sync_api import Browser, Locator, Page, expect, sync_playwright

from bench.browser_tabs import CHROMIUM_FLAGS, enter, labelled_input
from server.security import Role
from tests.server.api_settings import PASSWORD
from tests.server.station_api import USERS

FIGURES = Path(__file__).resolve().parents[2] / "docs" / "figures"
SCREENSHOTS_VARIABLE = "FES_UI_SCREENSHOTS"
"""Set to 1 to write the docs' screenshots (``make ui-screenshots``); unset, nothing is written."""

EXPECT_TIMEOUT_MS = 30_000
"""Bound on waiting for the page (viser's client decodes itself, then the socket connects): over
15 s on the 2-CPU machine shared with other jobs (load 13)."""
FIRST_FRAME_TIMEOUT_MS = 120_000
"""Bound on a logged-in tab's first drawn frame. The arm's 3D view compiles its shaders in
software (swiftshader, in chromium's GPU process), and the page draws no frame and takes no
click meanwhile: 20-40 s on the 2-CPU development machine while other jobs loaded it (load
9-11)."""
DRAWN = """() => {
    if (window.fesDrawn === undefined) {
        window.fesDrawn = false;
        requestAnimationFrame(() => { window.fesDrawn = true; });
    }
    return window.fesDrawn;
}"""
"""True once the page has drawn a frame since it was first asked."""


@contextmanager
def chromium() -> Iterator[Browser]:
    """Headless chromium, closed on exit; the test is skipped if it is not installed."""
    executable = shutil.which("chromium")
    if executable is None:
        pytest.skip("browser tests need Debian's chromium on the PATH (apt-get install chromium)")
    expect.set_options(timeout=EXPECT_TIMEOUT_MS)
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=executable, args=CHROMIUM_FLAGS)
        try:
            yield browser
        finally:
            browser.close()


def open_page(browser: Browser, port: int) -> Page:
    """A new tab of the UI on ``port``, its waits bounded by :data:`EXPECT_TIMEOUT_MS`."""
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    page.set_default_timeout(EXPECT_TIMEOUT_MS)
    page.goto(f"http://127.0.0.1:{port}/")
    return page


def folder(page: Page, title: str) -> Locator:
    """The GUI folder titled exactly ``title``: a bordered box whose first child is its title
    bar (the text of a label or a button named the same is not a title)."""
    return page.locator(
        "xpath=//div[@data-with-border='true']"
        f"[./div[1][contains(@class, 'mantine-Paper-root') and normalize-space(.)='{title}']]"
    )


def choose(page: Page, scope: Locator, label: str, option: str) -> None:
    """Choose ``option`` in the dropdown labelled ``label`` in ``scope``, as a person does:
    open its list and click the option (the list opens in a layer of the page's own)."""
    dropdown = labelled_input(scope, label)
    dropdown.click()
    page.get_by_role("option", name=option, exact=True).click()
    expect(dropdown).to_have_value(option)


def log_in(page: Page, username: str, password: str) -> None:
    """Fill the login form and press ``Log in``, as a person does."""
    enter(labelled_input(page, "Username"), username)
    enter(labelled_input(page, "Password"), password)
    page.get_by_role("button", name="Log in", exact=True).click()


def login_page(browser: Browser, port: int) -> Page:
    """A new tab of the UI on ``port``, showing its login form."""
    page = open_page(browser, port)
    expect(page.get_by_role("button", name="Log in", exact=True)).to_be_visible()
    return page


def logged_in(page: Page, role: Role) -> None:
    """Log in through the form as the test user of ``role``; returns once the tab says so."""
    log_in(page, USERS[role], PASSWORD)
    expect(page.get_by_text(f"Logged in as {USERS[role]} ({role.value})")).to_be_visible()
    expect(folder(page, "Events")).to_be_visible()  # the last panel: every panel is built
    page.wait_for_function(DRAWN, timeout=FIRST_FRAME_TIMEOUT_MS)


def button(scope: Page | Locator, name: str) -> Locator:
    """The button named exactly ``name`` in ``scope``."""
    return scope.get_by_role("button", name=name, exact=True)


def arm_and_start(page: Page, session_id: int) -> None:
    """Arm the station's session ``session_id`` (``Arm``, then ``Arm now`` in the modal) and
    start it, in the session-control panel; returns once the panel shows it running, or over
    (a short session may end before a slow page draws it running).

    Each button waits for the panel to show the state the previous one reached: viser runs the
    callbacks of one tab's clicks on worker threads, so a ``Start`` clicked at once could be
    handled before the arming is done.
    """
    control = folder(page, "Session control")
    shown = f"Session {session_id} of subject "
    expect(control).to_contain_text(re.compile(f"{shown}.*: created"))
    button(control, "Arm").click()
    button(page, "Arm now").click()
    expect(control).to_contain_text(re.compile(f"{shown}.*: armed"))
    button(control, "Start").click()
    expect(control).to_contain_text(re.compile(f"{shown}.*: running|none open on this station"))


def screenshot(page: Page, name: str) -> None:
    """``docs/figures/ui-<name>.png`` of the page, when :data:`SCREENSHOTS_VARIABLE` asks."""
    if os.environ.get(SCREENSHOTS_VARIABLE) == "1":
        # viser's own warning that WebGL runs in software (as it does here) is not the UI's.
        software_webgl = page.get_by_role("alert").filter(has_text="Software WebGL rendering")
        for close in software_webgl.get_by_role("button").all():
            close.click()
        expect(software_webgl).to_have_count(0)
        page.screenshot(path=FIGURES / f"ui-{name}.png")
