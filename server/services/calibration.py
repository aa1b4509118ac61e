"""λ-calibrations per muscle (docs/control-core.md): stored values checked by the control core."""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from control_core.errors import ParameterError
from control_core.plausible_ranges import check_plausible_calibration
from server.db import repository
from server.db.models import LambdaCalibration, Subject, User
from server.services.errors import StateConflictError
from server.services.validation import field_prefix


def create_calibration(
    db: Session,
    *,
    subject: Subject,
    muscle: str,
    values: dict[str, Any],
    quality: float | None,
    raw_data: dict[str, Any] | None,
    actor: User,
) -> LambdaCalibration:
    """Save a new active calibration version after the control core accepted its values.

    ``values`` holds ``lambda_base`` and ``lambda_max`` (feature units) and, optionally, the
    ``noise_std``, the recruitment ``curve`` and the λ-``controller`` parameters as plain
    mappings; each must be plausible (:func:`check_plausible_calibration`: the ranges and the
    λ-loop's stability, docs/physiological-bounds.md).
    """
    with field_prefix("values"):
        check_plausible_calibration(values)
    return repository.create_calibration_version(
        db,
        subject=subject,
        muscle=muscle,
        values=values,
        quality=quality,
        raw_data=raw_data,
        actor=actor,
    )


def activate_calibration(
    db: Session, subject: Subject, row: LambdaCalibration, actor: User
) -> LambdaCalibration:
    """Make a saved calibration its muscle's active one again, if its values are plausible (a
    409 names the field of one saved before these bounds existed that is not)."""
    try:
        check_plausible_calibration(row.values)
    except (ParameterError, KeyError, TypeError) as error:
        raise StateConflictError(
            f"calibration v{row.version} of {subject.code}/{row.muscle} cannot be used "
            f"(values.{error}); save a new calibration"
        ) from None
    repository.set_active_calibration(db, row, actor)
    return row
