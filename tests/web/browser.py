"""A real browser on the clinician UI: Debian's chromium driven by Playwright.

Playwright cannot download its own browsers here, so it launches the system's ``chromium``
(software rendering for viser's WebGL canvas). A machine without it skips the browser tests with
the reason; CI (``FES_REQUIRE_OPTIONAL=1``) turns that skip into a failure.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from playwright.sync_api import Browser, Page, expect, sync_playwright

from bench.browser_tabs import CHROMIUM_FLAGS, labelled_input

FIGURES = Path(__file__).resolve().parents[2] / "docs" / "figures"
SCREENSHOTS_VARIABLE = "FES_UI_SCREENSHOTS"
"""Set to 1 to write the docs' screenshots (``make ui-screenshots``); unset, nothing is written."""

EXPECT_TIMEOUT_MS = 15_000
"""Bound on waiting for the page (viser's client decodes itself, then the socket connects)."""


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


def log_in(page: Page, username: str, password: str) -> None:
    """Fill the login form and press ``Log in``, as a person does."""
    labelled_input(page, "Username").fill(username)
    labelled_input(page, "Password").fill(password)
    page.get_by_role("button", name="Log in", exact=True).click()


def screenshot(page: Page, name: str) -> None:
    """``docs/figures/ui-<name>.png`` of the page, when :data:`SCREENSHOTS_VARIABLE` asks."""
    if os.environ.get(SCREENSHOTS_VARIABLE) == "1":
        # viser's own warning that WebGL runs in software (as it does here) is not the UI's.
        software_webgl = page.get_by_role("alert").filter(has_text="Software WebGL rendering")
        for close in software_webgl.get_by_role("button").all():
            close.click()
        expect(software_webgl).to_have_count(0)
        page.screenshot(path=FIGURES / f"ui-{name}.png")
