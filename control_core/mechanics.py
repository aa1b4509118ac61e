"""The arm: the second-order mechanical system of Sec. III-C, eq. (6), per unit inertia J.

    theta'' = T - Rm theta' - Km theta,   T = sigma_1 f_1(theta) + sigma_2 f_2(theta)

Two discretisations share one interface, ``step(sigma1, sigma2)``, which advances the arm by
one sample Ta with the muscle activations held over the sample:

* :class:`EulerArm`, eqs. (20)-(21): the model the controller is designed on; the torque is
  evaluated once, at the start of the sample.
* :class:`ContinuousArm`: eq. (6) solved exactly between samples. With sigma_i held, the
  muscle torque is affine in theta, so theta'' = c - K theta - Rm theta' with
  K = Km + sigma_1 ks_1 + sigma_2 ks_2 > 0 and c = sigma_1 ks_1 theta_max1 + sigma_2 ks_2
  theta_max2; f_i(theta(t)) is thereby evaluated continuously, not frozen at the sample.
"""

from __future__ import annotations

import math
from typing import Protocol

from control_core.parameters import PlantParameters


class Arm(Protocol):
    """What the nominal plant needs of an arm model."""

    theta: float
    theta_dot: float

    def step(self, sigma1: float, sigma2: float) -> None: ...


class _ArmState:
    """The state both discretisations carry: theta and theta' at the current sample."""

    __slots__ = ("_p", "theta", "theta_dot")

    def __init__(self, params: PlantParameters, theta: float = 0.0, theta_dot: float = 0.0) -> None:
        self._p = params
        self.theta = theta
        self.theta_dot = theta_dot


class EulerArm(_ArmState):
    """The Euler-discretised arm, eqs. (20)-(21) (x1 = theta, x2 = theta')."""

    __slots__ = ()

    def step(self, sigma1: float, sigma2: float) -> None:
        """Advance with T(k) = sigma_1 f_1(theta(k)) + sigma_2 f_2(theta(k)), eq. (9)."""
        self.step_torque(sigma1 * self._p.f1(self.theta) + sigma2 * self._p.f2(self.theta))

    def step_torque(self, torque: float) -> None:
        """x1(k+1) = x1 + Ta x2;  x2(k+1) = x2 + Ta (-Rm x2 - Km x1 + T(k)), eqs. (20)-(21).

        Driven by a torque directly, this is the linear plant G(z) of Sec. V.
        """
        p = self._p
        x1, x2 = self.theta, self.theta_dot
        self.theta = x1 + p.Ta * x2
        self.theta_dot = x2 + p.Ta * (-p.Rm_J * x2 - p.Km_J * x1 + torque)


# Below this |omega^2| t^2 the series of cosh/sinh is exact to double precision.
_SERIES_LIMIT = 1e-8


class ContinuousArm(_ArmState):
    """Eq. (6) integrated exactly over each sample with sigma_i held (zero-order hold)."""

    __slots__ = ()

    def step(self, sigma1: float, sigma2: float) -> None:
        """Advance by Ta with K = Km + sigma_1 ks_1 + sigma_2 ks_2 and the force
        c = sigma_1 ks_1 theta_max1 + sigma_2 ks_2 theta_max2 held (:func:`oscillator_step`)."""
        p = self._p
        k1 = sigma1 * p.ks1_J
        k2 = sigma2 * p.ks2_J
        self.theta, self.theta_dot = oscillator_step(
            self.theta,
            self.theta_dot,
            p.Km_J + k1 + k2,
            p.Rm_J,
            k1 * p.theta_max1 + k2 * p.theta_max2,
            p.Ta,
        )


def oscillator_step(
    theta: float, theta_dot: float, stiffness: float, damping: float, force: float, t: float
) -> tuple[float, float]:
    """(theta, theta') after t of theta'' = force - stiffness theta - damping theta', exactly.

    The matrix exponential of the damped oscillator in closed form: with e = theta - theta_eq
    (theta_eq = force / stiffness, stiffness > 0), A = [[0, 1], [-K, -Rm]], mu = -Rm/2 and
    omega^2 = Rm^2/4 - K: exp(A t) = e^(mu t) [c(t) I + s(t) (A - mu I)], where
    (c, s) = (cosh w t, sinh(w t)/w), (cos w t, sin(w t)/w) or (1, t) for omega^2 >, <, = 0.
    """
    theta_eq = force / stiffness
    half_damping = 0.5 * damping
    omega_sq = half_damping * half_damping - stiffness
    x = omega_sq * t * t
    if abs(x) < _SERIES_LIMIT:
        c = 1.0 + 0.5 * x
        s = t * (1.0 + x / 6.0)
    elif omega_sq > 0.0:
        w = math.sqrt(omega_sq)
        c = math.cosh(w * t)
        s = math.sinh(w * t) / w
    else:
        w = math.sqrt(-omega_sq)
        c = math.cos(w * t)
        s = math.sin(w * t) / w
    decay = math.exp(-half_damping * t)
    e0 = theta - theta_eq
    return (
        theta_eq + decay * (c * e0 + s * (half_damping * e0 + theta_dot)),
        decay * (c * theta_dot - s * (stiffness * e0 + half_damping * theta_dot)),
    )


def make_arm(kind: str, params: PlantParameters) -> Arm:
    """The arm model named ``kind``: ``"euler"`` or ``"continuous"``."""
    if kind == "euler":
        return EulerArm(params)
    if kind == "continuous":
        return ContinuousArm(params)
    raise ValueError(f"arm model: expected 'euler' or 'continuous', got {kind!r}")
