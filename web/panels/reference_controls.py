"""The angle-control step's reference: a stored profile or a drawn shape, with its preview.

A drawn reference is steps, a ramp or a sine, each with its parameters in the therapist's
words; a stored profile is one of ``/reference-profiles`` by name (its newest version when the
session is created). Every change redraws the preview, which samples exactly the phase a
session would be created with (a stored profile resolved as the session service resolves it);
a bad value is a notification naming the field and leaves the last good preview.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import viser
from sqlalchemy.orm import Session

from control_core.errors import ParameterError
from server.db import repository
from server.services.session_snapshot import resolved_protocol
from web.panel_context import PanelContext
from web.panels.no_data import no_data
from web.panels.reference_preview import angle_phase, preview, ramp, sine, steps

DRAWN = ("Steps", "Ramp", "Sine")
STORED = "Stored: "
"""How a stored profile is named in the Reference dropdown."""


class ReferenceControls:
    """The reference inputs of one tab's angle-control step."""

    def __init__(self, context: PanelContext) -> None:
        self.context = context
        gui = context.gui
        names = context.act(
            "Reference profiles",
            lambda db: sorted({p.name for p in repository.list_reference_profiles(db)}),
        )
        self.kind = gui.add_dropdown("Reference", (*DRAWN, *(STORED + n for n in names or [])))
        self.levels = gui.add_text("Levels (rad, comma-separated)", "0, 0.1, 0, -0.1")
        self.step_s = gui.add_number("Time per level (s)", 4.0, min=0.036, step=0.5)
        self.start_rad = gui.add_number("Start angle (rad)", 0.0, step=0.01)
        self.end_rad = gui.add_number("End angle (rad)", 0.1, step=0.01)
        self.ramp_s = gui.add_number("Ramp time (s)", 5.0, min=0.036, step=0.5)
        self.amplitude = gui.add_number("Amplitude (rad)", 0.1, min=0.0, step=0.01)
        self.frequency = gui.add_number("Frequency (Hz)", 0.2, min=0.01, step=0.05)
        self.centre = gui.add_number("Centre angle (rad)", 0.0, step=0.01)
        self.duration = gui.add_number("Duration (s)", 30.0, min=0.036, step=1.0)
        self.cocontraction = gui.add_number("Co-contraction (rad/s²)", 0.05, min=0.0, step=0.01)
        self.plot = gui.add_uplot(
            no_data(2),
            ({"label": "Time (s)"}, {"label": "Target angle θ_ref (rad)", "stroke": "green"}),
            scales={"x": {"time": False}},
            title="Preview",
            aspect=2.0,
        )
        self.shown: dict[str, Any] | None = None
        """The phase the preview shows (None: none valid yet)."""
        self._by_kind: dict[str, tuple[viser.GuiInputHandle[Any], ...]] = {
            "Steps": (self.levels, self.step_s),
            "Ramp": (self.start_rad, self.end_rad, self.ramp_s),
            "Sine": (self.amplitude, self.frequency, self.centre),
        }
        inputs: list[viser.GuiInputHandle[Any]] = [self.kind, self.duration, self.cocontraction]
        for handle in inputs + self._drawn_inputs():
            handle.on_update(lambda _: self.redraw())
        self.redraw()

    def _drawn_inputs(self) -> list[viser.GuiInputHandle[Any]]:
        return [handle for handles in self._by_kind.values() for handle in handles]

    def _reference(self) -> dict[str, Any]:
        kind = self.kind.value
        if kind.startswith(STORED):
            return {"profile": kind.removeprefix(STORED)}
        if kind == "Steps":
            try:
                levels = [float(x) for x in self.levels.value.split(",") if x.strip()]
            except ValueError:
                raise ParameterError(
                    "levels", "numbers in rad separated by commas, e.g. 0, 0.1, 0"
                ) from None
            return steps(levels, float(self.step_s.value))
        if kind == "Ramp":
            return ramp(
                float(self.start_rad.value), float(self.end_rad.value), float(self.ramp_s.value)
            )
        return sine(
            float(self.amplitude.value), float(self.frequency.value), float(self.centre.value)
        )

    def _resolved(self, db: Session) -> tuple[dict[str, Any], tuple[np.ndarray, np.ndarray]]:
        phase = angle_phase(
            self._reference(), float(self.duration.value), float(self.cocontraction.value)
        )
        resolved, _ = resolved_protocol(db, {"phases": [phase]})
        return phase, preview(resolved["phases"][0])

    def redraw(self) -> None:
        """Show only the chosen shape's inputs and preview the phase they make."""
        for kind, handles in self._by_kind.items():
            for handle in handles:
                handle.visible = kind == self.kind.value
        shown = self.context.act("Reference", self._resolved)
        if shown is None:
            self.shown = None
            return
        self.shown, self.plot.data = shown[0], shown[1]

    def phase(self) -> dict[str, Any] | None:
        """The angle-control phase to create a session with (None: the inputs are not valid)."""
        return self.shown
