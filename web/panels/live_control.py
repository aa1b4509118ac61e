"""Live control during angle control: a target angle, a co-contraction, back to the protocol,
and per muscle the λ-controller's pole with apply and revert.

Every action goes through :class:`~server.services.live_control.LiveControlService` (the REST
API's live control, docs/live-control.md) in :meth:`PanelContext.act`, so a refusal is a
notification in the tab that acted and changes nothing. The controls are greyed out unless
the frame's session runs angle control, is not paused and this user may steer it
(:func:`steering_refusal` says why not); the service still decides.

Revert re-designs the gain the last apply replaced: the service designs kg = (1 − p)/slope on
the muscle's curve, so the pole giving the previous gain kg₀ on the same slope is
p₀ = 1 − kg₀·slope (:func:`pole_for_gain`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import viser

from control_core.pipeline import PipelinePhase
from server.security import Role
from server.services.live_control import LiveControlService, SetpointsView, TuningView
from server.station_service import StationStatus
from web.panel_context import LiveFrame, PanelContext, UiUser
from web.panels.assign import assign
from web.panels.live_values import newest
from web.panels.session_facts import SessionFact, SessionFacts

ANGLE_STEP_RAD = 0.001
"""The target slider's step; its ends sit one step inside the safe range (strictly inside)."""
TCC_MAX = 1.0
"""The co-contraction slider's top (rad/s²): the service admits up to 10, the protocols use
about 0.05."""
TCC_STEP = 0.005
DEFAULT_POLE = 0.6
MUSCLES = (1, 2)


def steering_refusal(
    status: StationStatus, fact: SessionFact | None, user: UiUser, paused: bool
) -> str | None:
    """Why this user cannot steer the frame's session now, in words (None: they can)."""
    session_id = status.session_id
    if fact is None or session_id is None:
        return "no session on this station yet"
    if not fact.may_steer(user):
        if user.role is Role.RESEARCHER:
            return f"session {session_id} was created by {fact.clinician}: watch only"
        return f"the {user.role.value} role watches only"
    if not status.running:
        return f"session {session_id} is not running"
    if paused:
        return f"session {session_id} is paused"
    if status.phase != PipelinePhase.ANGLE_CONTROL.value:
        return f"session {session_id} runs {status.phase or 'nothing'}, not angle control"
    return None


def pole_for_gain(gain: float, slope: float) -> float:
    """The pole whose design kg = (1 − p)/slope gives ``gain`` on ``slope``."""
    return 1.0 - gain * slope


def setpoints_text(theta_ref_rad: float | None, Tcc_d: float | None) -> str:
    """Where the setpoints come from: the protocol (None), or the manual targets held."""
    if theta_ref_rad is None or Tcc_d is None:
        return "Setpoints: protocol"
    return f"Setpoints: manual, θ_ref {theta_ref_rad:.3f} rad, Tcc_d {Tcc_d:.3f} rad/s²"


def slider_bounds(angle_range_rad: tuple[float, float]) -> tuple[float, float]:
    """The target slider's ends: one step inside the safe range at each side."""
    low, high = angle_range_rad
    return (low + ANGLE_STEP_RAD, high - ANGLE_STEP_RAD)


@dataclass(frozen=True, slots=True)
class Undo:
    """What the last apply replaced on one muscle."""

    gain: float
    slope: float


@dataclass(frozen=True, slots=True)
class MuscleControls:
    pole: viser.GuiNumberHandle
    apply: viser.GuiButtonHandle
    revert: viser.GuiButtonHandle
    gain: viser.GuiMarkdownHandle


class LiveControl:
    """The live-control folder of one tab."""

    def __init__(self, context: PanelContext) -> None:
        self._context = context
        self._facts = SessionFacts(context.services)
        self._session_id: int | None = None
        self._refusal: str | None = ""
        self._syncing = False  # the panel itself moves a slider: not the user's setpoint
        self._undo: dict[int, Undo] = {}
        gui = context.gui
        with gui.add_folder("Live control"):
            self.state = gui.add_markdown("")
            self.target = gui.add_slider(
                "Target angle (rad)", min=-0.1, max=0.1, step=ANGLE_STEP_RAD, initial_value=0.0,
                disabled=True,
            )  # fmt: skip
            self.cocontraction = gui.add_slider(
                "Co-contraction Tcc_d (rad/s²)", min=0.0, max=TCC_MAX, step=TCC_STEP,
                initial_value=0.0, disabled=True,
            )  # fmt: skip
            self.to_protocol = gui.add_button("Back to protocol", disabled=True)
            self.mode = gui.add_markdown(setpoints_text(None, None))
            self.muscles = {
                muscle: MuscleControls(
                    pole=gui.add_number(
                        f"λ-gain pole, muscle {muscle}",
                        initial_value=DEFAULT_POLE,
                        min=0.0,
                        max=0.99,
                        step=0.01,
                        disabled=True,
                    ),
                    apply=gui.add_button(f"Apply pole, muscle {muscle}", disabled=True),
                    revert=gui.add_button(f"Revert gain, muscle {muscle}", disabled=True),
                    gain=gui.add_markdown(""),
                )
                for muscle in MUSCLES
            }
        self.target.on_update(lambda _: self._hold(theta_ref_rad=float(self.target.value)))
        self.cocontraction.on_update(lambda _: self._hold(Tcc_d=float(self.cocontraction.value)))
        self.to_protocol.on_click(lambda _: self._release())
        for muscle, controls in self.muscles.items():
            controls.apply.on_click(partial(self._apply, muscle))
            controls.revert.on_click(partial(self._revert, muscle))

    # -- the publisher's refresh -------------------------------------------------------------

    def refresh(self, frame: LiveFrame) -> None:
        fact = self._facts.of(frame)
        if frame.status.session_id != self._session_id:
            self._session_id = frame.status.session_id
            self._undo.clear()
            if fact is not None:
                low, high = slider_bounds(fact.angle_range_rad)
                self.target.min, self.target.max = low, high
        paused = newest(frame.window, "paused") == 1.0
        refusal = steering_refusal(frame.status, fact, self._context.user, paused)
        if refusal != self._refusal:
            if self._refusal is not None and refusal is None:
                self._follow(frame)  # the sliders start where the loop is
            self._refusal = refusal
            self._set_enabled(refusal is None)
            self.state.content = f"*{refusal}*" if refusal else "Steering the running session."
        mode = self._shown_mode()
        if mode != self.mode.content:  # another tab may have changed it
            self.mode.content = mode

    def _follow(self, frame: LiveFrame) -> None:
        """Put the sliders at the loop's newest setpoints, without sending them."""
        theta_ref = newest(frame.window, "theta_ref")
        tcc = newest(frame.window, "Tcc_d")
        self._syncing = True
        try:
            if theta_ref is not None:
                low, high = self.target.min, self.target.max
                assign(self.target, min(max(round(theta_ref, 3), low), high))
            if tcc is not None:
                assign(self.cocontraction, min(max(round(tcc, 3), 0.0), TCC_MAX))
        finally:
            self._syncing = False

    def _set_enabled(self, enabled: bool) -> None:
        for handle in (self.target, self.cocontraction, self.to_protocol):
            handle.disabled = not enabled
        for muscle, controls in self.muscles.items():
            controls.pole.disabled = not enabled
            controls.apply.disabled = not enabled
            controls.revert.disabled = not enabled or muscle not in self._undo

    # -- the user's actions (viser's worker threads) -----------------------------------------

    @property
    def _service(self) -> LiveControlService:
        return self._context.services.live_control

    def _hold(self, *, theta_ref_rad: float | None = None, Tcc_d: float | None = None) -> None:
        if not self._syncing:
            self._set_setpoints("Setpoints", manual=True, theta_ref_rad=theta_ref_rad, Tcc_d=Tcc_d)

    def _release(self) -> None:
        self._set_setpoints("Back to protocol", manual=False)

    def _set_setpoints(
        self,
        title: str,
        *,
        manual: bool,
        theta_ref_rad: float | None = None,
        Tcc_d: float | None = None,
    ) -> None:
        """The service's ``set_setpoints`` for the shown session (none shown: nothing)."""
        session_id = self._session_id
        if session_id is None:
            return
        user = self._context.user
        view = self._context.act(
            title,
            lambda _db: self._service.set_setpoints(
                session_id, user.actor, user.role, manual=manual, theta_ref_rad=theta_ref_rad,
                Tcc_d=Tcc_d,
            ),
        )  # fmt: skip
        self._show_mode(view)

    def _show_mode(self, view: SetpointsView | None) -> None:
        if view is not None:
            self.mode.content = setpoints_text(view.theta_ref_rad, view.Tcc_d)

    def _shown_mode(self) -> str:
        """The setpoints' source now, read from the session's runtime (what another tab set
        shows here too)."""
        station = self._context.services.station
        view = None if station is None else station.view
        if view is None or view.session_id != self._session_id:
            return setpoints_text(None, None)
        override = view.runtime.setpoint_override
        if not override.holding:
            return setpoints_text(None, None)
        return setpoints_text(override.theta_target, override.Tcc_target)

    def _apply(self, muscle: int, _event: object = None) -> None:
        view = self._tune(muscle, float(self.muscles[muscle].pole.value), "Apply pole")
        if view is not None and view.previous_gain is not None:
            self._undo[muscle] = Undo(view.previous_gain, view.slope)
            self.muscles[muscle].revert.disabled = False

    def _revert(self, muscle: int, _event: object = None) -> None:
        undo = self._undo.get(muscle)
        if undo is None:
            return
        view = self._tune(muscle, pole_for_gain(undo.gain, undo.slope), "Revert gain")
        if view is not None:
            del self._undo[muscle]
            self.muscles[muscle].revert.disabled = True

    def _tune(self, muscle: int, pole: float, what: str) -> TuningView | None:
        session_id = self._session_id
        if session_id is None:
            return None
        user = self._context.user
        view = self._context.act(
            f"{what}, muscle {muscle}",
            lambda _db: self._service.tune(
                session_id, user.actor, user.role, muscle=muscle, pole=pole
            ),
        )
        if view is not None:
            self.muscles[muscle].gain.content = (
                f"Gain {view.gain:.3f} (pole {view.pole:.3f}); before {view.previous_gain:.3f}"
                if view.previous_gain is not None
                else f"Gain {view.gain:.3f} (pole {view.pole:.3f})"
            )
        return view


def build(context: PanelContext) -> LiveControl:
    return LiveControl(context)
