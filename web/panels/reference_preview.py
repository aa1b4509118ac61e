"""The angle-control phase a therapist draws, and its preview (pure: no viser, no I/O).

A drawn reference is one of the protocol's angle shapes (steps, ramp, sine, docs/protocols.md);
the phase is validated by the protocol's own models (:func:`~server.protocol_schemas.
parse_protocol`), so the preview shows exactly what a session would play, and a bad value is a
ParameterError naming its field before any session is created.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from control_core.signals import SAMPLE_PERIOD_S
from server.protocol_schemas import AngleControl, ConstantAngle, parse_protocol

MAX_PREVIEW_POINTS = 2000
"""Samples a preview plots at most: every tick of a minute, evenly spaced beyond."""


def steps(levels_rad: Sequence[float], step_duration_s: float) -> dict[str, Any]:
    return {"shape": "steps", "levels_rad": list(levels_rad), "step_duration_s": step_duration_s}


def ramp(start_rad: float, end_rad: float, ramp_duration_s: float) -> dict[str, Any]:
    return {
        "shape": "ramp",
        "start_rad": start_rad,
        "end_rad": end_rad,
        "ramp_duration_s": ramp_duration_s,
    }


def sine(amplitude_rad: float, frequency_hz: float, offset_rad: float) -> dict[str, Any]:
    return {
        "shape": "sine",
        "amplitude_rad": amplitude_rad,
        "frequency_hz": frequency_hz,
        "offset_rad": offset_rad,
    }


def angle_phase(
    reference: Mapping[str, Any], duration_s: float, cocontraction: float
) -> dict[str, Any]:
    """The protocol phase: ``reference`` [rad] for ``duration_s`` with co-contraction
    ``cocontraction`` [rad/s²]."""
    return {
        "kind": "angle_control",
        "duration_s": duration_s,
        "reference": dict(reference),
        "Tcc_d": cocontraction,
    }


def preview(phase: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """(t [s], θ_ref [rad]) of an angle-control ``phase`` whose reference is a shape: each
    tick of Ta up to :data:`MAX_PREVIEW_POINTS`, evenly spaced ticks beyond."""
    (parsed,) = parse_protocol({"phases": [phase]}).phases
    assert isinstance(parsed, AngleControl)  # the phase given is an angle-control one
    reference = parsed.reference
    if isinstance(reference, int | float):
        reference = ConstantAngle(shape="constant", value_rad=reference)
    shape = reference.to_shape()
    ticks = max(1, round(parsed.duration_s / SAMPLE_PERIOD_S))
    stride = math.ceil(ticks / MAX_PREVIEW_POINTS)
    t = np.arange(0, ticks, stride, dtype=np.float64) * SAMPLE_PERIOD_S
    return t, np.array([shape.value_at(float(each)) for each in t])
