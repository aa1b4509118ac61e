"""A session's parameter snapshot and what is built from it.

The snapshot (:func:`parameter_snapshot`) is everything a session runs with, saved when it is
created: the identification, the calibrations, the set-up's channel limits, the safe angle
range, the heartbeat timeout, the protocol and the pipeline configuration. The protocol is saved
with every stored profile it names replaced by that profile's shape (``protocol_profiles`` says
which version each came from), so a later version of a profile does not change the session.
Its runtime plan and validated protocol (:func:`session_plan`) are built from it alone, so what
ran is exactly what was saved; the results a session's procedures find go back as calibration
values (:func:`calibration_values`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict
from functools import partial
from typing import Any

from sqlalchemy.orm import Session

from control_core.emg import EmgCalibration
from control_core.errors import ParameterError
from control_core.lambda_control import LambdaControllerParams
from control_core.parameters import parameter_set_from_mapping
from control_core.pipeline import PipelineConfig, PipelineResults
from control_core.protocol import Protocol
from control_core.recruitment import RecruitmentCurve
from server.db import repository
from server.db.models import ModelIdentification, Subject
from server.json_values import json_ready
from server.protocol_schemas import (
    build_protocol,
    identification_plan,
    parse_protocol,
    resolve_profiles,
)
from server.runtime.assembly import RuntimePlan
from server.safety.guard import why_limits_never_stimulate
from server.safety.limits import ChannelLimits
from server.safety.supervisor import SupervisorConfig
from server.services.errors import StateConflictError
from server.services.identification import subject_safe_range, usable_plant
from server.services.profiles import stored_signal
from server.services.validation import field_prefix
from server.station_service import Station

MUSCLES = (1, 2)
"""Muscle 1 (adduction, anterior deltoid) and muscle 2 (abduction, posterior deltoid)."""


def _muscle_changes(values: Mapping[str, Any]) -> dict[str, Any]:
    """The ``MuscleConfig`` fields a stored calibration sets (``with_muscle`` changes).

    A feature-level calibration (``feature_level``) needs no normalisation of λ̂; its curve was
    saved in λ̂ units (see :func:`calibration_values`).
    """
    changes: dict[str, Any] = {}
    if not values.get("feature_level", False):
        changes["emg_calibration"] = EmgCalibration(values["lambda_base"], values["lambda_max"])
    if values.get("curve") is not None:
        changes["recruitment_curve"] = RecruitmentCurve(**values["curve"])
    controller = values.get("controller")
    if controller is not None:
        params = LambdaControllerParams(**controller)
        changes.update(lambda_gain=params.gain, v_min=params.v_min, v_max=params.v_max)
    return changes


def calibration_values(
    config: PipelineConfig, results: PipelineResults, muscle: int, before: Mapping[str, Any] | None
) -> dict[str, Any] | None:
    """What a session's procedures found for ``muscle`` as stored calibration values, taken
    from the configuration the pipeline applied them to; None if nothing new was found."""
    found = results.muscle(muscle)
    if found.lambda_range is None and found.gain is None:
        return None
    applied = config.muscle(muscle)
    values: dict[str, Any] = dict(before or {})
    if found.lambda_range is not None:
        result = found.lambda_range
        values.update(
            lambda_base=result.lambda_base,
            lambda_max=result.lambda_max,
            noise_std=result.noise_std,
            feature_level=found.lambda_range_feature_level,
        )
    if applied.recruitment_curve is not None:
        values["curve"] = json_ready(asdict(applied.recruitment_curve))
    if applied.lambda_gain is not None:
        values["controller"] = {
            "gain": applied.lambda_gain,
            "v_min": applied.v_min,
            "v_max": applied.v_max,
        }
    return json_ready(values)


def _range_or_none(value: list[float] | None) -> tuple[float, float] | None:
    return None if value is None else (value[0], value[1])


def session_plan(snapshot: Mapping[str, Any]) -> tuple[RuntimePlan, Protocol]:
    """The runtime plan and the validated protocol of a session's snapshot."""
    parameters = parameter_set_from_mapping(snapshot["identification"]["parameters"])
    config = PipelineConfig(parameters=parameters)
    for muscle in MUSCLES:
        calibration = snapshot["calibrations"][str(muscle)]
        if calibration["values"] is not None:
            try:
                config = config.with_muscle(muscle, **_muscle_changes(calibration["values"]))
            except (ParameterError, KeyError, TypeError) as error:
                raise StateConflictError(
                    f"calibration v{calibration['version']} of {calibration['muscle']} cannot "
                    f"be used ({error}); save a new one or activate another version"
                ) from None
    limits = {int(channel): ChannelLimits.of(row) for channel, row in snapshot["limits"].items()}
    supervisor = SupervisorConfig.for_plant(
        parameters.plant,
        angle_range_rad=tuple(snapshot["angle_range_rad"]),
        # Absent from snapshots saved before set-ups had a range of motion: none.
        clinician_range_rad=_range_or_none(snapshot.get("range_of_motion_rad")),
        # Absent from snapshots saved before the heartbeat existed: off.
        heartbeat_timeout_s=snapshot.get("heartbeat_timeout_s"),
    )
    protocol = build_protocol(
        snapshot["protocol"], parameters.plant.Ta, angle_range_rad=supervisor.angle_range_rad
    )
    return RuntimePlan(config, limits, supervisor), protocol


def resolved_protocol(
    db: Session, protocol: Mapping[str, Any]
) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """``protocol`` with the stored profiles it names replaced by their shapes, and which
    profile version each field came from (a bad phase is a ParameterError naming
    ``protocol.phases[i].field``)."""
    with field_prefix("protocol"):
        body, sources = resolve_profiles(
            parse_protocol(protocol),
            partial(stored_signal, db),
        )
    return body.model_dump(mode="json"), sources


def checked_model(
    db: Session, subject: Subject, protocol: Mapping[str, Any]
) -> tuple[ModelIdentification, SupervisorConfig]:
    """The subject's active identification and safe angle range, with ``protocol`` checked
    against them (a bad phase is a ParameterError naming ``protocol.phases[i].field``)."""
    identification = repository.get_active_identification(db, subject)
    if identification is None:
        raise StateConflictError(
            f"subject {subject.code!r} has no model identification: save one before a session"
        )
    plant = usable_plant(db, subject, identification)
    supervisor = subject_safe_range(db, subject, plant)
    resolved, _ = resolved_protocol(db, protocol)
    with field_prefix("protocol"):
        build_protocol(resolved, plant.Ta, angle_range_rad=supervisor.angle_range_rad)
    return identification, supervisor


def parameter_snapshot(
    db: Session,
    subject: Subject,
    station: Station,
    identification: ModelIdentification,
    supervisor: SupervisorConfig,
    protocol: Mapping[str, Any],
    heartbeat_timeout_s: float | None,
) -> dict[str, Any]:
    """Everything the session will run with (:mod:`server.services.sessions`)."""
    setup = repository.get_active_setup(db, subject)
    if setup is None:
        raise StateConflictError(
            f"subject {subject.code!r} has no stimulation set-up: save its channel limits first"
        )
    by_channel = {limits.channel: limits for limits in setup.channel_limits}
    missing = [channel for channel in station.channels if channel not in by_channel]
    if missing:
        raise StateConflictError(
            f"set-up v{setup.version} of {subject.code!r} has no limits for channel(s) "
            f"{missing}: this station stimulates muscle 1 on channel {station.channels[0]} "
            f"and muscle 2 on channel {station.channels[1]}"
        )
    range_of_motion = setup.range_of_motion_rad
    limits: dict[str, Any] = {}
    calibrations: dict[str, Any] = {}
    for muscle, channel in zip(MUSCLES, station.channels, strict=True):
        row = by_channel[channel]
        problem = why_limits_never_stimulate(station.stimulator_limits, row.limits)
        if problem is not None:
            raise StateConflictError(
                f"set-up v{setup.version} of {subject.code!r}, channel {channel}: {problem}; "
                "save a set-up this station's stimulator can deliver"
            )
        limits[str(channel)] = {"muscle": row.muscle, **asdict(row.limits)}
        active = repository.get_active_calibration(db, subject, row.muscle)
        calibrations[str(muscle)] = {
            "muscle": row.muscle,
            "channel": channel,
            "version": None if active is None else active.version,
            "values": None if active is None else active.values,
        }
    snapshot = {
        "station_id": station.station_id,
        "identification": {
            "version": identification.version,
            "parameters": identification.parameters,
        },
        "setup_version": setup.version,
        "limits": limits,
        "calibrations": calibrations,
        "range_of_motion_rad": None if range_of_motion is None else list(range_of_motion),
        "angle_range_rad": list(supervisor.angle_range_rad),
        "heartbeat_timeout_s": heartbeat_timeout_s,
    }
    snapshot["protocol"], snapshot["protocol_profiles"] = resolved_protocol(db, protocol)
    # Shown before the session starts: what each identification phase does and will give.
    snapshot["identification_plan"] = identification_plan(snapshot["protocol"])
    plan, _ = session_plan(snapshot)
    snapshot["pipeline"] = json_ready(asdict(plan.config))
    snapshot["supervisor"] = json_ready(asdict(plan.supervisor))
    return snapshot
