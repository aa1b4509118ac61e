"""Model identifications: Table-I parameter sets validated by the control core."""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from control_core.parameters import (
    PlantParameters,
    parameter_set_from_mapping,
    parameter_set_to_mapping,
)
from server.db import repository
from server.db.models import ModelIdentification, Subject, User
from server.services.validation import field_prefix


def create_identification(
    db: Session,
    *,
    subject: Subject,
    parameters: dict[str, Any],
    fit_metrics: dict[str, float],
    provenance: dict[str, Any],
    actor: User,
) -> ModelIdentification:
    """Save a new active identification of ``subject``.

    ``parameters`` must pass :func:`parameter_set_from_mapping` (field names and ranges of
    Table I); it is stored complete, with the defaults (Ta, controller) filled in, so that a
    later change of a default cannot change what was saved.
    """
    with field_prefix("parameters"):
        parameter_set = parameter_set_from_mapping(parameters)
    return repository.create_identification_version(
        db,
        subject=subject,
        parameters=parameter_set_to_mapping(parameter_set),
        fit_metrics=fit_metrics,
        provenance=provenance,
        actor=actor,
    )


def plant_of(identification: ModelIdentification) -> PlantParameters:
    """The plant model of a saved identification."""
    return parameter_set_from_mapping(identification.parameters).plant
