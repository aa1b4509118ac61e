"""Live setpoints: a new target reached along the angle controller's nominal response.

A clinician (or a script) may hold a running angle control at a target angle θ* and
co-contraction Tcc* of their own, then hand the session back to its protocol. Neither change
may reach the stimulation as a jump: the joint-angle controller's prefilter V(z) contains
Gcl(z)^-1 (Sec. V, eq. 24), so a step of θ_ref moves its set-point w by (1 − e1)(1 − e2)/a0 of
the step at once, and the feedback turns that into a step of Td (and so of r_λ and v).

:class:`NominalResponseShaper` therefore moves the reference along the controller's own
nominal response instead, the slow, non-oscillating second-order lag of the prefilter design,

    θ_nom = V Gcl θ_ref = (1 − e1)(1 − e2) / ((z − e1)(z − e2)) θ_ref,   e_j = exp(s_j Ta),

without its two-tick delay:

    y(k) = (e1 + e2) y(k−1) − e1 e2 y(k−2) + (1 − e1)(1 − e2) u(k).

Both poles are real in (0, 1): the step response rises monotonically from the old value to
the new one (no overshoot, so a target inside the safe angle range is approached from inside
it and Tcc stays ≥ 0), with unit static gain, and its largest change per tick is a small
fraction of the step (:meth:`NominalResponseShaper.max_change_per_unit_step`: 4.6 % at the
paper's s1 = −3, s2 = −4 1/s and Ta = 36 ms, against the whole step for a naive jump).

:class:`SetpointOverride` holds the manual target and returns to the protocol bumplessly:
on the way back the difference between the manual reference and the protocol's decays to
zero along the same response (the protocol's own reference keeps moving meanwhile), after
which the protocol's setpoints pass through unchanged.
"""

from __future__ import annotations

from dataclasses import replace
from enum import StrEnum

from control_core.errors import ParameterError
from control_core.joint_angle import AngleControllerDesign
from control_core.pipeline import PipelinePhase, Setpoints
from control_core.validation import finite

SETTLED_TOLERANCE = 1e-6
"""A return to the protocol is over once both offsets are below this (rad; rad/s² for Tcc)."""


class NominalResponseShaper:
    """y = (1 − e1)(1 − e2) / ((z − e1)(z − e2)) u, undelayed (module docstring).

    State: the last two outputs y(k−1), y(k−2).
    """

    def __init__(self, e1: float, e2: float, y0: float = 0.0) -> None:
        for name, pole in (("e1", e1), ("e2", e2)):
            if not 0.0 < finite(name, pole) < 1.0:
                raise ParameterError(name, f"needs a real pole 0 < {name} < 1, got {pole:g}")
        self.e1 = float(e1)
        self.e2 = float(e2)
        self._y = (0.0, 0.0)
        self.reset(y0)

    @classmethod
    def for_design(cls, design: AngleControllerDesign, y0: float = 0.0) -> NominalResponseShaper:
        """The nominal response of the joint-angle controller ``design`` (prefilter poles)."""
        return cls(design.e1, design.e2, y0)

    @property
    def value(self) -> float:
        """The last output y(k−1)."""
        return self._y[0]

    def reset(self, y0: float) -> None:
        """At rest at ``y0`` (both past outputs y0: no velocity)."""
        y = finite("y0", y0)
        self._y = (y, y)

    def step(self, target: float) -> float:
        """One tick towards ``target``: y(k)."""
        e1, e2 = self.e1, self.e2
        y1, y2 = self._y
        y = (e1 + e2) * y1 - e1 * e2 * y2 + (1.0 - e1) * (1.0 - e2) * target
        self._y = (y, y1)
        return y

    def max_change_per_unit_step(self) -> float:
        """The largest |y(k) − y(k−1)| of the response to a unit step from rest.

        The increments are the lag's impulse response, which rises to one peak and then
        decays: the first increment smaller than the one before ends the search.
        """
        probe = NominalResponseShaper(self.e1, self.e2)
        largest = 0.0
        while True:
            before = probe.value
            increment = probe.step(1.0) - before
            if increment < largest:
                return largest
            largest = increment


class OverrideMode(StrEnum):
    """Where a tick's setpoints come from."""

    PROTOCOL = "protocol"
    """The protocol's (or the runtime's manual) setpoints, unchanged."""
    MANUAL = "manual"
    """Angle control at the held target, reached along the nominal response."""
    RETURNING = "returning"
    """The protocol's setpoints plus an offset decaying along the nominal response."""


class SetpointOverride:
    """Manual hold of angle control, and the bumpless way back to the protocol.

    State: the mode, the shaped angle and co-contraction (:class:`NominalResponseShaper`, in
    :attr:`OverrideMode.MANUAL` the references themselves, in :attr:`OverrideMode.RETURNING`
    their offsets from the protocol's), the held targets, whether the offsets were taken yet
    and the last setpoints given out (every tick's, whatever the mode).

    ``step(base)`` gives this tick's setpoints: ``base`` is what the protocol asks for this
    tick (None while holding: the caller does not advance the protocol then, so it continues
    where it was held).
    """

    def __init__(self, design: AngleControllerDesign) -> None:
        self._theta = NominalResponseShaper.for_design(design)
        self._tcc = NominalResponseShaper.for_design(design)
        self.mode = OverrideMode.PROTOCOL
        self.theta_target = 0.0
        self.Tcc_target = 0.0
        self._last: Setpoints | None = None
        self._offsets_set = False

    @property
    def holding(self) -> bool:
        """Manual targets are held (the protocol waits)."""
        return self.mode is OverrideMode.MANUAL

    def hold(self, theta_ref: float | None, Tcc_d: float | None) -> None:
        """Hold angle control at ``theta_ref`` and ``Tcc_d`` (None: keep the current value).

        The shaped references start at the last tick's setpoints, at rest, so the first tick
        moves them by the response's first increment only.
        """
        theta = None if theta_ref is None else finite("theta_ref_rad", theta_ref)
        tcc = None if Tcc_d is None else finite("Tcc_d", Tcc_d)
        if tcc is not None and tcc < 0.0:
            raise ParameterError("Tcc_d", f"co-contraction must be >= 0, got {tcc:g}")
        if self.mode is not OverrideMode.MANUAL:
            start = self._last or Setpoints()
            self._theta.reset(start.theta_ref)
            self._tcc.reset(start.Tcc_d)
            self.theta_target, self.Tcc_target = start.theta_ref, start.Tcc_d
            self.mode = OverrideMode.MANUAL
        if theta is not None:
            self.theta_target = theta
        if tcc is not None:
            self.Tcc_target = tcc

    def release(self) -> None:
        """Back to the protocol, bumplessly (the offsets start at the next :meth:`step`)."""
        if self.mode is OverrideMode.MANUAL:
            self.mode = OverrideMode.RETURNING
            self._offsets_set = False

    def step(self, base: Setpoints | None) -> Setpoints | None:
        """This tick's setpoints (class docstring); None passes through (the protocol ended)."""
        mode = self.mode
        out: Setpoints | None
        if mode is OverrideMode.MANUAL:
            out = Setpoints(
                phase=PipelinePhase.ANGLE_CONTROL,
                theta_ref=self._theta.step(self.theta_target),
                Tcc_d=self._tcc.step(self.Tcc_target),
            )
        elif mode is OverrideMode.RETURNING and base is not None:
            out = self._returning(base)
        else:
            out = base
        self._last = out
        return out

    def _returning(self, base: Setpoints) -> Setpoints:
        if base.phase is not PipelinePhase.ANGLE_CONTROL:
            # Another phase: the pipeline's own switching policy ramps the change.
            self.mode = OverrideMode.PROTOCOL
            return base
        if not self._offsets_set:  # the first tick back: offsets of the manual values
            self._offsets_set = True
            self._theta.reset(self._theta.value - base.theta_ref)
            self._tcc.reset(self._tcc.value - base.Tcc_d)
        d_theta = self._theta.step(0.0)
        d_tcc = self._tcc.step(0.0)
        if abs(d_theta) < SETTLED_TOLERANCE and abs(d_tcc) < SETTLED_TOLERANCE:
            self.mode = OverrideMode.PROTOCOL
            return base
        return replace(base, theta_ref=base.theta_ref + d_theta, Tcc_d=max(0.0, base.Tcc_d + d_tcc))
