"""Errors of the persistence layer; each message says what the caller can do next."""

from __future__ import annotations


class PersistenceError(Exception):
    """Base of every error raised by ``server.db``."""


class NotFoundError(PersistenceError, LookupError):
    """The named row does not exist."""


class AlreadyExistsError(PersistenceError):
    """A row with the same unique name (username, subject code) exists already."""


class ImmutableRecordError(PersistenceError):
    """A saved version, recording or audit entry was about to be changed or deleted."""


class VersionConflictError(PersistenceError):
    """Another writer saved the same version first; roll back and retry."""


class InvalidSessionTransitionError(PersistenceError):
    """The session cannot move from its current state to the requested one."""


class RecordingError(PersistenceError):
    """A recording chunk does not continue the session's recording (gap, overlap, columns)."""
