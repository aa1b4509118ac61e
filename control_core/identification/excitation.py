"""The identification phase's excitation: a PRBS on r_λ of muscle 1, muscle 2 and both.

What the fit needs (control_core.identification.arm_fit): eq. (21) with T = σ₁f₁(θ) + σ₂f₂(θ)
and f_i(θ) = ks_i(θmax_i − θ) (eq. 9) is linear in Km/J, Rm/J, ks_i/J and ks_iθmax_i/J, with
the regressors θ, θ̇, σ_iθ and σ_i, and σ_i follows λ_i by eq. (8) and λ_i follows r_λi by the
closed λ-loop (eq. 7). The regressors are told apart only if σ₁, σ₂ and θ vary independently:

* each muscle works alone for a while (σ₁ > 0 = σ₂ and the reverse), else the two torque
  factors trade against each other; and both together, at two co-contraction levels (the quiet
  muscle held at a floor c), so that σ_i also varies at angles where the other muscle holds
  the arm;
* r_λi switches between two levels at random (a PRBS), held long enough for the arm to swing
  out (its slowest mode takes about 3 s) and short enough for many switches: θ̇ and θ then vary
  independently, and σ_i independently of θ.

Open loop on the arm, not angle control: under angle control the linearizer (Sec. IV) sets σ_i
from θ (it holds T = Kmθ in steady state), which makes σ_iθ, σ_i and θ nearly collinear and
leaves Km/J and ks_i/J undetermined. Here the λ-controllers (closed λ-loops) follow the PRBS,
so r_λi stays within the calibrated range [0, 1] and every pulse passes the guard (the
clinician's limits); the angle is kept inside the subject's safe range by a stop at its edge:
when θ reaches :data:`STOP_FRACTION` of the way to an edge, the muscle that drives the arm
that way (muscle 1 towards θ > 0, muscle 2 towards θ < 0, eq. 9) drops to the floor c until θ
is back within :data:`RELEASE_FRACTION`. The stop only clips the excitation; the record goes on
(the supervisor's safe-range fault stays the last line).

:class:`IdentificationExcitation` is the design (pure data, its PRBS drawn from its seed);
:class:`ExcitationPlayer` plays it tick by tick, its explicit state the tick and the two stops.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from control_core.errors import ParameterError
from control_core.identification.identify import DEFAULT_FIT_FRACTION
from control_core.identification.quality import MIN_RECORD_S, Verdict
from control_core.validation import finite

SEGMENTS: tuple[tuple[str, int], ...] = (
    ("1", 0),
    ("2", 0),
    ("both", 1),
    ("1", 1),
    ("2", 1),
    ("both", 0),
)
"""(which muscles the PRBS drives, index of the co-contraction level), in playing order. Every
kind comes before the held-out last 30 % of the phase, which holds both levels."""

STOP_FRACTION = 0.8
"""Where, on the way from 0 to an edge of the safe range, the stop drops the pushing muscle."""
RELEASE_FRACTION = 0.5
"""Where the stopped muscle is released again (hysteresis: no chatter at the stop)."""

GOOD_FIT_S = 40.0
"""Fit part (seconds) from which a good verdict is expected: about 13 responses of the slowest
arm mode (3 s), measured on the shipped virtual subjects (docs/identification.md)."""


@dataclass(frozen=True, slots=True)
class ExcitationSegment:
    """One segment: which muscles the PRBS drives and the floor c of both."""

    muscles: str
    """``"1"``, ``"2"`` or ``"both"``."""
    floor: float
    start_s: float
    duration_s: float


@dataclass(frozen=True, slots=True)
class ExpectedQuality:
    """What the identification of this excitation is expected to give, before it runs."""

    verdict: Verdict
    reason: str
    fit_s: float
    validation_s: float


@dataclass(frozen=True, slots=True)
class IdentificationExcitation:
    """The PRBS design of an identification phase.

    Attributes:
        segment_s: length of each of the six segments (:data:`SEGMENTS`) [s].
        hold_s: how long each PRBS bit is held [s].
        low, high: the PRBS levels of r_λ (normalised λ, 0 ≤ low < high ≤ 1).
        co_contraction: the two floors c of r_λ (0 ≤ c < high): the quiet muscle's r_λ, and
            the least r_λ of a driven one.
        seed: the PRBS's random generator (one seed, one sequence: repeatable).
        stop_range_rad: the angles at which the stop acts (module docstring), 0 inside.
    """

    segment_s: float
    hold_s: float
    low: float
    high: float
    co_contraction: tuple[float, float]
    seed: int
    stop_range_rad: tuple[float, float] = (-math.inf, math.inf)

    def __post_init__(self) -> None:
        for name in ("segment_s", "hold_s"):
            if finite(name, getattr(self, name)) <= 0.0:
                raise ParameterError(name, "must be > 0")
        low, high = finite("low", self.low), finite("high", self.high)
        if not 0.0 <= low < high <= 1.0:
            raise ParameterError("high", f"needs 0 <= low < high <= 1, got {low:g}, {high:g}")
        if len(self.co_contraction) != 2 or not all(
            0.0 <= finite("co_contraction", c) < high for c in self.co_contraction
        ):
            raise ParameterError("co_contraction", "needs two levels in 0 .. high")
        edge_low, edge_high = self.stop_range_rad
        if not edge_low < 0.0 < edge_high:
            raise ParameterError("stop_range_rad", "must contain the rest angle 0")

    @property
    def duration_s(self) -> float:
        return len(SEGMENTS) * self.segment_s

    @property
    def bits_per_segment(self) -> int:
        """segment_s / hold_s rounded (at least 1): the bits change exactly at the segments'
        boundaries, each held segment_s / bits_per_segment (about ``hold_s``)."""
        return max(1, round(self.segment_s / self.hold_s))

    @property
    def segments(self) -> tuple[ExcitationSegment, ...]:
        return tuple(
            ExcitationSegment(
                muscles, self.co_contraction[level], i * self.segment_s, self.segment_s
            )
            for i, (muscles, level) in enumerate(SEGMENTS)
        )

    def bits(self) -> tuple[tuple[bool, ...], tuple[bool, ...]]:
        """The PRBS of muscle 1 and of muscle 2: one bit per hold, independent draws."""
        rng = np.random.default_rng(self.seed)
        n = self.bits_per_segment * len(SEGMENTS)
        first, second = rng.integers(0, 2, size=(2, n)).astype(bool)
        return tuple(first.tolist()), tuple(second.tolist())

    def expected_quality(self, fit_fraction: float = DEFAULT_FIT_FRACTION) -> ExpectedQuality:
        """The verdict to expect from the phase's duration (the thresholds are measured on the
        shipped virtual subjects: docs/identification.md)."""
        fit_s = fit_fraction * self.duration_s
        validation_s = self.duration_s - fit_s
        if self.duration_s < MIN_RECORD_S:
            reason = (
                f"{self.duration_s:g} s is shorter than the {MIN_RECORD_S:g} s an "
                "identification needs"
            )
            return ExpectedQuality(Verdict.REDO, reason, fit_s, validation_s)
        if fit_s < GOOD_FIT_S:
            reason = f"expected usable: a fit part of {fit_s:g} s < {GOOD_FIT_S:g} s"
            return ExpectedQuality(Verdict.USABLE, reason, fit_s, validation_s)
        reason = f"expected good: a fit part of {fit_s:g} s >= {GOOD_FIT_S:g} s"
        return ExpectedQuality(Verdict.GOOD, reason, fit_s, validation_s)


@dataclass(frozen=True, slots=True)
class ExcitationOutput:
    """This tick's r_λi and what the excitation is doing."""

    r_lambda1: float
    r_lambda2: float
    segment: int
    stopped1: bool
    stopped2: bool


class ExcitationPlayer:
    """Plays an :class:`IdentificationExcitation` one tick (period ``period_s``) at a time.

    State: the tick within the phase and whether each muscle is stopped at an edge.
    ``step(theta)`` takes the last measured angle (None: none yet, no stop changes) and
    returns this tick's r_λi.
    """

    def __init__(self, excitation: IdentificationExcitation, period_s: float) -> None:
        self.excitation = excitation
        self.period_s = period_s
        self._bits = excitation.bits()
        self._segments = excitation.segments
        self.tick = 0
        self.stopped1 = False
        self.stopped2 = False

    def step(self, theta: float | None) -> ExcitationOutput:
        design = self.excitation
        if theta is not None and math.isfinite(theta):
            edge_low, edge_high = design.stop_range_rad
            if theta >= STOP_FRACTION * edge_high:
                self.stopped1 = True
            elif theta <= RELEASE_FRACTION * edge_high:
                self.stopped1 = False
            if theta <= STOP_FRACTION * edge_low:
                self.stopped2 = True
            elif theta >= RELEASE_FRACTION * edge_low:
                self.stopped2 = False
        t = self.tick * self.period_s
        self.tick += 1
        hold = design.segment_s / design.bits_per_segment
        index = min(int(t / hold + 1e-9), len(self._bits[0]) - 1)
        segment_index = min(int(t / design.segment_s + 1e-9), len(self._segments) - 1)
        segment = self._segments[segment_index]
        floor = segment.floor
        on = max(design.low, floor)
        r = []
        for muscle, stopped in ((1, self.stopped1), (2, self.stopped2)):
            driven = segment.muscles in (str(muscle), "both")
            if stopped or not driven:
                r.append(floor)
            else:
                r.append(design.high if self._bits[muscle - 1][index] else on)
        return ExcitationOutput(r[0], r[1], segment_index, self.stopped1, self.stopped2)
