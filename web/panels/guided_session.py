"""The guided session panel: the steps a therapist follows, one session per step.

Set-up and limits -> λ-range calibration of muscle 1, then of muscle 2 -> λ-gain tuning of
both -> identification of the subject's model -> angle control -> summary and export. Each
step that stimulates is one session created through the
:class:`~server.services.sessions.SessionService` with a one-phase protocol (docs/protocols.md),
armed and started in the session control (whose confirmation names the
subject and the limits). A session stores what its calibration or tuning found as the
muscle's new active calibration version when the phase ends, so a step's result is saved
before the therapist looks at it: *accept* moves on, *redo* runs the step again as a new
session (whose result becomes the newer version; the older stays in the history). The
identification is the exception: its fit is shown first and saved, as the active model, only
when accepted (:mod:`web.panels.identification_step`). Why one session per step rather than one
session of all phases: docs/clinician-ui.md.

Each step lists what it needs (from the database: the set-up, the model, the calibrations,
and that the previous step's result was accepted in this tab) and its buttons stay disabled
until then. The publisher's frames show the live progress of the step's session; when it
ends the step reads the session's recording for its plot.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import viser
from sqlalchemy.orm import Session
from viser._gui_handles import GuiProgressBarHandle  # not exported by viser 1.1.1

from control_core.signals import SAMPLE_PERIOD_S
from server.db import repository
from server.db.errors import NotFoundError
from server.db.models import SessionState, StimulationSetup, Subject
from server.db.recording import Recording, read_recording
from server.export import ExportFormat
from server.export.archive import export_directory, export_download
from server.protocol_schemas import DEFAULT_PROCEDURE_TIMEOUT_S
from server.security import Permission, has_permission, require_permission
from server.services import session_queries
from server.services.session_queries import SessionView
from server.services.session_snapshot import MUSCLES
from web.panel_context import LiveFrame, PanelContext
from web.panels.assign import assign
from web.panels.identification_step import (
    FitView,
    ShownFit,
    accept_fit,
    fit_of,
    identification_protocol,
    plan_words,
    planned_s,
)
from web.panels.reference_controls import ReferenceControls
from web.panels.session_results import loop_response, recruitment, summary
from web.panels.subject_choice import SubjectChoice

CALIBRATE = {muscle: f"calibrate{muscle}" for muscle in MUSCLES}
TUNE = "tune"
IDENTIFY = "identify"
CONTROL = "control"
_SCALES: dict[str, viser.uplot.Scale] = {"x": {"time": False}}
_CURVE_SERIES: tuple[viser.uplot.Series, ...] = (
    {"label": "Intensity v"},
    {
        "label": "Measured λ (normalised)",
        "stroke": "steelblue",
        "width": 0,
        "points": {"show": True},
    },
    {"label": "Fitted curve", "stroke": "red"},
)
_LOOP_SERIES: tuple[viser.uplot.Series, ...] = (
    {"label": "Time (s)"},
    {"label": "r_λ1", "stroke": "orange", "dash": (4.0, 4.0)},
    {"label": "λ̂1", "stroke": "orange"},
    {"label": "r_λ2", "stroke": "purple", "dash": (4.0, 4.0)},
    {"label": "λ̂2", "stroke": "purple"},
)


@dataclass
class Step:
    """One step's handles and the session it ran in this tab."""

    key: str
    title: str
    status: viser.GuiMarkdownHandle
    start: viser.GuiButtonHandle
    accept: viser.GuiButtonHandle | None = None
    redo: viser.GuiButtonHandle | None = None
    progress: GuiProgressBarHandle | None = None
    plot: viser.GuiUplotHandle | None = None
    planned_s: float = DEFAULT_PROCEDURE_TIMEOUT_S
    """How long the step's session runs at most: its progress bar's 100 %."""
    session_id: int | None = None
    accepted: bool = False
    needs: list[str] = field(default_factory=list)


@dataclass(frozen=True, slots=True)
class SubjectFacts:
    """What the steps' preconditions read of a subject."""

    setup_version: int | None
    has_model: bool
    muscles: dict[int, str]
    calibrations: dict[int, dict[str, Any]]
    """Active calibration values per muscle index (absent: none)."""


def _muscles(subject_setup: StimulationSetup | None, channels: tuple[int, int]) -> dict[int, str]:
    """Each muscle's name in the set-up (muscle i is on the station's i-th channel), for the
    muscles whose channel the set-up has."""
    if subject_setup is None:
        return {}
    by_channel = {row.channel: row.muscle for row in subject_setup.channel_limits}
    return {i: by_channel[ch] for i, ch in zip(MUSCLES, channels, strict=True) if ch in by_channel}


class GuidedSessionPanel:
    """The handles of one tab's guided session and what its steps do."""

    def __init__(self, context: PanelContext) -> None:
        self.context = context
        self.may_run = has_permission(context.user.role, Permission.RUN_PROTOCOL)
        self.may_identify = has_permission(context.user.role, Permission.IDENTIFY_MODEL)
        gui = context.gui
        station = context.services.station
        self.channels: tuple[int, int] = (1, 2) if station is None else station.devices.channels
        self.facts: SubjectFacts | None = None
        self._live: int | None = None  # the session seen running in the last frame
        self._fits: dict[int, ShownFit | None] = {}  # per identification session (None: refused)
        # One fit per session and one save per fit, whichever of viser's threads asks first.
        self._identifying = threading.Lock()
        with gui.add_folder("Guided session"):
            self.subject = SubjectChoice(context, self.update)
            self.reload = gui.add_button("Reload subjects")
            self.overview = gui.add_markdown("")
            with gui.add_folder("1. Set-up and limits"):
                self.setup_status = gui.add_markdown("")
            self.steps: dict[str, Step] = {}
            for number, muscle in enumerate(MUSCLES, start=2):
                with gui.add_folder(f"{number}. Calibrate muscle {muscle}"):
                    step = self._procedure_step(
                        CALIBRATE[muscle], f"calibration of muscle {muscle}",
                        f"Calibrate muscle {muscle}",
                    )  # fmt: skip
                    step.plot = gui.add_uplot(
                        (np.zeros(0),) * 3, _CURVE_SERIES, scales=_SCALES, aspect=1.5,
                        title=f"Recruitment of muscle {muscle}",
                    )  # fmt: skip
            with gui.add_folder("4. Gain tuning"):
                self._procedure_step(TUNE, "gain tuning", "Tune the λ-gains")
            with gui.add_folder("5. Identification"):
                gui.add_markdown(plan_words(identification_protocol()))
                step = self._procedure_step(IDENTIFY, "identification", "Identify the model")
                step.planned_s = planned_s(identification_protocol())
                self.fit_view = FitView(context)
            with gui.add_folder("6. Angle control"):
                self.reference = ReferenceControls(context)
                status = gui.add_markdown("")
                start = gui.add_button("Create angle-control session", disabled=True)
                self.steps[CONTROL] = Step(CONTROL, "angle control", status, start)
            with gui.add_folder("7. Summary"):
                self.summary = gui.add_markdown("")
                self.loop_plot = gui.add_uplot(
                    (np.zeros(0),) * 5, _LOOP_SERIES, scales=_SCALES, aspect=1.5,
                    title="λ-loops with the tuned gains",
                )  # fmt: skip
                self.download = gui.add_button("Download recording (CSV)", disabled=True)
        self.reload.on_click(lambda _: self.subject.reload())
        self.download.on_click(lambda _: self.export())
        for step in self.steps.values():
            self._wire(step)
        self.subject.reload()

    def _wire(self, step: Step) -> None:
        step.start.on_click(lambda _: self.run(step))
        if step.accept is not None and step.redo is not None:
            step.accept.on_click(lambda _: self.accept(step))
            step.redo.on_click(lambda _: self.run(step))

    def _procedure_step(self, key: str, title: str, start: str) -> Step:
        gui = self.context.gui
        status = gui.add_markdown("")
        progress = gui.add_progress_bar(0.0, visible=False)
        step = Step(
            key, title, status, gui.add_button(start, disabled=True),
            accept=gui.add_button(f"Accept the {title}", disabled=True),
            redo=gui.add_button(f"Redo the {title}", disabled=True),
            progress=progress,
        )  # fmt: skip
        self.steps[key] = step
        return step

    # -- the subject and its facts -------------------------------------------------------

    def _facts(self, db: Session, code: str) -> SubjectFacts:
        subject = repository.get_subject(db, code)
        setup = repository.get_active_setup(db, subject)
        muscles = _muscles(setup, self.channels)
        calibrations = {}
        for index, muscle in muscles.items():
            row = repository.get_active_calibration(db, subject, muscle)
            if row is not None:
                calibrations[index] = row.values
        has_model = repository.get_active_identification(db, subject) is not None
        return SubjectFacts(
            None if setup is None else setup.version, has_model, muscles, calibrations
        )

    def update(self) -> None:
        """Read the subject's facts and the steps' sessions again; show what each step needs."""
        code = self.subject.code
        facts = (
            None
            if code is None
            else self.context.act("Guided session", lambda db: self._facts(db, code))
        )
        self.facts = facts
        self._show_needs(facts)
        for step in self.steps.values():
            if step.session_id is not None:
                self._show_result(step)

    def _show_needs(self, facts: SubjectFacts | None) -> None:
        base = self._setup_needs(facts)
        self.setup_status.content = (
            "Needs: " + "; ".join(base)
            if base
            else f"Set-up v{facts.setup_version} with limits for both muscles, and a model: ready."
            if facts is not None
            else ""
        )
        calibrated = {} if facts is None else facts.calibrations
        needs = {
            CALIBRATE[1]: base,
            CALIBRATE[2]: base + self._pending(CALIBRATE[1]) + _needs_range(calibrated, [1]),
            TUNE: base + self._pending(CALIBRATE[2]) + _needs_range(calibrated, MUSCLES),
            IDENTIFY: base + self._pending(TUNE) + _needs_gain(calibrated),
            CONTROL: base + self._pending(TUNE) + self._pending(IDENTIFY) + _needs_gain(calibrated),
        }
        chosen = self.subject.code is not None
        for key, step in self.steps.items():
            step.needs = needs[key] + ([] if self.may_run else ["needs a role that runs protocols"])
            step.start.disabled = bool(step.needs) or not chosen
            if step.redo is not None:
                step.redo.disabled = step.start.disabled or step.session_id is None
            if step.needs:
                step.status.content = "Needs: " + "; ".join(step.needs)
            elif step.session_id is None:
                step.status.content = "Ready."
        lines = [f"- {s.title}: {_state(s)}" for s in self.steps.values()]
        self.overview.content = "\n".join(lines) if chosen else "Choose a subject."

    def _setup_needs(self, facts: SubjectFacts | None) -> list[str]:
        if facts is None:
            return ["needs a subject"]
        needs = []
        if facts.setup_version is None or len(facts.muscles) < len(MUSCLES):
            needs.append("needs a set-up with limits for both muscles (Subject panel)")
        if not facts.has_model:
            needs.append("needs an identification (model) of the subject")
        return needs

    def _pending(self, key: str) -> list[str]:
        step = self.steps[key]
        if step.session_id is not None and not step.accepted:
            return [f"needs the {step.title} accepted (or redone, then accepted)"]
        return []

    # -- running a step ------------------------------------------------------------------

    def protocol(self, step: Step) -> dict[str, Any] | None:
        """The one-phase protocol of ``step`` (None: the drawn reference is not valid)."""
        for muscle, key in CALIBRATE.items():
            if step.key == key:
                calibration = {"kind": "lambda_range_calibration", "muscle": muscle}
                return {"phases": [{**calibration, "timeout_s": DEFAULT_PROCEDURE_TIMEOUT_S}]}
        if step.key == TUNE:
            tuning = {"kind": "lambda_gain_tuning", "timeout_s": DEFAULT_PROCEDURE_TIMEOUT_S}
            return {"phases": [tuning]}
        if step.key == IDENTIFY:
            return identification_protocol()
        control = self.reference.phase()
        return None if control is None else {"phases": [control]}

    def run(self, step: Step) -> None:
        """Create the session of ``step`` (a redo: another one) for the session control."""
        code, protocol = self.subject.code, self.protocol(step)
        if code is None or protocol is None:
            return
        user = self.context.user

        def create(_db: Session) -> int:
            require_permission(user.role, Permission.RUN_PROTOCOL)
            view = self.context.services.sessions.create(
                subject_code=code, protocol=protocol, user=user.actor
            )
            return view.id

        session_id = self.context.act(f"Start the {step.title}", create)
        if session_id is None:
            return
        step.session_id, step.accepted = session_id, False
        self.context.notify(
            f"Session {session_id} created",
            f"The {step.title} of {code}: arm and start session {session_id} in Session control.",
        )
        self.update()

    def accept(self, step: Step) -> None:
        if step.key == IDENTIFY and not self._accept_identification(step):
            return
        step.accepted = True
        self.update()

    def _accept_identification(self, step: Step) -> bool:
        """Save the shown fit, the active model if the user may activate one (False: nothing
        shown, already accepted, or refused)."""
        user = self.context.user

        def save(db: Session, shown: ShownFit) -> tuple[int, str, bool]:
            row, active = accept_fit(db, shown, user)
            return row.version, db.get_one(Subject, row.subject_id).code, active

        with self._identifying:
            shown = None if step.session_id is None else self._fits.get(step.session_id)
            if shown is None or step.accepted:
                return False
            saved = self.context.act("Accept the identification", lambda db: save(db, shown))
            if saved is None:
                return False
            step.accepted = True
        version, code, active = saved
        if active:
            self.context.notify(
                f"Identification v{version} active",
                f"The model of {code} identified in session {step.session_id} is version "
                f"{version}, now active: sessions created from now on use it.",
            )
        else:
            self.context.notify(
                f"Identification v{version} saved",
                f"The model of {code} identified in session {step.session_id} is saved as "
                f"version {version}, inactive until a clinician activates it "
                f"(POST /subjects/{code}/identifications/{version}/activate).",
            )
        return True

    # -- results -------------------------------------------------------------------------

    def _show_result(self, step: Step) -> None:
        session_id = step.session_id
        assert session_id is not None
        facts = self.facts
        result = self.context.act(f"The {step.title}", lambda db: _ended(db, session_id))
        if result is None:
            return
        view, recording = result
        if view.ended_at is None:
            step.status.content = f"Session {session_id} is {view.state.value}."
            if step.accept is not None:  # nothing to accept until it has ended
                step.accept.disabled = True
            if step.key == IDENTIFY:
                self.fit_view.show(None)
            return
        ended = f"Session {session_id} {view.state.value}: {view.end_reason}."
        if step.accept is not None:
            step.accept.disabled = step.accepted or view.state is not SessionState.FINISHED
        if step.key == CONTROL:
            step.status.content = ended
            self._show_summary(session_id, view, recording)
            return
        if step.key == IDENTIFY:
            self._show_identification(step, view, ended)
            return
        step.status.content = ended + (" Accepted." if step.accepted else " Accept it or redo it.")
        if facts is None:
            return
        if step.key == TUNE:
            gains = [f"muscle {m}: λ-gain {_gain(facts.calibrations.get(m)):.3f}" for m in MUSCLES]
            step.status.content += (
                " Designed on the calibrated curves: " + ", ".join(gains) + ". How each loop "
                "answers with its gain shows in the summary, once angle control ran."
            )
            return
        if recording is None or step.plot is None:
            return
        muscle = next(m for m, key in CALIBRATE.items() if key == step.key)
        values = facts.calibrations.get(muscle)
        if values is not None:
            v, measured, fitted = recruitment(recording, muscle, values)
            step.plot.data = (v, measured, fitted)

    def _show_identification(self, step: Step, view: SessionView, ended: str) -> None:
        """The fit of the identification session, made once it has finished."""
        shown = None
        if view.state is SessionState.FINISHED:
            if view.id not in self._fits:
                step.status.content = ended + " Identifying the model from its recording…"
            shown = self._fit(view.id)
        self.fit_view.show(shown)
        if step.accept is not None:
            step.accept.disabled = (
                step.accepted or not self.may_identify or shown is None or not shown.acceptable
            )
        if step.accepted:
            then = " Accepted: it is the active model."
        elif view.state is not SessionState.FINISHED:
            then = " Redo it."
        elif shown is None:
            then = " It gives no model (see the notification): redo it."
        elif not shown.acceptable:
            then = " Its verdict says to redo it."
        else:
            then = " Accept it (it becomes the active model) or redo it."
        step.status.content = ended + then

    def _fit(self, session_id: int) -> ShownFit | None:
        """The fit of an identification session, made on the first call (seconds of work)."""
        with self._identifying:
            if session_id not in self._fits:
                self._fits[session_id] = self.context.act(
                    "Identify the model", lambda db: fit_of(db, session_id)
                )
            return self._fits[session_id]

    def _show_summary(
        self, session_id: int, view: SessionView, recording: Recording | None
    ) -> None:
        if recording is None:
            self.summary.content = f"Session {session_id} has no recording."
            return
        events = self.context.act(
            "Summary", lambda db: len(session_queries.list_events(db, session_id))
        )
        numbers = summary(recording, events or 0)
        current = " / ".join(f"{x:.3f}" for x in numbers.peak_current_mA)
        mean = " / ".join(f"{x:.3f}" for x in numbers.mean_current_mA)
        charge = " / ".join(f"{x:.3f}" for x in numbers.charge_uC)
        loops = " / ".join(f"{x:.3f}" for x in numbers.loop_rms)
        self.loop_plot.data = loop_response(recording)
        self.summary.content = "\n".join(
            [
                f"**Session {session_id}** ({view.state.value}: {view.end_reason})",
                f"- Angle control: {numbers.control_s:.3f} s",
                f"- Tracking error: RMS {numbers.tracking_rms_rad:.3f} rad, "
                f"largest {numbers.tracking_max_rad:.3f} rad",
                f"- λ-loops, muscle 1 / 2: RMS of r_λ − λ̂ {loops}",
                f"- Peak current, muscle 1 / 2: {current} mA (mean while stimulating {mean} mA)",
                f"- Charge delivered, muscle 1 / 2: {charge} µC",
                f"- Events: {numbers.events}",
            ]
        )
        self.download.disabled = False

    def export(self) -> None:
        """Send the angle-control session's recording (CSV and its sidecar, zipped)."""
        session_id = self.steps[CONTROL].session_id
        if session_id is None:
            return
        with export_directory() as directory:
            path = self.context.act(
                "Export",
                lambda db: export_download(db, session_id, ExportFormat.CSV, Path(directory)),
            )
            if path is not None:
                self.context.client.send_file_download(path.name, path.read_bytes())

    # -- live ----------------------------------------------------------------------------

    def refresh(self, frame: LiveFrame) -> None:
        """Live progress of the step's session; its result once it has ended."""
        status = frame.status
        step = next(
            (
                s
                for s in self.steps.values()
                if s.session_id is not None and s.session_id == status.session_id
            ),
            None,
        )
        if step is not None and status.running:
            self._live = step.session_id
            phase = (status.phase or "starting").replace("_", " ")
            elapsed = status.ticks * SAMPLE_PERIOD_S
            step.status.content = (
                f"Session {step.session_id} running: {phase}, {elapsed:.3f} s."
                + _latest_stimulation(frame)
            )
            if step.progress is not None:
                step.progress.visible = True
                assign(step.progress, min(100.0, 100.0 * elapsed / step.planned_s))
        elif self._live is not None:
            self._live = None
            self.update()


def _latest_stimulation(frame: LiveFrame) -> str:
    """The intensity, current and λ̂ of each muscle at the window's last tick, in words."""
    window = frame.window
    if "v1" not in window or len(window["v1"]) == 0:
        return ""
    parts = [
        f"muscle {m}: v {window[f'v{m}'][-1]:.3f}, {window[f'stim_current_mA{m}'][-1]:.3f} mA, "
        f"λ̂ {window[f'lambda_hat{m}'][-1]:.3f}"
        for m in MUSCLES
    ]
    return " Now " + "; ".join(parts) + "."


def _needs_range(calibrated: dict[int, dict[str, Any]], muscles: Any) -> list[str]:
    return [
        f"needs a λ-range calibration of muscle {m}"
        for m in muscles
        if "lambda_max" not in calibrated.get(m, {})
    ]


def _gain(values: dict[str, Any] | None) -> float:
    controller = (values or {}).get("controller") or {}
    gain = controller.get("gain")
    return float(gain) if isinstance(gain, int | float) else math.nan


def _needs_gain(calibrated: dict[int, dict[str, Any]]) -> list[str]:
    return [
        f"needs a tuned λ-gain of muscle {m}"
        for m in MUSCLES
        if math.isnan(_gain(calibrated.get(m)))
    ]


def _state(step: Step) -> str:
    if step.accepted:
        return "accepted"
    if step.session_id is not None:
        return f"session {step.session_id}"
    return "waiting: " + step.needs[0] if step.needs else "ready"


def _ended(db: Session, session_id: int) -> tuple[SessionView, Recording | None]:
    view = session_queries.session_view(db, session_queries.get_session(db, session_id))
    if view.ended_at is None:
        return view, None
    try:
        return view, read_recording(db, session_id)
    except NotFoundError:
        return view, None


def build(context: PanelContext) -> GuidedSessionPanel:
    """The guided session panel of one tab."""
    return GuidedSessionPanel(context)
