"""The identification record: what a session measured and applied, one row per tick Ta.

Alignment (docs/control-core.md, "Model identification"): row k holds θ(k), θ̇(k) as measured at
the start of tick k, the r_λi(k) applied in tick k and the λ̂_i(k) measured in tick k (the
response to the pulse of tick k − 1), so that the closed λ-loop reads
λ̂_i(k+1) = b_i λ̂_i(k) + (1 − b_i) r_λi(k) (eq. 7) and the calcium dynamics
σ_i(k+1) = a σ_i(k) + (1 − a) λ̂_i(k) (eq. 8), as in the station's pipeline record.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from control_core.errors import ParameterError
from control_core.signals import SAMPLE_PERIOD_S
from control_core.validation import positive


def _column(name: str, values: np.ndarray, allow_nan: bool) -> np.ndarray:
    out = np.asarray(values, dtype=np.float64).ravel()
    bad = np.isinf(out) if allow_nan else ~np.isfinite(out)
    if bad.any():
        raise ParameterError(
            name, f"must be finite, got a non-finite value at row {int(np.argmax(bad))}"
        )
    return out


@dataclass(frozen=True, slots=True)
class IdentificationRecord:
    """θ [rad], optionally θ̇ [rad/s], r_λi and λ̂_i (NaN = invalid λ̂) per tick, at period Ta.

    Without ``theta_dot`` the velocity is derived from θ by :func:`velocity_from_angle`.
    """

    theta: np.ndarray
    r_lambda1: np.ndarray
    r_lambda2: np.ndarray
    lambda_hat1: np.ndarray
    lambda_hat2: np.ndarray
    theta_dot: np.ndarray | None = None
    Ta: float = SAMPLE_PERIOD_S

    def __post_init__(self) -> None:
        positive("Ta", self.Ta)
        object.__setattr__(self, "theta", _column("theta", self.theta, allow_nan=False))
        n = self.theta.size
        if n < 2:
            raise ParameterError("theta", f"needs at least 2 rows, got {n}")
        for name in ("r_lambda1", "r_lambda2", "lambda_hat1", "lambda_hat2", "theta_dot"):
            raw = getattr(self, name)
            if raw is None:
                continue
            column = _column(name, raw, allow_nan=name.startswith("lambda_hat"))
            if column.size != n:
                raise ParameterError(name, f"needs {n} rows like theta, got {column.size}")
            object.__setattr__(self, name, column)

    @property
    def n_samples(self) -> int:
        return int(self.theta.size)

    def velocity(self) -> np.ndarray:
        """θ̇ as measured, or derived from θ (:func:`velocity_from_angle`)."""
        if self.theta_dot is not None:
            return self.theta_dot
        return velocity_from_angle(self.theta, self.Ta)

    def recruitment(self, muscle: int) -> np.ndarray:
        """λ̂_i of ``muscle`` (1 or 2), NaN where invalid."""
        return self.lambda_hat1 if muscle == 1 else self.lambda_hat2

    def reference(self, muscle: int) -> np.ndarray:
        """r_λi of ``muscle`` (1 or 2)."""
        return self.r_lambda1 if muscle == 1 else self.r_lambda2


def velocity_from_angle(theta: np.ndarray, Ta: float) -> np.ndarray:
    """θ̇(k) = (θ(k+1) − θ(k))/Ta: eq. (20) read backwards (the last row repeats its predecessor).

    For the Euler arm the controller is designed on this is the model's own velocity state, not
    an approximation; the noise it amplifies is removed by the low-pass the regression applies
    to every signal alike (control_core.identification.arm_fit).
    """
    out = np.empty_like(theta)
    out[:-1] = np.diff(theta) / Ta
    out[-1] = out[-2] if theta.size > 1 else 0.0
    return out
