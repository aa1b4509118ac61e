"""The subject a panel works on: a dropdown of the registered subjects' codes."""

from __future__ import annotations

from collections.abc import Callable

from server.db import repository
from web.panel_context import PanelContext
from web.panels.assign import assign

NO_SUBJECT = "(choose a subject)"


class SubjectChoice:
    """A ``Subject`` dropdown; ``on_change`` runs when another subject is chosen."""

    def __init__(self, context: PanelContext, on_change: Callable[[], None]) -> None:
        self.context = context
        self.dropdown = context.gui.add_dropdown("Subject", (NO_SUBJECT,))
        self.dropdown.on_update(lambda _: on_change())

    @property
    def code(self) -> str | None:
        """The chosen subject's code (None: none chosen)."""
        return None if self.dropdown.value == NO_SUBJECT else self.dropdown.value

    def reload(self, select: str | None = None) -> None:
        """Read the codes again; choose ``select`` if given."""
        codes = self.context.act(
            "Subjects", lambda db: [s.code for s in repository.list_subjects(db)]
        )
        self.dropdown.options = (NO_SUBJECT, *(codes or []))
        if select is not None:
            assign(self.dropdown, select)
