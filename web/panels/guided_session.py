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
identification phase's result is stored too, but inactive: the step shows it and *accept*
activates it (:mod:`web.panels.identification_step`). Why one session per step rather than one
session of all phases: docs/clinician-ui.md.

Each step lists what it needs (from the database: the set-up, the model, the calibrations,
and that the previous step's result was accepted in this tab) and its buttons stay disabled
until then. The publisher's frames show the live progress of the step's session; when it
ends the step reads the session's recording for its plot.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import viser
from sqlalchemy.orm import Session
from viser._gui_handles import GuiProgressBarHandle  # not exported by viser 1.1.1

from control_core.errors import ParameterError
from control_core.identification import Verdict
from control_core.signals import SAMPLE_PERIOD_S
from server.db import repository
from server.db.errors import NotFoundError
from server.db.models import SessionState, StimulationSetup
from server.db.recording import Recording, read_recording
from server.export import ExportFormat
from server.export.archive import export_directory, export_download
from server.protocol_schemas import DEFAULT_PROCEDURE_TIMEOUT_S
from server.security import Permission, has_permission, require_permission
from server.services import session_queries
from server.services.identification_phase import PhaseOutcome
from server.services.session_queries import SessionView
from server.services.session_snapshot import MUSCLES
from web.panel_context import LiveFrame, PanelContext
from web.panels.assign import assign
from web.panels.identification_step import (
    DEFAULT_SEGMENT_S,
    FitView,
    PhaseResult,
    identification_protocol,
    phase_result,
    plan_markdown,
    plan_of,
    segment_words,
)
from web.panels.model_activation import WAITS_FOR_A_CLINICIAN, activate_version, may_activate
from web.panels.no_data import no_data
from web.panels.reference_controls import ReferenceControls
from web.panels.session_results import loop_response, recruitment, summary
from web.panels.subject_choice import SubjectChoice

CALIBRATE = {muscle: f"calibrate{muscle}" for muscle in MUSCLES}
TUNE = "tune"
IDENTIFY = "identify"
CONTROL = "control"
OUTCOME_POLL_S = 0.5
"""How often the identification step looks for the stored version once its session has ended
(the fit takes seconds on the station's own thread)."""
UNREADABLE = PhaseOutcome(None, "its result could not be read (see the notification)")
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
        self.may_activate = may_activate(context.user.role)
        gui = context.gui
        station = context.services.station
        self.channels: tuple[int, int] = (1, 2) if station is None else station.devices.channels
        self.facts: SubjectFacts | None = None
        self._live: int | None = None  # the session seen running in the last frame
        self._results: dict[int, PhaseResult] = {}  # per ended identification session
        self._awaiting: int | None = None  # the identification session whose result is due
        self._next_poll = 0.0
        self._attempts = 0  # identification sessions created in this tab: the next PRBS seed
        self._session_plan: tuple[int, dict[str, Any]] | None = None
        """The identification session not yet ended and the plan in its snapshot."""
        # One read per result and one activation per version, whichever of viser's threads asks.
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
                        no_data(3), _CURVE_SERIES, scales=_SCALES, aspect=1.5,
                        title=f"Recruitment of muscle {muscle}",
                    )  # fmt: skip
            with gui.add_folder("4. Gain tuning"):
                self._procedure_step(TUNE, "gain tuning", "Tune the λ-gains")
            with gui.add_folder("5. Identification"):
                self.segment = gui.add_number(
                    "Segment length (s)", DEFAULT_SEGMENT_S, step=0.5,
                    hint="The phase runs six segments of this length",
                )  # fmt: skip
                self.plan = gui.add_markdown("")
                self._procedure_step(IDENTIFY, "identification", "Run the identification phase")
                self.fit_view = FitView(context)
            with gui.add_folder("6. Angle control"):
                self.reference = ReferenceControls(context)
                status = gui.add_markdown("")
                start = gui.add_button("Create angle-control session", disabled=True)
                self.steps[CONTROL] = Step(CONTROL, "angle control", status, start)
            with gui.add_folder("7. Summary"):
                self.summary = gui.add_markdown("")
                self.loop_plot = gui.add_uplot(
                    no_data(5), _LOOP_SERIES, scales=_SCALES, aspect=1.5,
                    title="λ-loops with the tuned gains",
                )  # fmt: skip
                self.download = gui.add_button("Download recording (CSV)", disabled=True)
        self.reload.on_click(lambda _: self.subject.reload())
        self.segment.on_update(lambda _: self.update())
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
        self._show_plan()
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
            IDENTIFY: base + self._pending(TUNE) + _needs_gain(calibrated) + self._plan_needs(),
            CONTROL: base
            + self._pending(TUNE)
            + _needs_gain(calibrated)
            # A version only a clinician may activate does not hold up a researcher's session.
            + (self._pending(IDENTIFY) if self.may_activate else []),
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

    def _identification_protocol(self) -> dict[str, Any]:
        """The protocol a start (or redo) of the identification step runs now."""
        return identification_protocol(float(self.segment.value), seed=self._attempts + 1)

    def _plan_needs(self) -> list[str]:
        try:
            plan_of(self._identification_protocol())
        except ParameterError as error:
            return [f"needs a segment length the phase accepts ({error.reason})"]
        return []

    def _show_plan(self) -> None:
        """The plan of the identification step before anything runs: that of its session not
        yet ended (the session's snapshot), else that of a phase started now."""
        step = self.steps[IDENTIFY]
        if self._session_plan is not None:
            session_id, plan = self._session_plan
            source = f"session {session_id}'s snapshot"
        else:
            try:
                plan = plan_of(self._identification_protocol())
            except ParameterError as error:
                self.plan.content = f"The phase refuses this segment length: {error}."
                return
            source = "a phase started now"
        self.plan.content = plan_markdown(plan, source)
        step.planned_s = plan["duration_s"]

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
            return self._identification_protocol()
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
        if step.key == IDENTIFY:
            self._attempts += 1
            self._awaiting = None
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
        """Activate the version the step's phase stored (False: none stored, already accepted,
        or refused: a non-clinician, an implausible version)."""
        user = self.context.user
        with self._identifying:
            result = None if step.session_id is None else self._results.get(step.session_id)
            stored = None if result is None else result.stored
            if stored is None or step.accepted:
                return False
            activated = self.context.act(
                "Accept the identification",
                lambda db: activate_version(db, stored.subject_code, stored.version, user).version,
            )
            if activated is None:
                return False
            step.accepted = True
        self.context.notify(
            f"Identification v{activated} active",
            f"The model of {stored.subject_code} identified in session {step.session_id} "
            f"(version {activated}) is now active: sessions created from now on use it.",
        )
        return True

    # -- results -------------------------------------------------------------------------

    def _show_result(self, step: Step) -> bool:
        """Show the state of the step's session, its result once it has ended; whether it has
        ended (in the database)."""
        session_id = step.session_id
        assert session_id is not None
        facts = self.facts
        result = self.context.act(f"The {step.title}", lambda db: _ended(db, session_id))
        if result is None:
            return False
        view, recording = result
        if view.ended_at is None:
            step.status.content = f"Session {session_id} is {view.state.value}."
            if step.accept is not None:  # nothing to accept until it has ended
                step.accept.disabled = True
            if step.key == IDENTIFY:
                self.fit_view.show(None)
                plans = view.parameter_snapshot.get("identification_plan") or [None]
                self._session_plan = None if plans[0] is None else (session_id, plans[0])
                self._show_plan()
            return False
        ended = f"Session {session_id} {view.state.value}: {view.end_reason}."
        if step.accept is not None:
            step.accept.disabled = step.accepted or view.state is not SessionState.FINISHED
        if step.key == CONTROL:
            step.status.content = ended
            self._show_summary(session_id, view, recording)
            return True
        if step.key == IDENTIFY:
            self._show_identification(step, view, ended)
            return True
        if step.accepted:
            step.status.content = ended + " Accepted."
        elif view.state is SessionState.FINISHED:
            step.status.content = ended + " Accept it or redo it."
        else:  # only a finished step may be accepted
            step.status.content = ended + " Redo it."
        if facts is None:
            return True
        if step.key == TUNE:
            gains = [f"muscle {m}: λ-gain {_gain(facts.calibrations.get(m)):.3f}" for m in MUSCLES]
            step.status.content += (
                " Designed on the calibrated curves: " + ", ".join(gains) + ". How each loop "
                "answers with its gain shows in the summary, once angle control ran."
            )
            return True
        if recording is None or step.plot is None:
            return True
        muscle = next(m for m, key in CALIBRATE.items() if key == step.key)
        values = facts.calibrations.get(muscle)
        if values is not None:
            v, measured, fitted = recruitment(recording, muscle, values)
            step.plot.data = (v, measured, fitted)
        return True

    def _show_identification(self, step: Step, view: SessionView, ended: str) -> None:
        """The version the identification phase stored, once the station has fitted it."""
        result = self._result(view.id) if view.started_at is not None else None
        self._awaiting = view.id if result is None and view.started_at is not None else None
        stored = None if result is None else result.stored
        self.fit_view.show(stored)
        self._session_plan = None
        self._show_plan()
        if step.accept is not None:
            step.accept.disabled = (
                step.accepted
                or not self.may_activate
                or stored is None
                or stored.verdict is Verdict.REDO
            )
        if result is None:
            then = (
                " It never ran: redo it."
                if view.started_at is None
                else " Identifying the model from the phase's rows (seconds)…"
            )
        elif stored is None:
            then = f" {result.outcome.message[:1].upper()}{result.outcome.message[1:]}. Redo it."
        elif step.accepted:
            then = f" Accepted: version v{stored.version} is the active model."
        elif stored.verdict is Verdict.REDO:
            then = f" Version v{stored.version} is stored, inactive; its verdict says to redo it."
        elif self.may_activate:
            then = (
                f" Version v{stored.version} is stored, inactive. Accept it (v{stored.version} "
                "becomes the active model) or redo it."
            )
        else:
            then = (
                f" Version v{stored.version} is stored, inactive: {WAITS_FOR_A_CLINICIAN}; a "
                "clinician accepts it here or activates it in the Subject panel."
            )
        step.status.content = ended + then

    def _result(self, session_id: int) -> PhaseResult | None:
        """The result of an ended identification session, read once it is there (None: still
        being fitted)."""
        with self._identifying:
            if session_id not in self._results:
                read = self.context.act(
                    "Identification", lambda db: (phase_result(db, session_id),)
                )
                if read is None:  # refused (the notification says why): no use asking again
                    self._results[session_id] = PhaseResult(UNREADABLE, None)
                elif read[0] is None:
                    return None
                else:
                    self._results[session_id] = read[0]
            return self._results[session_id]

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
                + self._segment_now(step, status.phase, elapsed)
                + _latest_stimulation(frame)
            )
            if step.progress is not None:
                step.progress.visible = True
                assign(step.progress, min(100.0, 100.0 * elapsed / step.planned_s))
        elif self._live is not None and self._ended(self._live):
            self._live = None
            self.update()
        elif self._awaiting is not None and time.monotonic() >= self._next_poll:
            self._next_poll = time.monotonic() + OUTCOME_POLL_S
            self.update()

    def _segment_now(self, step: Step, phase: str | None, elapsed_s: float) -> str:
        """Which segment of the identification phase runs now, in words."""
        if step.key != IDENTIFY or phase != "identification":
            return ""
        if self._session_plan is None or self._session_plan[0] != step.session_id:
            return ""
        return segment_words(self._session_plan[1], elapsed_s)

    def _ended(self, session_id: int) -> bool:
        """Whether the session seen running has ended in the database. The station stops a
        session's run before its end is stored, so a frame may show it stopped while the
        database still has it running: the panel looks again at the next frame."""
        return all(self._show_result(s) for s in self.steps.values() if s.session_id == session_id)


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
