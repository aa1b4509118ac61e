"""The nominal neuro-musculoskeletal model of Sec. III (Fig. 3), for the simulation studies.

Two lambda-controlled muscle paths (eqs. 7-9) with their inputs clipped to [0, r_max] (the
constrained actuation of Fig. 4), the torque transforms (eqs. 2-3) and an arm (eq. 6, Euler
or continuous: control_core.mechanics). It has no lambda-controllers, recruitment curves or
fatigue: the virtual subject in ``devices.simulated`` is the hard test bed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from control_core.mechanics import make_arm
from control_core.muscle import muscle_pair
from control_core.parameters import PlantParameters
from control_core.torque_transforms import accelerating_torque, cocontraction_torque


@dataclass(frozen=True, slots=True)
class PlantSample:
    """The plant at sample k, before the input r_i(k) acts."""

    T: float
    Tcc: float
    T1: float
    T2: float
    theta: float
    theta_dot: float


class NominalPlant:
    """Sec. III's model as a simulated plant; ``step(r1, r2)`` advances one sample Ta."""

    def __init__(self, params: PlantParameters, arm: str = "euler", r_max: float = 1.0) -> None:
        if math.isnan(r_max) or r_max <= 0.0:
            raise ValueError(f"r_max: must be > 0 (inf allowed), got {r_max}")
        self.params = params
        self.r_max = r_max
        self.arm = make_arm(arm, params)
        self.muscle1, self.muscle2 = muscle_pair(params)

    def sample(self) -> PlantSample:
        """Torques (eqs. 2, 3, 9) and angle at the current sample."""
        theta = self.arm.theta
        T1 = self.muscle1.torque(theta)
        T2 = self.muscle2.torque(theta)
        return PlantSample(
            T=accelerating_torque(T1, T2),
            Tcc=cocontraction_torque(T1, T2),
            T1=T1,
            T2=T2,
            theta=theta,
            theta_dot=self.arm.theta_dot,
        )

    def step(self, r1: float, r2: float) -> None:
        """Apply r_i(k) (clipped to [0, r_max]) and advance to sample k+1."""
        self.arm.step(self.muscle1.sigma, self.muscle2.sigma)
        self.muscle1.step(min(max(r1, 0.0), self.r_max))
        self.muscle2.step(min(max(r2, 0.0), self.r_max))
