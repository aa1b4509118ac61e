"""Which edits of a set-up's limits raise what a subject may receive (pure: no viser, no I/O).

A set-up's values, as the subject panel's form holds them: one flat mapping from a key to a
number, ``ch<channel>.<limit>`` for each channel's limits (a larger value allows more
stimulation) and ``angle_min_rad`` / ``angle_max_rad`` for the clinician's range of motion
(None: no range of its own, the model's safe range alone). Lowering a limit or narrowing the
range applies at once; raising a limit or widening the range is confirmed first.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

ANGLE_MIN = "angle_min_rad"
ANGLE_MAX = "angle_max_rad"

SetupValues = Mapping[str, float | None]


def channel_key(channel: int, limit: str) -> str:
    """The form's key of one channel's limit."""
    return f"ch{channel}.{limit}"


@dataclass(frozen=True, slots=True)
class LimitChange:
    """One value of the set-up that changes; None: absent (a new channel, no range)."""

    key: str
    old: float | None
    new: float | None

    @property
    def raises(self) -> bool:
        """Whether the change allows more than before (a higher limit, a wider range)."""
        if self.key == ANGLE_MIN:
            return self.new is None or (self.old is not None and self.new < self.old)
        if self.key == ANGLE_MAX:
            return self.new is None or (self.old is not None and self.new > self.old)
        return self.new is not None and (self.old is None or self.new > self.old)

    def describe(self) -> str:
        """``old -> new`` in words, for the confirmation."""
        return f"{_shown(self.old)} -> {_shown(self.new)}"


def _shown(value: float | None) -> str:
    return "none" if value is None else f"{value:g}"


def limit_changes(old: SetupValues, new: SetupValues) -> list[LimitChange]:
    """Every value that differs between ``old`` and ``new``, in ``new``'s order, then removed."""
    keys = [*new, *(key for key in old if key not in new)]
    return [
        LimitChange(key, old.get(key), new.get(key)) for key in keys if old.get(key) != new.get(key)
    ]
