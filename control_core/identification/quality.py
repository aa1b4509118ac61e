"""How good an identification is: the verdict (good / usable / redo) and the reason.

The thresholds are the documented ones (docs/control-core.md, "Model identification"): the
free-run NRMSE of θ on the held-out rows, the relative standard errors of the estimates, the
first-order fit of each closed λ-loop, and the plausibility of the parameter set.
"""

from __future__ import annotations

from enum import StrEnum


class Verdict(StrEnum):
    """What a therapist does with the identification."""

    GOOD = "good"
    """Use it: the model predicts the held-out θ closely and every parameter is well determined."""
    USABLE = "usable"
    """Use it with care: the controller will work, but a longer or richer excitation would help."""
    REDO = "redo"
    """Do not use it: repeat the identification (the reason says what to change)."""


NRMSE_GOOD = 0.15
"""Free-run θ error on held-out rows, RMS over the standard deviation of θ there."""
NRMSE_USABLE = 0.35

RELATIVE_SE_GOOD = 0.1
"""Standard error of each estimate relative to its magnitude."""
RELATIVE_SE_USABLE = 0.3

LOOP_R_SQUARED_GOOD = 0.8
"""r² of each closed λ-loop's first-order fit (the gain tuning's acceptance level)."""
LOOP_R_SQUARED_USABLE = 0.5

MIN_RECORD_S = 30.0
"""Shortest record: a fit part of at least about 20 s (several responses of the slowest arm
mode, about 3 s) and a held-out part that can judge it."""

MIN_EXCITATION = 0.03
"""Smallest standard deviation of r_λi over the fit part (normalised λ units): below it the
muscle was not excited and its torque factor, θmax_i and b_i cannot be told apart from noise."""


def judge(
    nrmse: float,
    relative_errors: dict[str, float],
    loop_r_squared: dict[str, float],
    held: tuple[str, ...] = (),
) -> tuple[Verdict, str]:
    """The verdict and its reason from a fit whose parameters are plausible; ``held`` names
    the θmax_i the fit held on a bound of the plausible range (at best ``usable``: the
    excitation did not separate ks_i from θmax_i, and their standard errors understate it)."""
    worst_name, worst = max(relative_errors.items(), key=lambda item: item[1])
    loop_name, loop = min(loop_r_squared.items(), key=lambda item: item[1])
    if not nrmse <= NRMSE_USABLE:
        return Verdict.REDO, (
            f"the model misses the held-out angle (NRMSE {nrmse:.3f} > {NRMSE_USABLE:g}): "
            "excite longer or within the model's range"
        )
    if not worst <= RELATIVE_SE_USABLE:
        return Verdict.REDO, (
            f"{worst_name} is poorly determined (standard error {100 * worst:.0f} % > "
            f"{100 * RELATIVE_SE_USABLE:g} %): excite longer or more strongly"
        )
    if not loop >= LOOP_R_SQUARED_USABLE:
        return Verdict.REDO, (
            f"the closed λ-loop of {loop_name} is not first order (r² {loop:.2f} < "
            f"{LOOP_R_SQUARED_USABLE:g}): noisy λ̂ or an untuned loop"
        )
    weaker = []
    if nrmse > NRMSE_GOOD:
        weaker.append(f"NRMSE {nrmse:.3f} > {NRMSE_GOOD:g}")
    if worst > RELATIVE_SE_GOOD:
        weaker.append(
            f"{worst_name} standard error {100 * worst:.0f} % > {100 * RELATIVE_SE_GOOD:g} %"
        )
    if loop < LOOP_R_SQUARED_GOOD:
        weaker.append(f"λ-loop of {loop_name} r² {loop:.2f} < {LOOP_R_SQUARED_GOOD:g}")
    weaker.extend(f"{name} held at the bound of its plausible range" for name in held)
    if weaker:
        return Verdict.USABLE, "not good: " + "; ".join(weaker)
    return Verdict.GOOD, (
        f"NRMSE {nrmse:.3f} ≤ {NRMSE_GOOD:g}, every standard error ≤ "
        f"{100 * RELATIVE_SE_GOOD:g} %, λ-loops first order"
    )
