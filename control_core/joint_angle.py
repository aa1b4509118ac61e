"""The two-degree-of-freedom joint-angle controller of Sec. V, on top of the linearizer.

Plant (eq. 6, Euler-discretised as in eqs. 20-21; the linearizer's two-step delay is neglected
in the design, as in the paper):

    G(z) = Ta^2 / (z^2 + g1 z + g0),   g1 = Rm Ta - 2,   g0 = Km Ta^2 - Rm Ta + 1

Feedback (cancels G, places the closed-loop poles, integral action):

    K(z) = G(z)^-1 a0 / (z^2 + b1 z + b0),   b1 = p1,  b0 = -1 - b1,  a0 = p2 - b0
    Gcl(z) = a0 / (z^2 + p1 z + p2)                                         (24)

where z^2 + p1 z + p2 has the discrete pole pair z = exp(s Ta) of the continuous pair with
damping d and natural frequency w0. Rise-time convention (Astrom & Wittenmark, Computer-
Controlled Systems): Tr is the inverse of the steepest slope of the unit step response,
Tr = exp(phi / tan phi) / w0 with phi = arccos d, hence w0 = exp(phi / tan phi) / Tr.
Since b0 = -1 - b1, z^2 + b1 z + b0 = (z - 1)(z + 1 + b1): the controller integrates, and
Gcl(1) = 1.

Prefilter (replaces Gcl by a slower response without complex poles):

    V(z) = Gcl(z)^-1 (1 - e1)(1 - e2) / ((z - e1)(z - e2)),   e_j = exp(s_j Ta), s_j < 0

Typo fixed: the paper prints exp(-s_j Ta) with s_j = -3, -4 1/s, which would be unstable.
The nominal response theta_nom = V Gcl theta_ref is that slow filter applied to theta_ref.

Anti-windup: when the linearizer reports that it achieves a torque other than the demanded
Td, the controller is conditioned (Hanus et al., 1987): its stored past output becomes the
achieved torque and its stored past error the "realisable" error that would have produced it,
so the integrator never winds up against a bound it cannot move.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass
from typing import NamedTuple

from control_core.parameters import AngleControllerParameters, PlantParameters


@dataclass(frozen=True, slots=True)
class AngleControllerDesign:
    """Coefficients of G, K, Gcl and V for one plant and one specification (Sec. V)."""

    Ta: float
    omega0: float
    """Natural frequency of the continuous closed-loop pair [rad/s]."""
    g1: float
    g0: float
    p1: float
    p2: float
    a0: float
    b1: float
    b0: float
    e1: float
    e2: float

    @property
    def plant_denominator(self) -> tuple[float, float, float]:
        """z^2 + g1 z + g0 of G(z)."""
        return (1.0, self.g1, self.g0)

    @property
    def closed_loop_denominator(self) -> tuple[float, float, float]:
        """z^2 + b1 z + b0 + a0 of Gcl(z), eq. (24): equals z^2 + p1 z + p2."""
        return (1.0, self.b1, self.b0 + self.a0)

    @property
    def designed_poles(self) -> tuple[complex, complex]:
        """exp(s Ta) for the continuous pair s = w0 (-d +- j sqrt(1 - d^2))."""
        disc = cmath.sqrt(self.p1 * self.p1 - 4.0 * self.p2)
        return ((-self.p1 + disc) / 2.0, (-self.p1 - disc) / 2.0)

    def closed_loop_dc_gain(self) -> float:
        """Gcl(1) = a0 / (1 + p1 + p2); 1 by construction."""
        return self.a0 / (1.0 + self.b1 + self.b0 + self.a0)


def design_angle_controller(
    plant: PlantParameters, spec: AngleControllerParameters
) -> AngleControllerDesign:
    """Pole placement of Sec. V from (d, Tr) and the prefilter poles from (s1, s2)."""
    Ta = plant.Ta
    phi = math.acos(spec.d)
    omega0 = math.exp(phi / math.tan(phi)) / spec.Tr
    real = -spec.d * omega0 * Ta
    imag = omega0 * math.sqrt(1.0 - spec.d * spec.d) * Ta
    p1 = -2.0 * math.exp(real) * math.cos(imag)
    p2 = math.exp(2.0 * real)
    b1 = p1
    b0 = -1.0 - b1
    return AngleControllerDesign(
        Ta=Ta,
        omega0=omega0,
        g1=plant.Rm_J * Ta - 2.0,
        g0=plant.Km_J * Ta * Ta - plant.Rm_J * Ta + 1.0,
        p1=p1,
        p2=p2,
        a0=p2 - b0,
        b1=b1,
        b0=b0,
        e1=math.exp(spec.s1 * Ta),
        e2=math.exp(spec.s2 * Ta),
    )


class AngleControlOutput(NamedTuple):
    """One sample of the joint-angle controller."""

    Td: float
    """Desired accelerating torque for the linearizer (per unit J)."""
    theta_nom: float
    """Nominal response theta_nom(k) = V Gcl theta_ref."""
    theta_ref_filtered: float
    """Prefilter output w(k) = V theta_ref, the set-point of the feedback loop."""
    error: float
    """w(k) - theta(k) as the controller used it."""


class JointAngleController:
    """K(z) with the prefilter V(z) and the nominal model V Gcl, as difference equations.

    State: the last two values of theta_ref, w, theta_nom, the error and the output Td.
    """

    def __init__(self, design: AngleControllerDesign, theta0: float = 0.0, Km_J: float = 0.0):
        self.design = design
        self._Km_J = Km_J
        self.reset(theta0)

    def reset(self, theta0: float = 0.0, torque0: float | None = None) -> None:
        """Steady state at theta0 with zero error.

        The stored output is ``torque0`` (the torque being applied, e.g. when torque control
        hands over to angle control) or, by default, the torque that holds theta0 at rest
        (G(1) = 1/Km); the integrator then starts from it.
        """
        torque = self._Km_J * theta0 if torque0 is None else torque0
        self._ref = [theta0, theta0]  # theta_ref(k-1), theta_ref(k-2)
        self._w = [theta0, theta0]
        self._nom = [theta0, theta0]
        self._err = [0.0, 0.0]
        self._u = [torque, torque]

    def step(
        self, theta_ref: float, theta: float, achieved_previous: float | None = None
    ) -> AngleControlOutput:
        """Td(k) from theta_ref(k) and the measured theta(k).

        ``achieved_previous`` is the torque the linearizer reported achievable for the
        previous Td (``LinearizerOutput.T_achievable``); when it differs, the controller is
        conditioned before computing Td(k) (no wind-up).
        """
        d = self.design
        sum_e = d.e1 + d.e2
        prod_e = d.e1 * d.e2
        gain_e = (1.0 - d.e1) * (1.0 - d.e2)
        c = d.a0 / (d.Ta * d.Ta)
        if achieved_previous is not None and achieved_previous != self._u[0]:
            self._err[0] += (achieved_previous - self._u[0]) / c
            self._u[0] = achieved_previous

        r1, r2 = self._ref
        w = (
            sum_e * self._w[0]
            - prod_e * self._w[1]
            + gain_e / d.a0 * (theta_ref + d.p1 * r1 + d.p2 * r2)
        )
        nom = sum_e * self._nom[0] - prod_e * self._nom[1] + gain_e * r2
        error = w - theta
        torque = (
            -d.b1 * self._u[0]
            - d.b0 * self._u[1]
            + c * (error + d.g1 * self._err[0] + d.g0 * self._err[1])
        )

        self._ref = [theta_ref, r1]
        self._w = [w, self._w[0]]
        self._nom = [nom, self._nom[0]]
        self._err = [error, self._err[0]]
        self._u = [torque, self._u[0]]
        return AngleControlOutput(Td=torque, theta_nom=nom, theta_ref_filtered=w, error=error)


def make_angle_controller(
    plant: PlantParameters, spec: AngleControllerParameters, theta0: float = 0.0
) -> JointAngleController:
    """The controller of Sec. V designed for ``plant``, at rest at ``theta0``."""
    return JointAngleController(design_angle_controller(plant, spec), theta0, plant.Km_J)
