"""Two-step-ahead joint-angle prediction (paper, Sec. IV-B, eqs. 20-23).

Substituting the Euler model (20)-(21) into itself gives

    theta-hat(k+2) = x1 + 2 Ta x2 + Ta^2 (-Rm x2 - Km x1 + T(k))          (22)
    f-hat_i(k+2)   = ks_i (theta_max_i - theta-hat(k+2))                   (23)

Typo fixed: the printed eq. (22) has Ta/J in front of the bracket; two Euler steps give Ta^2
(parameters are already per unit J). The prediction depends on T(k) only, not on T(k+1).
"""

from __future__ import annotations

from control_core.parameters import PlantParameters


def predict_angle_two_steps(
    params: PlantParameters, theta: float, theta_dot: float, torque: float
) -> float:
    """theta-hat(k+2) from the measured theta(k), theta'(k) and the torque T(k), eq. (22)."""
    Ta = params.Ta
    acceleration = -params.Rm_J * theta_dot - params.Km_J * theta + torque
    return theta + 2.0 * Ta * theta_dot + Ta * Ta * acceleration
