"""The body of ``POST /sessions/{id}/identification``: how to identify a recorded session's
subject (server.services.session_identification)."""

from __future__ import annotations

from typing import Annotated, Literal, Self

from pydantic import ConfigDict, Field, model_validator

from control_core.identification.identify import DEFAULT_FIT_FRACTION
from server.api.schemas import RequestModel
from server.services.session_identification import IdentificationOptions

MAX_TIME_S = 14_400.0
"""The longest phase (4 h): a window edge beyond it cannot select a row."""

TimeS = Annotated[float, Field(ge=0.0, le=MAX_TIME_S)]


class SessionIdentificationCreate(RequestModel):
    """Identify the subject's model (Table I) on the session's longest run of closed-loop
    ticks, between ``start_s`` and ``end_s`` of the record's time if given: the first
    ``fit_fraction`` of the rows are fitted, the rest judge the fit. The result is saved as a
    new, inactive identification version; a ``redo`` verdict is refused (422 on
    ``store_redo``, naming the reason) unless ``store_redo`` is true."""

    model_config = ConfigDict(
        json_schema_extra={"examples": [{"fit_fraction": 0.7, "start_s": 40.0}]}
    )

    fit_fraction: Annotated[float, Field(gt=0.0, lt=1.0)] = DEFAULT_FIT_FRACTION
    arm_model: Literal["continuous", "euler"] = "continuous"
    """The arm simulated: ``continuous`` (a subject's arm), ``euler`` (the Euler nominal plant)."""
    start_s: TimeS | None = None
    end_s: TimeS | None = None
    store_redo: bool = False

    @model_validator(mode="after")
    def _window_not_empty(self) -> Self:
        if self.start_s is not None and self.end_s is not None and self.end_s <= self.start_s:
            raise ValueError("end_s must be after start_s")
        return self

    def options(self) -> IdentificationOptions:
        return IdentificationOptions(self.fit_fraction, self.arm_model, self.start_s, self.end_s)
