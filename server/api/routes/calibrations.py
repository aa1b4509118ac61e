"""``/subjects/{code}/calibrations``: λ-calibrations, one version line per muscle."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, status

from server.api.deps import Calibrator, Reader, SessionDep, SubjectDep
from server.api.schemas import (
    CalibrationCreate,
    CalibrationRead,
    CalibrationVersions,
    MuscleName,
    Version,
)
from server.db import repository
from server.db.models import LambdaCalibration
from server.services import calibration
from server.services.versions import VersionLine, require_active, version_line

router = APIRouter(prefix="/subjects/{code}/calibrations", tags=["calibrations"])

MusclePath = Annotated[MuscleName, Path()]


@router.post("", response_model=CalibrationRead, status_code=status.HTTP_201_CREATED)
def create_calibration(
    body: CalibrationCreate, subject: SubjectDep, user: Calibrator, db: SessionDep
) -> LambdaCalibration:
    """Save a new calibration version of a muscle and make it that muscle's active one."""
    return calibration.create_calibration(
        db,
        subject=subject,
        muscle=body.muscle,
        values=body.values.model_dump(),
        quality=body.quality,
        raw_data=body.raw_data,
        actor=user,
    )


@router.get("", response_model=list[CalibrationRead])
def list_active_calibrations(
    subject: SubjectDep, _reader: Reader, db: SessionDep
) -> list[LambdaCalibration]:
    """The active calibration of each calibrated muscle."""
    return repository.list_active_calibrations(db, subject)


@router.get("/{muscle}", response_model=CalibrationVersions)
def list_calibrations(
    muscle: MusclePath, subject: SubjectDep, _reader: Reader, db: SessionDep
) -> VersionLine[LambdaCalibration]:
    """Every calibration version of one muscle and the active one."""
    return version_line(
        repository.list_calibration_versions(db, subject, muscle),
        repository.get_active_calibration(db, subject, muscle),
    )


@router.get("/{muscle}/active", response_model=CalibrationRead)
def read_active_calibration(
    muscle: MusclePath, subject: SubjectDep, _reader: Reader, db: SessionDep
) -> LambdaCalibration:
    """The calibration of one muscle in use."""
    return require_active(
        repository.get_active_calibration(db, subject, muscle),
        f"muscle {muscle!r} of subject {subject.code!r}",
    )


@router.get("/{muscle}/{version}", response_model=CalibrationRead)
def read_calibration(
    muscle: MusclePath, version: Version, subject: SubjectDep, _reader: Reader, db: SessionDep
) -> LambdaCalibration:
    """One calibration version of one muscle."""
    return repository.get_calibration_version(db, subject, muscle, version)


@router.post("/{muscle}/{version}/activate", response_model=CalibrationRead)
def activate_calibration(
    muscle: MusclePath, version: Version, subject: SubjectDep, user: Calibrator, db: SessionDep
) -> LambdaCalibration:
    """Make an older calibration version (e.g. last session's) the active one again."""
    row = repository.get_calibration_version(db, subject, muscle, version)
    return calibration.activate_calibration(db, subject, row, user)
