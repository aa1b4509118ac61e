"""The session's event log, newest first, in words; and the therapist's notes added to it.

The live frame carries the events as the live stream sends them (``kind``, ``message``,
session time ``t_s``, ``data``). A kind is shown as words; a fault also with the meaning of its
code from the recording's legends (:mod:`server.code_legends`), the same text the exports
carry. A note goes through :meth:`SessionService.annotate` (the REST API's annotations, with its
rule: who may run a protocol may annotate) in :meth:`PanelContext.act`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from sqlalchemy.orm import Session

from control_core.errors import ParameterError
from server.api.schemas import MAX_NOTES_LENGTH
from server.code_legends import LEGENDS
from server.security import Permission, has_permission, require_permission
from server.services.sessions import ANNOTATION
from server.services.validation import is_storable_text
from web.panel_context import LiveFrame, PanelContext
from web.panels.assign import assign

SHOWN_EVENTS = 50
"""The newest events the panel lists (the whole log is in the session's export)."""

FAULT_MEANINGS: Mapping[str, str] = {
    code.name: code.meaning for code in LEGENDS["fault"].codes
}  # fmt: skip
"""A fault's name (an event's ``data["fault"]``) -> what it means."""


def event_words(event: Mapping[str, Any]) -> str:
    """One event as a line of the log: session time, what happened, its message."""
    kind = str(event["kind"])
    data = event.get("data") or {}
    if kind == ANNOTATION:
        what = f"Note by {data.get('by', 'someone')}"
    else:
        what = kind.replace("_", " ").capitalize()
    fault = data.get("fault")
    if kind == "fault" and isinstance(fault, str) and fault in FAULT_MEANINGS:
        what = f"{what}: {FAULT_MEANINGS[fault]}"
    return f"**{float(event['t_s']):.3f} s** {what} — {event['message']}"


def event_log(events: Sequence[Mapping[str, Any]], shown: int = SHOWN_EVENTS) -> str:
    """The newest ``shown`` events (``events`` newest first) as markdown lines."""
    if not events:
        return "*No events yet.*"
    lines = [event_words(event) for event in events[:shown]]
    if len(events) > shown:
        lines.append(f"*… and {len(events) - shown} older events (in the session's export).*")
    return "  \n".join(lines)


def checked_note(text: str) -> str:
    """The note to store (trimmed), or a :class:`ParameterError` naming ``note``."""
    note = text.strip()
    if not note:
        raise ParameterError("note", "write a note first")
    if len(note) > MAX_NOTES_LENGTH:
        raise ParameterError("note", f"at most {MAX_NOTES_LENGTH} characters, got {len(note)}")
    if not is_storable_text(note):
        raise ParameterError(
            "note", "must be storable text (no NUL characters, no lone surrogates)"
        )
    return note


class Events:
    """The event log and note input of one tab."""

    def __init__(self, context: PanelContext) -> None:
        self._context = context
        self._session_id: int | None = None
        self._shown: tuple[int | None, int, object] = (None, -1, None)
        gui = context.gui
        with gui.add_folder("Events"):
            # The service's rule, greyed out here: who may run a protocol may annotate.
            watch_only = not has_permission(context.user.role, Permission.RUN_PROTOCOL)
            self.note = gui.add_text("Annotation", initial_value="", disabled=watch_only)
            self.add = gui.add_button("Add annotation", disabled=watch_only)
            self.log = gui.add_markdown(event_log([]))
        self.add.on_click(lambda _: self._annotate())

    def refresh(self, frame: LiveFrame) -> None:
        self._session_id = frame.status.session_id
        events = frame.events
        newest = events[0] if events else None
        key = (self._session_id, len(events), newest and newest.get("t_s"))
        if key != self._shown:  # the log changed: new events or another session
            self._shown = key
            self.log.content = event_log(events)

    def _annotate(self) -> None:
        session_id = self._session_id
        if session_id is None:
            self._context.notify("Annotation: refused", "no session to annotate yet", error=True)
            return
        user = self._context.user
        text = self.note.value

        def annotate(db: Session) -> object:
            require_permission(user.role, Permission.RUN_PROTOCOL)
            return self._context.services.sessions.annotate(
                db, session_id, checked_note(text), None, user.actor
            )

        if self._context.act("Annotation", annotate) is not None:
            assign(self.note, "")


def build(context: PanelContext) -> Events:
    return Events(context)
