"""The body of ``POST /sessions/{id}/identification``: how to identify a recorded session's
subject (server.services.session_identification)."""

from __future__ import annotations

from typing import Annotated, Any, Literal, Self

from pydantic import ConfigDict, Field, model_validator

from control_core.identification.identify import DEFAULT_FIT_FRACTION
from server.api.schemas import RequestModel
from server.services.session_identification import IdentificationOptions

MAX_TIME_S = 14_400.0
"""The longest phase (4 h): a window edge beyond it cannot select a row."""

TimeS = Annotated[float, Field(ge=0.0, le=MAX_TIME_S)]

STORED_EXAMPLE: dict[str, Any] = {
    "version": 2,
    "parameters": {
        "Km_J": 4.25,
        "Rm_J": 3.09,
        "theta_max1": 0.72,
        "theta_max2": -0.98,
        "ks1_J": 1.75,
        "ks2_J": 2.30,
        "a": 0.695,
        "b1": 0.72,
        "b2": 0.719,
        "Ta": 0.036,
        "d": 0.5,
        "Tr": 0.3,
        "s1": -3.0,
        "s2": -4.0,
    },
    "fit_metrics": {"nrmse": 0.076, "standard_error.Km_J": 0.30, "loop_r_squared.b1": 0.996},
    "provenance": {
        "method": "station identification of a recorded session",
        "source_session_ids": [12],
        "software_version": "0.1.0",
        "notes": "",
        "ticks": {"first": 343, "count": 1106, "Ta": 0.036},
        "velocity": "measured",
        "excitation": {
            "phase_ticks": {"angle_control": 1106},
            "protocol_phases": [
                {
                    "kind": "angle_control",
                    "duration_s": 40.0,
                    "reference": {
                        "shape": "steps",
                        "levels_rad": [0.0, 0.2, -0.2, 0.15],
                        "step_duration_s": 2.0,
                    },
                    "Tcc_d": {
                        "shape": "steps",
                        "levels": [0.0, 0.3, 0.1, 0.5],
                        "step_duration_s": 7.1,
                    },
                }
            ],
        },
        "options": {"fit_fraction": 0.7, "arm_model": "continuous", "start_s": None, "end_s": None},
        "quality": {
            "verdict": "usable",
            "reason": "not good: ks1_J standard error 14 % > 10 %",
            "nrmse": 0.076,
            "standard_errors": {
                "Km_J": 0.30,
                "Rm_J": 0.15,
                "ks1_J": 0.24,
                "theta_max1": 0.086,
                "ks2_J": 0.29,
                "theta_max2": 0.11,
                "a": 0.047,
            },
            "loop_r_squared": {"b1": 0.996, "b2": 0.992},
            "n_fit": 774,
            "n_validation": 332,
            "angle_range_rad": [-0.246, 0.245],
        },
    },
    "created_by_id": 3,
    "created_at": "2026-03-02T09:41:07Z",
}
"""A version saved from a session (what the API answers; numbers of the simulated subject)."""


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
