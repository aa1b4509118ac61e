"""The subject panel: pick or register a subject; its record; its set-up's limits.

Registering goes through the repository rule the REST API uses (a pseudonymous code); saving
limits builds the same request model (:class:`~server.api.schemas.SetupCreate`) and saves a new
set-up version as ``POST /subjects/{code}/setups`` does. A change that only lowers limits or
narrows the range of motion is saved at once; one that raises anything opens a confirmation
listing every value old -> new, and nothing is saved unless it is confirmed. Who may act is the
REST API's rule: registering needs ``edit_subjects``, limits need ``edit_limits`` (clinicians);
a viewer's inputs are disabled, and the service refuses anyway.

Below the record, every inactive identification version has an *activate* control: the REST
route's activation (:func:`~web.panels.model_activation.activate_version`, a clinician's
decision), which refuses a version whose parameters are not plausible with the field and the
reason; for other roles the controls are disabled and say why.
"""

from __future__ import annotations

from collections.abc import Callable

import viser
from pydantic import ValidationError
from sqlalchemy.orm import Session
from viser._gui_handles import GuiModalHandle  # not exported by viser 1.1.1

from server.api.schemas import SetupCreate
from server.db import repository
from server.db.models import User
from server.db.repository import SUBJECT_CODE_RULE
from server.protocol_schemas import parameter_error
from server.security import Permission, has_permission, require_permission
from web.panel_context import LiveFrame, PanelContext
from web.panels.assign import assign
from web.panels.limit_changes import ANGLE_MAX, ANGLE_MIN, LimitChange, channel_key, limit_changes
from web.panels.model_activation import WAITS_FOR_A_CLINICIAN, activate_version, may_activate
from web.panels.subject_choice import SubjectChoice
from web.panels.subject_record import (
    LIMIT_LABELS,
    InactiveVersion,
    inactive_identifications,
    record_markdown,
    setup_values,
    value_label,
)

DEFAULT_CHANNELS = {1: "anterior_deltoid", 2: "posterior_deltoid"}
"""The channels of a subject's first set-up: muscle 1 and muscle 2 of the station."""

FIRST_LIMITS = {
    "max_current_mA": 10.0,
    "max_pulse_width_us": 200.0,
    "max_charge_nC": 2000.0,
    "max_current_slew_mA_per_pulse": 2.0,
    "max_pulse_width_slew_us_per_pulse": 20.0,
}
"""What the form proposes for a first set-up; saving it is confirmed like any raise."""


class SubjectPanel:
    """The handles of one tab's subject panel and what its buttons do."""

    def __init__(self, context: PanelContext) -> None:
        self.context = context
        role = context.user.role
        self.may_register = has_permission(role, Permission.EDIT_SUBJECTS)
        self.may_edit_limits = has_permission(role, Permission.EDIT_LIMITS)
        self.may_activate = may_activate(role)
        gui = context.gui
        self.folder = gui.add_folder("Subject")
        with self.folder:
            self.subject = SubjectChoice(context, self.show)
            self.new_code = gui.add_text(
                "New subject code", "", hint=SUBJECT_CODE_RULE, disabled=not self.may_register
            )
            self.register = gui.add_button("Register subject", disabled=not self.may_register)
            self.record = gui.add_markdown("")
            self.models_folder = gui.add_folder("Activate an identification")
            self.limits_folder = gui.add_folder("Set-up and limits")
        with self.models_folder:
            self.models_status = gui.add_markdown("")
        self.activate: dict[int, viser.GuiButtonHandle] = {}
        """Per inactive identification version, its activate control."""
        self.inputs: dict[str, viser.GuiNumberHandle[float]] = {}
        self.muscles: dict[int, str] = dict(DEFAULT_CHANNELS)
        self.own_range: viser.GuiCheckboxHandle | None = None
        self.save: viser.GuiButtonHandle | None = None
        self.confirmation: GuiModalHandle | None = None
        self.confirm: viser.GuiButtonHandle | None = None
        self.confirmation_text: viser.GuiMarkdownHandle | None = None
        self.cancel: viser.GuiButtonHandle | None = None
        self._saved: dict[str, float | None] = {}
        self.register.on_click(lambda _: self.register_subject())
        self.subject.reload()

    # -- subjects ------------------------------------------------------------------------

    def register_subject(self) -> None:
        code = self.new_code.value.strip()

        def register(db: Session) -> str:
            require_permission(self.context.user.role, Permission.EDIT_SUBJECTS)
            user = db.get_one(User, self.context.user.actor.id)
            return repository.create_subject(db, code=code, actor=user).code

        if self.context.act("Register subject", register) is not None:
            assign(self.new_code, "")
            self.context.notify("Subject registered", f"{code} is registered.")
            self.subject.reload(select=code)

    # -- the record and the limits form ---------------------------------------------------

    def show(self) -> None:
        """Show the chosen subject's record and its limits in the form."""
        code = self.subject.code
        if code is None:
            self.record.content = ""
            self._build_form(None)
            self._build_activation([])
            return

        def read(
            db: Session,
        ) -> tuple[str, dict[str, float | None], dict[int, str], list[InactiveVersion]]:
            subject = repository.get_subject(db, code)
            setup = repository.get_active_setup(db, subject)
            muscles = (
                dict(DEFAULT_CHANNELS)
                if setup is None
                else {row.channel: row.muscle for row in setup.channel_limits}
            )
            record = record_markdown(db, code, list(muscles.values()))
            return record, setup_values(setup), muscles, inactive_identifications(db, subject)

        shown = self.context.act("Subject record", read)
        if shown is None:
            return
        self.record.content, saved, self.muscles, inactive = shown
        self._build_form(saved)
        self._build_activation(inactive)

    # -- identification versions ------------------------------------------------------------

    def _build_activation(self, inactive: list[InactiveVersion]) -> None:
        for handle in self.activate.values():
            handle.remove()
        self.activate = {}
        if not inactive:
            self.models_status.content = "No inactive identification version to activate."
            return
        self.models_status.content = (
            "Activating a version makes it the model of every session created from then on."
            if self.may_activate
            else f"Only a clinician may activate one: {WAITS_FOR_A_CLINICIAN}."
        )
        with self.models_folder:
            for version in inactive:
                button = self.context.gui.add_button(
                    f"Activate v{version.version} ({version.describe()})",
                    disabled=not self.may_activate,
                    hint=None if self.may_activate else WAITS_FOR_A_CLINICIAN,
                )
                button.on_click(self._activator(version.version))
                self.activate[version.version] = button

    def _activator(self, version: int) -> Callable[[viser.GuiEvent[viser.GuiButtonHandle]], None]:
        return lambda _: self.activate_version(version)

    def activate_version(self, version: int) -> None:
        """Make identification ``version`` the active one (a clinician's; the service refuses
        an implausible version and says why)."""
        code = self.subject.code
        if code is None:
            return
        user = self.context.user
        activated = self.context.act(
            f"Activate identification v{version}",
            lambda db: activate_version(db, code, version, user).version,
        )
        if activated is not None:
            self.context.notify(
                f"Identification v{activated} active",
                f"Version {activated} is the model of {code}: sessions created from now on use it.",
            )
            self.show()

    def _build_form(self, saved: dict[str, float | None] | None) -> None:
        for handle in [*self.inputs.values(), self.own_range, self.save]:
            if handle is not None:
                handle.remove()
        self.inputs, self.own_range, self.save = {}, None, None
        if saved is None:
            return
        self._saved = saved
        gui, locked = self.context.gui, not self.may_edit_limits
        with self.limits_folder:
            self.own_range = gui.add_checkbox(
                "Own range of motion",
                saved[ANGLE_MIN] is not None,
                disabled=locked,
                hint="Off: the model's safe range alone",
            )
            for key, default in ((ANGLE_MIN, -0.3), (ANGLE_MAX, 0.3)):
                start = saved[key]
                self.inputs[key] = gui.add_number(
                    value_label(key),
                    default if start is None else start,
                    step=0.01,
                    disabled=locked,
                )
            for channel, muscle in self.muscles.items():
                for limit in LIMIT_LABELS:
                    key = channel_key(channel, limit)
                    value = saved.get(key)
                    self.inputs[key] = gui.add_number(
                        f"Channel {channel} ({muscle}): {LIMIT_LABELS[limit]}",
                        FIRST_LIMITS[limit] if value is None else value,
                        min=0.0,
                        step=0.1,
                        disabled=locked,
                    )
            self.save = gui.add_button("Save set-up", disabled=locked)
        self.save.on_click(lambda _: self.save_setup())

    def form_values(self) -> dict[str, float | None]:
        """The set-up the form holds (as :func:`~web.panels.limit_changes.limit_changes` takes
        it)."""
        values: dict[str, float | None] = {
            key: float(handle.value) for key, handle in self.inputs.items()
        }
        if self.own_range is None or not self.own_range.value:
            return {**values, ANGLE_MIN: None, ANGLE_MAX: None}
        return values

    def save_setup(self) -> None:
        """Save the form: at once if nothing is raised, else after the confirmation."""
        values = self.form_values()
        changes = limit_changes(self._saved, values)
        if not changes:
            self.context.notify("Set-up", "Nothing changed.")
            return
        raised = [change for change in changes if change.raises]
        if raised:
            self._confirm(changes, values)
        else:
            self._store(values)

    def _confirm(self, changes: list[LimitChange], values: dict[str, float | None]) -> None:
        lines = [
            f"- {value_label(c.key)}: {c.describe()}" + (" **(raised)**" if c.raises else "")
            for c in changes
        ]
        self.confirmation = self.context.gui.add_modal("Raise the limits?")
        with self.confirmation:
            self.confirmation_text = self.context.gui.add_markdown(
                "These values allow more stimulation than the active set-up:\n\n" + "\n".join(lines)
            )
            self.confirm = self.context.gui.add_button("Confirm and save", color="red")
            self.cancel = self.context.gui.add_button("Cancel")
        self.confirm.on_click(lambda _: self._store(values))
        self.cancel.on_click(lambda _: self._close_confirmation())

    def _close_confirmation(self) -> None:
        if self.confirmation is not None:
            self.confirmation.close()
        self.confirmation = self.confirm = self.confirmation_text = self.cancel = None

    def _store(self, values: dict[str, float | None]) -> None:
        self._close_confirmation()
        code = self.subject.code
        if code is None:
            return
        body = {
            "channel_limits": [
                {
                    "channel": channel,
                    "muscle": muscle,
                    **{limit: values[channel_key(channel, limit)] for limit in LIMIT_LABELS},
                }
                for channel, muscle in self.muscles.items()
            ],
            ANGLE_MIN: values[ANGLE_MIN],
            ANGLE_MAX: values[ANGLE_MAX],
        }

        def store(db: Session) -> int:
            require_permission(self.context.user.role, Permission.EDIT_LIMITS)
            try:
                request = SetupCreate.model_validate(body)
            except ValidationError as error:
                raise parameter_error(error) from None
            setup = repository.create_setup_version(
                db,
                subject=repository.get_subject(db, code),
                channel_limits=[limits.channel_setup() for limits in request.channel_limits],
                actor=db.get_one(User, self.context.user.actor.id),
                range_of_motion_rad=request.range_of_motion_rad(),
            )
            return setup.version

        version = self.context.act("Save set-up", store)
        if version is not None:
            self.context.notify("Set-up saved", f"Set-up v{version} of {code} is now active.")
            self.show()

    def refresh(self, frame: LiveFrame) -> None:
        """The record changes by actions, not by ticks: nothing to update per frame."""


def build(context: PanelContext) -> SubjectPanel:
    """The subject panel of one tab."""
    return SubjectPanel(context)
