"""Setting a viser input's value from the server, as a user's change would (callbacks fire)."""

from __future__ import annotations

from typing import Any


def assign(handle: Any, value: Any) -> None:
    """``handle.value = value``: viser 1.1.1 defines the setter apart from the getter, which
    mypy reads as a read-only property, so the assignment is typed here once."""
    handle.value = value
