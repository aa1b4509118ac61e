"""Request and response bodies of live control (``server.services.live_control``).

Every number is strict (a string or a boolean where a number is due is a 422 naming it) and
bounded; an unknown field is a 422 too.
"""

from __future__ import annotations

from dataclasses import fields
from typing import Annotated, Any, Literal

from pydantic import Field, StrictBool, create_model, model_validator

from server.api.schemas import LARGEST_LIMIT, MAX_CHANNEL, RequestModel, ResponseModel
from server.safety.limits import UNIT, ChannelLimits

MAX_TIME_CONSTANT_S = 10.0
"""Slowest λ-loop a clinician may ask for: the paper's loops settle within a fraction of a
second (poles b_i ≈ 0.8 at 36 ms, τ ≈ 0.16 s); ten seconds is already no control at all."""

MAX_TCC_D = 10.0
"""Largest co-contraction torque per unit J [rad/s²] a manual setpoint may ask for: far above
what the linearizer can realise with both muscles saturated on the simulated subject."""


class ManualSetpoints(RequestModel):
    """Hold angle control at a target angle and co-contraction (each optional: an absent one
    keeps its current value); the reference moves there along the controller's nominal
    response, and the protocol waits where it is until ``{"mode": "protocol"}``."""

    mode: Literal["manual"]
    theta_ref_rad: (
        Annotated[
            float,
            Field(
                strict=True,
                description="Target joint angle [rad]; strictly inside the session's safe angle "
                "range (``parameter_snapshot.angle_range_rad``).",
            ),
        ]
        | None
    ) = None
    Tcc_d: (
        Annotated[
            float,
            Field(
                ge=0.0,
                le=MAX_TCC_D,
                strict=True,
                description="Target co-contraction torque per unit J [rad/s²].",
            ),
        ]
        | None
    ) = None


class ProtocolSetpoints(RequestModel):
    """Return to the protocol: it continues where it waited, the difference between the
    manual and the protocol's reference decaying along the nominal response."""

    mode: Literal["protocol"]


SetpointsUpdate = Annotated[ManualSetpoints | ProtocolSetpoints, Field(discriminator="mode")]
"""The body of ``PUT /sessions/{id}/setpoints``."""


class SetpointsRead(ResponseModel):
    session_id: int
    mode: Literal["manual", "protocol"]
    theta_ref_rad: float | None
    Tcc_d: float | None
    safe_angle_range_rad: tuple[float, float]


class TuningUpdate(RequestModel):
    """Re-design one λ-controller's gain kg = (1 − p)/rc′(v_op) by pole placement on the
    muscle's calibrated recruitment curve; give exactly one of ``pole`` and
    ``time_constant_s`` (p = exp(−Ta/τ))."""

    muscle: Annotated[int, Field(ge=1, le=2, strict=True, description="1 or 2.")]
    pole: Annotated[float, Field(ge=0.0, lt=1.0, strict=True)] | None = None
    time_constant_s: Annotated[float, Field(gt=0.0, le=MAX_TIME_CONSTANT_S, strict=True)] | None = (
        None
    )
    save: StrictBool = Field(
        default=False, description="Also store the gain as a new calibration version."
    )

    @model_validator(mode="after")
    def _one_design_target(self) -> TuningUpdate:
        if (self.pole is None) == (self.time_constant_s is None):
            raise ValueError("give exactly one of pole and time_constant_s")
        return self


class TuningRead(ResponseModel):
    session_id: int
    muscle: int
    gain: float
    previous_gain: float | None
    pole: float
    time_constant_s: float
    slope: float
    v_operating: float
    lambda_operating: float
    calibration_version: int | None


class _LimitsChange(RequestModel):
    channel: Annotated[int, Field(ge=1, le=MAX_CHANNEL, strict=True)]
    confirm: StrictBool = Field(
        default=False, description="Needed to raise any limit (a clinician's confirmation)."
    )

    def changes(self) -> dict[str, float]:
        """The limits given, by name."""
        return {
            limit.name: getattr(self, limit.name)
            for limit in fields(ChannelLimits)
            if getattr(self, limit.name) is not None
        }

    @model_validator(mode="after")
    def _some_limit(self) -> Any:
        if not self.changes():
            raise ValueError("give at least one limit to change")
        return self


# pydantic types create_model's result as a value, not a class usable in annotations.
LimitsUpdate = create_model(  # type: ignore[call-overload]
    "LimitsUpdate",
    __base__=_LimitsChange,
    __module__=__name__,
    __doc__="""New limits of one channel of the running session: the limits given replace the
    current ones, the others stay. Lowering applies at once; raising any needs ``confirm``.""",
    **{
        limit.name: (
            Annotated[float, Field(gt=0.0, le=LARGEST_LIMIT[limit.metadata[UNIT]], strict=True)]
            | None,
            None,
        )
        for limit in fields(ChannelLimits)
    },
)


class LimitsRead(ResponseModel):
    session_id: int
    channel: int
    limits: dict[str, float]
    raised: list[str]
