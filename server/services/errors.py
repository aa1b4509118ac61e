"""Errors of the service layer (the persistence layer's are in ``server.db.errors``)."""

from __future__ import annotations


class StateConflictError(Exception):
    """The request is well-formed but the current state does not allow it; the message says
    what to do first."""
