"""Identification of the paper's Table I model from a recorded session (docs/control-core.md,
"Model identification"): the closed λ-loops' poles b_i (eq. 7), the calcium pole a (eq. 8) and
the arm and torque factors Km/J, Rm/J, ks_i/J, θmax_i (eqs. 9, 20-21), with a verdict."""

from control_core.identification.identify import (
    PARAMETER_FIELDS,
    IdentificationQuality,
    IdentificationResult,
    identify_model,
)
from control_core.identification.quality import Verdict
from control_core.identification.record import IdentificationRecord, velocity_from_angle

__all__ = [
    "PARAMETER_FIELDS",
    "IdentificationQuality",
    "IdentificationRecord",
    "IdentificationResult",
    "Verdict",
    "identify_model",
    "velocity_from_angle",
]
