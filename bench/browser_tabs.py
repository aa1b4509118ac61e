"""Real browser tabs for benchmarks: Debian's chromium (Playwright) pages of the clinician UI,
logged in through the login form, each recording when the value shown by one labelled number
changes.

A page keeps, from when :func:`record_changes` is called, two series of (page time, value) at
which the input's value differs from the reading before: one read at each animation frame
(``requestAnimationFrame``: what was painted, so what a person saw), one read every few ms
(what the page held, drawn or not: the difference is the browser's own frame rate). Times are
the page's (``performance.timeOrigin + performance.now()``); :func:`shown_values` maps them to
this host's monotonic clock (the offset read with the shortest round trip of a few) and the
values to numbers.
"""

from __future__ import annotations

import time

from playwright.sync_api import Browser, CDPSession, Locator, Page

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = [
    "--no-sandbox",
    "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader",
    "--disable-gpu-compositing",
]
"""No sandbox (containers, root), WebGL in software (no GPU), and the page composited in
software, as chromium does on its own when it has no GPU (headless, it would composite with
the software GL instead: about 65 ms of CPU per frame of a 1280 × 800 page, measured)."""
PAGE_TIMEOUT_MS = 120_000
"""Bound on each wait for the page (viser's client decodes itself, then the socket connects)."""
OFFSET_READINGS = 5
"""Round trips to the page when its clock is compared with this host's."""

SAMPLE_MS = 5
"""How often a page also reads the value between frames (what the page holds, drawn or not)."""

RECORD_CHANGES_JS = """
([label, sampleMs]) => {
  const find = () => {
    for (const candidate of document.querySelectorAll("label")) {
      if (candidate.textContent.trim() !== label) continue;
      const wired = candidate.htmlFor ? document.getElementById(candidate.htmlFor) : null;
      if (wired instanceof HTMLInputElement) return wired;  // a number input's label is wired
      const row = candidate.closest(".mantine-Flex-root");
      const input = row && row.querySelector("input");
      if (input) return input;
    }
    return null;
  };
  let input = null;
  const recorder = shown => {
    let last = null;
    return () => {
      if (input === null || !input.isConnected) input = find();
      if (input !== null && input.value !== last) {
        last = input.value;
        shown.push([performance.timeOrigin + performance.now(), last]);
      }
    };
  };
  window.__shownValues = {painted: [], "in the page": []};
  const painted = recorder(window.__shownValues.painted);
  const frame = () => {
    painted();
    requestAnimationFrame(frame);
  };
  requestAnimationFrame(frame);
  setInterval(recorder(window.__shownValues["in the page"]), sampleMs);
}
"""
"""Installs the recorders of the input labelled ``label`` in a page: at every animation frame
(``painted``: the value on screen) and every :data:`SAMPLE_MS` (``in the page``)."""


COUNT_3D_FRAMES_JS = """
(() => {
  window.__frames3d = [];
  const clear = WebGL2RenderingContext.prototype.clear;
  WebGL2RenderingContext.prototype.clear = function (mask) {
    if (mask & this.COLOR_BUFFER_BIT) {
      window.__frames3d.push(performance.timeOrigin + performance.now());
    }
    return clear.call(this, mask);
  };
})();
"""
"""Installed before the page's own scripts: records the page time of every clear of a WebGL2
colour buffer, which three.js does once per frame it draws of the 3D view (and once per shadow
map it renders), so their count tells how often the page redrew it. It only counts."""


def labelled_input(scope: Page | Locator, label: str) -> Locator:
    """The input of the row labelled exactly ``label`` (in ``scope``: the page or a folder).

    viser 1.1.1 points each ``<label for=…>`` at the handle's id, not at the input's (Mantine
    gives the input an id of its own), so Playwright's ``get_by_label`` finds nothing; the row
    holds the label and its input together. A slider's row holds the slider's hidden value and
    the number input beside it: the number input is the one a person types in.
    """
    page = scope if isinstance(scope, Page) else scope.page  # ``has`` is relative to each row
    row = scope.locator(".mantine-Flex-root").filter(
        has=page.locator("label").get_by_text(label, exact=True)
    )
    return row.locator("input:not([type='hidden'])")


GUI_THROTTLE_MS = 50
"""viser 1.1.1's client sends every GUI input's updates through one sender that keeps, within
each 50 ms, only the latest update of any input."""


def enter(field: Locator, text: str) -> None:
    """Type ``text`` into ``field`` and wait until viser's client has sent it. A value typed into
    another input within :data:`GUI_THROTTLE_MS` would replace this one's update (the values
    on screen and in the station would differ). A timer of the page's own, set after the fill
    and longer than the sender's, fires after it: timers run in the order they expire."""
    field.fill(text)
    field.page.evaluate(
        "ms => new Promise(resolve => setTimeout(resolve, ms))", 2 * GUI_THROTTLE_MS
    )


def logged_in_page(browser: Browser, port: int, username: str, password: str) -> Page:
    """A new tab (a context of its own) of the UI on ``port``, logged in through the form, once
    it has drawn its 3D view (until chromium has compiled the view's shaders, in software here,
    the page draws nothing: tens of seconds on a busy small machine)."""
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    context.add_init_script(COUNT_3D_FRAMES_JS)
    page = context.new_page()
    page.set_default_timeout(PAGE_TIMEOUT_MS)
    page.goto(f"http://127.0.0.1:{port}/")
    enter(labelled_input(page, "Username"), username)
    enter(labelled_input(page, "Password"), password)
    page.get_by_role("button", name="Log in", exact=True).click()
    page.get_by_role("button", name="EMERGENCY STOP", exact=True).wait_for()
    page.wait_for_function("window.__frames3d.length > 0", timeout=PAGE_TIMEOUT_MS)
    return page


def record_changes(page: Page, label: str) -> None:
    """From now on, ``page`` records every change of the value shown labelled ``label``."""
    page.evaluate(RECORD_CHANGES_JS, [label, SAMPLE_MS])


def _page_clock_offset_s(page: Page) -> float:
    """The page's clock (s) minus this host's monotonic clock, from the quickest round trip."""
    readings = []
    for _ in range(OFFSET_READINGS):
        before = time.monotonic()
        page_s = page.evaluate("performance.timeOrigin + performance.now()") / 1e3
        after = time.monotonic()
        readings.append((after - before, page_s - (before + after) / 2))
    return min(readings)[1]


MAIN_THREAD_METRICS = ("TaskDuration", "ScriptDuration", "LayoutDuration", "RecalcStyleDuration")
"""Chromium's running totals (s) of the page's main thread: all its tasks, and of them
JavaScript, layout and style."""


def main_thread_metrics(page: Page) -> CDPSession:
    """A devtools session of ``page`` reporting its :data:`MAIN_THREAD_METRICS`."""
    session = page.context.new_cdp_session(page)
    session.send("Performance.enable")
    return session


def main_thread_seconds(session: CDPSession) -> dict[str, float]:
    """The page's :data:`MAIN_THREAD_METRICS` so far (s), and its clock (``Timestamp``, s)."""
    metrics = session.send("Performance.getMetrics")["metrics"]
    wanted = (*MAIN_THREAD_METRICS, "Timestamp")
    return {
        metric["name"]: float(metric["value"]) for metric in metrics if metric["name"] in wanted
    }


def frames_3d(page: Page) -> list[float]:
    """When (monotonic s) the page drew a frame of its 3D view (:data:`COUNT_3D_FRAMES_JS`)."""
    offset = _page_clock_offset_s(page)
    times: list[float] = page.evaluate("window.__frames3d")
    return [float(page_ms) / 1e3 - offset for page_ms in times]


def shown_values(page: Page) -> dict[str, list[tuple[float, float]]]:
    """Per series (``painted``, ``in the page``), (monotonic s, value) of every change
    :func:`record_changes` saw that is a number."""
    offset = _page_clock_offset_s(page)
    recorded: dict[str, list[list[object]]] = page.evaluate("window.__shownValues")
    series = {}
    for name, shown in recorded.items():
        changes = []
        for page_ms, text in shown:
            try:
                value = float(str(text))
            except ValueError:  # an empty or partial input between two values
                continue
            changes.append((float(str(page_ms)) / 1e3 - offset, value))
        series[name] = changes
    return series
