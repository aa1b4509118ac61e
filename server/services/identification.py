"""Model identifications: Table-I parameter sets validated by the control core.

A saved or re-activated identification must be plausible for an arm
(:mod:`control_core.plausible_ranges`, docs/physiological-bounds.md) and give a safe range that
contains the rest angle inside the subject's range of motion (:meth:`SupervisorConfig.for_plant`).
"""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from control_core.errors import ParameterError
from control_core.parameters import (
    ParameterSet,
    PlantParameters,
    parameter_set_from_mapping,
    parameter_set_to_mapping,
)
from control_core.plausible_ranges import check_plausible_parameter_set
from server.db import repository
from server.db.models import ModelIdentification, Subject, User
from server.safety.supervisor import SupervisorConfig
from server.services.errors import StateConflictError
from server.services.validation import field_prefix


def subject_safe_range(db: Session, subject: Subject, plant: PlantParameters) -> SupervisorConfig:
    """The supervisor config whose ``angle_range_rad`` is ``subject``'s safe range with model
    ``plant``: the model's range within the active set-up's range of motion (if it has one)."""
    setup = repository.get_active_setup(db, subject)
    return SupervisorConfig.for_plant(
        plant, clinician_range_rad=None if setup is None else setup.range_of_motion_rad
    )


def plausible_parameter_set(db: Session, subject: Subject, parameters: Any) -> ParameterSet:
    """The parameter set of ``parameters`` if it is plausible and gives the subject a safe range
    (:func:`subject_safe_range`); else a ParameterError naming the field."""
    parameter_set = check_plausible_parameter_set(parameter_set_from_mapping(parameters))
    subject_safe_range(db, subject, parameter_set.plant)
    return parameter_set


def create_identification(
    db: Session,
    *,
    subject: Subject,
    parameters: dict[str, Any],
    fit_metrics: dict[str, float],
    provenance: dict[str, Any],
    actor: User,
    active: bool = True,
) -> ModelIdentification:
    """Save a new identification of ``subject``, the active one unless ``active`` is False.

    ``parameters`` must pass :func:`plausible_parameter_set` (field names of Table I, the
    plausible ranges); it is stored complete, with the defaults (Ta, controller) filled in, so
    that a later change of a default cannot change what was saved.
    """
    with field_prefix("parameters"):
        parameter_set = plausible_parameter_set(db, subject, parameters)
    return repository.create_identification_version(
        db,
        subject=subject,
        parameters=parameter_set_to_mapping(parameter_set),
        fit_metrics=fit_metrics,
        provenance=provenance,
        actor=actor,
        active=active,
    )


def usable_plant(db: Session, subject: Subject, row: ModelIdentification) -> PlantParameters:
    """The plant of a saved identification that may be activated or run; a StateConflictError
    (409) names the field of one saved before these bounds existed that is implausible."""
    try:
        return plausible_parameter_set(db, subject, row.parameters).plant
    except ParameterError as error:
        raise StateConflictError(
            f"identification v{row.version} of {subject.code!r} cannot be used: parameters."
            f"{error.field}: {error.reason}; save a new identification"
        ) from None


def activate_identification(
    db: Session, subject: Subject, row: ModelIdentification, actor: User
) -> ModelIdentification:
    """Make a saved identification the active one again, if it is still usable."""
    usable_plant(db, subject, row)
    repository.set_active_identification(db, row, actor)
    return row


def plant_of(identification: ModelIdentification) -> PlantParameters:
    """The plant model of a saved identification."""
    return parameter_set_from_mapping(identification.parameters).plant
