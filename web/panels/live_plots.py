"""Live plots: the last 10 s of the session's angle, torques, recruitment and stimulation.

One uPlot chart per quantity group (:data:`PLOTS`), x = seconds before the newest tick, and
under each chart the newest value of every series, labelled with its unit and shown with three
decimals, in one small read-only table (one HTML element: a browser redraws it far more cheaply
than one number input per value, which cost each tab about half its scripting time at every
refresh). uPlot has no append: each refresh resends the window, so a chart is only resent when a
new tick arrived, and viser coalesces what a slow tab has not taken yet. A chart a few hundred
pixels wide cannot show the window's 278 ticks per series apart, so it gets every other one
(:data:`MAX_POINTS`): half the bytes to decode and the points to draw in every tab, at each
refresh.
"""

from __future__ import annotations

import html
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np
import viser
from viser import uplot
from viser._messages import GuiUplotProps

from control_core.signals import SAMPLE_PERIOD_S
from web.panel_context import LiveFrame, PanelContext
from web.panels.live_values import newest
from web.panels.no_data import no_data

WINDOW_S = 10.0
"""The span the charts show, up to the newest tick."""
MAX_POINTS = 150
"""Points per series a chart gets at most: the window's ticks are thinned to every ``k``-th
(the fewest ``k`` that fits), 72 ms apart for 10 s, about one point per two pixels of a chart
in the control panel; the newest tick is always one of them."""


@dataclass(frozen=True, slots=True)
class Series:
    """One recorded field as a chart shows it."""

    field: str
    label: str
    unit: str
    colour: str
    has_number: bool = True
    """Whether the newest value is also shown below the chart."""

    @property
    def title(self) -> str:
        """The label with its unit, e.g. ``θ (rad)``."""
        return f"{self.label} ({self.unit})"


@dataclass(frozen=True, slots=True)
class Plot:
    title: str
    series: tuple[Series, ...]


PLOTS: tuple[Plot, ...] = (
    Plot(
        "Angle",
        (
            # θ's number is the session-control panel's `θ (rad)`: one control of that name a tab.
            Series("theta", "θ", "rad", "#d62728", has_number=False),
            Series("theta_ref", "θ_ref", "rad", "#1f77b4"),
            Series("theta_nom", "θ_nom", "rad", "#7f7f7f"),
        ),
    ),
    Plot(
        "Torque per unit inertia",
        (
            Series("Td", "Td", "rad/s²", "#d62728"),
            Series("T_est", "T_est", "rad/s²", "#1f77b4"),
            Series("Tcc_d", "Tcc_d", "rad/s²", "#2ca02c"),
            Series("Tcc_est", "Tcc_est", "rad/s²", "#9467bd"),
        ),
    ),
    *(
        Plot(
            f"Recruitment, muscle {muscle}",
            (
                Series(f"r_lambda{muscle}", f"r_λ{muscle}", "1", "#1f77b4"),
                Series(f"lambda_hat{muscle}", f"λ̂{muscle}", "1", "#d62728"),
            ),
        )
        for muscle in (1, 2)
    ),
    Plot(
        "Stimulation current",
        (
            Series("stim_current_mA1", "current ch 1", "mA", "#1f77b4"),
            Series("stim_current_mA2", "current ch 2", "mA", "#ff7f0e"),
        ),
    ),
    Plot(
        "Pulse width",
        (
            Series("stim_pulse_width_us1", "pulse width ch 1", "µs", "#1f77b4"),
            Series("stim_pulse_width_us2", "pulse width ch 2", "µs", "#ff7f0e"),
        ),
    ),
)
"""What the panel plots (field names of the tick record, docs/live-stream.md for units)."""


def window_start(t: np.ndarray, span_s: float = WINDOW_S) -> int:
    """The index of the first tick within ``span_s`` of the newest (``t`` ascending)."""
    if len(t) == 0:
        return 0
    return int(np.searchsorted(t, t[-1] - span_s, side="left"))


def shown_ticks(t: np.ndarray, start: int, max_points: int = MAX_POINTS) -> np.ndarray:
    """The indices from ``start`` on of the ticks a chart draws: every tick if at most
    ``max_points``, else those whose tick number (``t`` / period) is a multiple of the fewest
    ``k`` that fits, and the newest. Chosen by tick number, not by position, so a tick drawn
    stays drawn as the window slides (the line does not shimmer from one refresh to the next)."""
    count = len(t) - start
    stride = -(-count // max_points)
    if stride <= 1:
        return np.arange(start, len(t))
    numbers = np.rint(t[start:] / SAMPLE_PERIOD_S).astype(np.int64)
    kept = np.flatnonzero(numbers % stride == 0) + start
    if len(kept) == 0 or kept[-1] != len(t) - 1:
        kept = np.append(kept, len(t) - 1)
    return kept


def uplot_data(
    window: Mapping[str, np.ndarray], fields: Sequence[str], span_s: float = WINDOW_S
) -> tuple[np.ndarray, ...]:
    """uPlot's data tuple for ``fields``: seconds relative to the newest tick (<= 0), then each
    field's values over the last ``span_s`` at the ticks :func:`shown_ticks` keeps, all of one
    length (before any tick, one point that draws nothing: :func:`~web.panels.no_data.no_data`);
    each a contiguous float64 array of its own, as viser sends it."""
    t = window.get("t")
    if t is None or len(t) == 0:
        return no_data(len(fields) + 1)
    kept = shown_ticks(t, window_start(t, span_s))
    x = np.ascontiguousarray(t[kept] - t[-1], dtype=np.float64)
    return (x, *(np.ascontiguousarray(window[name][kept], dtype=np.float64) for name in fields))


def newest_values_html(series: Sequence[Series], window: Mapping[str, np.ndarray]) -> str:
    """A table of each series' title and newest value with three decimals (``—`` before any
    tick or for a lost measurement), for below its chart."""
    rows = []
    for one in series:
        value = newest(window, one.field)
        shown = "—" if value is None else f"{value:.3f}"
        rows.append(
            f'<tr><td>{html.escape(one.title)}</td><td style="text-align: right">{shown}</td></tr>'
        )
    return f'<table style="width: 100%; font-size: 0.8em">{"".join(rows)}</table>'


def send_data(chart: viser.GuiUplotHandle, data: tuple[np.ndarray, ...]) -> None:
    """``chart.data = data``, without the cast viser 1.1.1's setter makes of every array of every
    assignment (it rebuilds numpy's typing generics each time: a third of a refresh's cost).
    ``data`` is what that cast would give (:func:`uplot_data`: contiguous float64 arrays of its
    own, which nothing changes afterwards), so the message may hold them as they are."""
    if chart._impl.removed:
        raise RuntimeError("Cannot assign to 'data' on a removed GuiUplotHandle.")
    cast(GuiUplotProps, chart._impl.props).data = data
    chart._queue_update("data", data)


class LivePlots:
    """The charts and live numbers of one tab."""

    def __init__(self, context: PanelContext) -> None:
        gui = context.gui
        self._client = context.client
        self._charts: list[tuple[viser.GuiUplotHandle, tuple[str, ...]]] = []
        self._values: list[tuple[viser.GuiHtmlHandle, tuple[Series, ...]]] = []
        self._last_t: float | None = None
        with gui.add_folder("Live plots"):
            for plot in PLOTS:
                fields = tuple(series.field for series in plot.series)
                chart = gui.add_uplot(
                    uplot_data({}, fields),
                    series=(
                        uplot.Series(label="t (s)"),
                        *(
                            uplot.Series(label=s.title, stroke=s.colour, width=2)
                            for s in plot.series
                        ),
                    ),
                    title=plot.title,
                    scales={"x": {"time": False}},
                    legend={"show": True},
                    aspect=2.0,
                )
                self._charts.append((chart, fields))
                numbered = tuple(s for s in plot.series if s.has_number)
                self._values.append((gui.add_html(newest_values_html(numbered, {})), numbered))

    def refresh(self, frame: LiveFrame) -> None:
        window = frame.window
        t = newest(window, "t")
        if t is None or t == self._last_t:
            return  # no new tick: nothing to resend
        self._last_t = t
        with self._client.atomic():  # one wake-up of viser's loop, one update in the tab
            for chart, fields in self._charts:
                send_data(chart, uplot_data(window, fields))
            for values, numbered in self._values:  # viser sends only a changed table
                values.content = newest_values_html(numbered, window)


def build(context: PanelContext) -> LivePlots:
    return LivePlots(context)
