"""Accelerating and co-contraction torques of an antagonistic pair (paper, eqs. 2-5).

Muscle 1 pulls with T1 >= 0 (adduction), muscle 2 with T2 <= 0 (abduction).
"""

from __future__ import annotations


def accelerating_torque(T1: float, T2: float) -> float:
    """T(T1, T2) := T1 + T2, eq. (2)."""
    return T1 + T2


def cocontraction_torque(T1: float, T2: float) -> float:
    """Tcc(T1, T2) := min(T1, -T2), eq. (3)."""
    return min(T1, -T2)


def muscle_torques(Td: float, Tcc_d: float) -> tuple[float, float]:
    """Inverse transforms T1^I and T2^I, eq. (4) and its analogue for muscle 2.

    Returns (T1d, T2d) with T1d >= 0 >= T2d, T1d + T2d = Td and min(T1d, -T2d) = Tcc_d for
    every Td and every Tcc_d >= 0: the antagonist of the moving direction carries exactly the
    co-contraction, the agonist carries it plus the accelerating torque.
    """
    if Tcc_d < 0.0:
        raise ValueError(f"Tcc_d: co-contraction torque must be >= 0, got {Tcc_d}")
    if Td >= 0.0:
        return Tcc_d + Td, -Tcc_d
    return Tcc_d, -Tcc_d + Td
