"""The lambda-controlled muscle path of Sec. III-A and its two-step inversion (eqs. 7-11).

One path per muscle i: the closed lambda-loop T_lambda_i (first order, pole b_i), the calcium
dynamics G*_m (pole a) and the angle-dependent torque factor f_i:

    lambda_i(k+1) = b_i lambda_i(k) + (1 - b_i) r_i(k)        (7)
    sigma_i(k+1)  = a sigma_i(k)    + (1 - a) lambda_i(k)      (8)
    T_i(k)        = sigma_i(k) f_i(k),  f_i = ks_i (theta_max_i - theta)   (9)

so r_i(k) first shows in T_i(k+2). The same block is the nominal plant's muscle and the
linearizer's internal model; only who feeds it differs.
"""

from __future__ import annotations

from typing import NamedTuple

from control_core.parameters import PlantParameters


class TwoStepTorque(NamedTuple):
    """T_i(k+2) = minimum + slope r_i(k): eq. (10), with its inverse R_i, eq. (11).

    Built with the predicted f-hat_i(k+2) (eq. 23), as the text of Sec. IV says; the printed
    eq. (11) shows f_i(k), a typo. ``slope`` has the sign of f: positive for the adductor,
    negative for the abductor, never zero inside ]theta_max2, theta_max1[.
    """

    minimum: float
    """T_i,min = T_i(0): the torque the path still makes at zero recruitment (Sec. IV-A)."""
    slope: float

    def torque(self, r: float) -> float:
        """T_i(r), eq. (10)."""
        return self.minimum + self.slope * r

    def inverse(self, u: float) -> float:
        """R_i(u), eq. (11): the r_i(k) for which T_i(k+2) = u."""
        return (u - self.minimum) / self.slope


class MusclePath:
    """State (lambda_i, sigma_i) of one lambda-controlled muscle, eqs. (7)-(9).

    ``lam`` is the recruitment lambda_i (the paper's delayed lambda-bar in eq. 7) and ``sigma``
    the muscular activation sigma_i, both at the current sample k.
    """

    __slots__ = ("_gain", "a", "b", "ks", "lam", "sigma", "theta_max")

    def __init__(
        self,
        *,
        a: float,
        b: float,
        ks: float,
        theta_max: float,
        lam: float = 0.0,
        sigma: float = 0.0,
    ) -> None:
        self.a = a
        self.b = b
        self.ks = ks
        self.theta_max = theta_max
        self.lam = lam
        self.sigma = sigma
        # d T_i(k+2) / d r_i(k) per unit f: how strongly r(k) reaches sigma(k+2), eq. (10).
        self._gain = (1.0 - a) * (1.0 - b)

    def torque_factor(self, theta: float) -> float:
        """f_i(theta) = ks_i (theta_max_i - theta) (Sec. III-A)."""
        return self.ks * (self.theta_max - theta)

    def torque(self, theta: float) -> float:
        """T_i(k) = sigma_i(k) f_i(k), eq. (9)."""
        return self.sigma * self.ks * (self.theta_max - theta)

    def next_sigma(self) -> float:
        """sigma_i(k+1) = a sigma_i(k) + (1 - a) lambda_i(k), eq. (8); known one sample ahead."""
        return self.a * self.sigma + (1.0 - self.a) * self.lam

    def two_step(self, f_predicted: float) -> TwoStepTorque:
        """The two-step torque function of eq. (10) at this sample, for f-hat_i(k+2).

        T_i(k+2) = f-hat_i(k+2) [a sigma_i(k+1) + (1 - a)(b_i lambda_i(k) + (1 - b_i) r_i(k))]
        is affine in r_i(k); its offset is T_i,min of Sec. IV-A.
        """
        free = self.a * self.next_sigma() + (1.0 - self.a) * self.b * self.lam
        return TwoStepTorque(f_predicted * free, f_predicted * self._gain)

    def step(self, r: float) -> None:
        """Advance one sample with the applied recruitment reference r_i(k), eqs. (7)-(8)."""
        self.sigma = self.a * self.sigma + (1.0 - self.a) * self.lam
        self.lam = self.b * self.lam + (1.0 - self.b) * r


def muscle_pair(params: PlantParameters) -> tuple[MusclePath, MusclePath]:
    """The adductor (muscle 1) and abductor (muscle 2) paths of ``params``, at rest."""
    return (
        MusclePath(a=params.a, b=params.b1, ks=params.ks1_J, theta_max=params.theta_max1),
        MusclePath(a=params.a, b=params.b2, ks=params.ks2_J, theta_max=params.theta_max2),
    )
