"""Error types raised by the control core."""

from __future__ import annotations


class ParameterError(ValueError):
    """A parameter set, option or signal is invalid.

    ``field`` names the offending field so that a CLI, API or UI can point at it;
    the message says what is allowed.
    """

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.reason = message
