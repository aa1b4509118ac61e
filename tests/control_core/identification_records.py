"""Identification records simulated on the nominal plant: a seeded PRBS on r_λ excites muscle
1, muscle 2 or both, segment by segment, and the record carries seeded measurement noise."""

from __future__ import annotations

import numpy as np

from control_core.identification import IdentificationRecord
from control_core.parameters import PlantParameters
from control_core.plant import NominalPlant

ANGLE_NOISE_RAD = 1e-3
VELOCITY_NOISE_RAD_S = 1e-2
LAMBDA_NOISE = 0.02
SEGMENT_S = 40.0


PRBS_LEVELS = (0.05, 0.9)
PRBS_HOLD_TICKS = 16
"""Each level held about 0.6 s: long enough for the arm to swing out (θmax_i is determined by
how the torque changes with θ, so the angle must move far), short enough for many levels."""


def prbs(rng: np.random.Generator, n: int) -> np.ndarray:
    """A random binary sequence of :data:`PRBS_LEVELS` on r_λ, each held PRBS_HOLD_TICKS."""
    levels = rng.integers(0, 2, size=n // PRBS_HOLD_TICKS + 1)
    low, high = PRBS_LEVELS
    return np.repeat(np.where(levels == 1, high, low), PRBS_HOLD_TICKS)[:n]


def simulated_record(
    truth: PlantParameters,
    *,
    segments: tuple[str, ...] = ("1", "2", "both"),
    segment_s: float = SEGMENT_S,
    arm: str = "continuous",
    seed: int = 7,
    measured_velocity: bool = True,
) -> IdentificationRecord:
    """Simulate ``truth`` under PRBS excitation of the muscles named by ``segments``, in order."""
    rng = np.random.default_rng(seed)
    n_segment = round(segment_s / truth.Ta)
    r1 = np.concatenate(
        [prbs(rng, n_segment) if s in ("1", "both") else np.zeros(n_segment) for s in segments]
    )
    r2 = np.concatenate(
        [prbs(rng, n_segment) if s in ("2", "both") else np.zeros(n_segment) for s in segments]
    )
    plant = NominalPlant(truth, arm=arm)
    rows = []
    for k in range(r1.size):
        rows.append((plant.arm.theta, plant.arm.theta_dot, plant.muscle1.lam, plant.muscle2.lam))
        plant.step(float(r1[k]), float(r2[k]))
    theta, theta_dot, lam1, lam2 = np.asarray(rows).T
    n = r1.size
    theta = theta + ANGLE_NOISE_RAD * rng.standard_normal(n)
    theta_dot = theta_dot + VELOCITY_NOISE_RAD_S * rng.standard_normal(n)
    lam1 = lam1 + LAMBDA_NOISE * rng.standard_normal(n)
    lam2 = lam2 + LAMBDA_NOISE * rng.standard_normal(n)
    return IdentificationRecord(
        theta, r1, r2, lam1, lam2, theta_dot if measured_velocity else None, truth.Ta
    )
