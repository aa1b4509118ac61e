"""Protocols: a session as a validated sequence of phases, played tick by tick.

A protocol lists what the station does, in order (docs/architecture.md): λ-range calibration,
λ-gain tuning, angle control of a reference profile at a co-contraction level, torque control
with Td/Tcc_d profiles, identification (a PRBS on r_λ, control_core.identification.excitation),
rest. :class:`ProtocolPlayer` turns it into the :class:`Setpoints` of
each tick: a timed phase ends after its duration; a calibration or tuning phase ends when the
pipeline's record says the procedure is done, or fails the session after its time-out.

The phases hold their references as shapes of ``control_core.references``, evaluated at the
tick's time within the phase: a phase of hours costs no more memory than one of a second. The
JSON form (the ``--protocol`` file and the API body), its limits and its checks against the
subject's safe range are defined once, in ``server.protocol_schemas``, which builds these
dataclasses.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from control_core.identification.excitation import ExcitationPlayer, IdentificationExcitation
from control_core.pipeline import PipelinePhase, Setpoints
from control_core.references import ReferenceShape

PROCEDURES = (PipelinePhase.LAMBDA_RANGE_CALIBRATION, PipelinePhase.LAMBDA_GAIN_TUNING)


@dataclass(frozen=True, slots=True)
class ProtocolPhase:
    """One phase: its length in ticks and the references it plays (None: 0)."""

    kind: PipelinePhase
    ticks: int
    """Length in ticks (for a procedure: its time-out)."""
    muscle: int | None = None
    theta_ref: ReferenceShape | None = None
    Td: ReferenceShape | None = None
    Tcc_d: ReferenceShape | None = None
    excitation: IdentificationExcitation | None = None
    """The r_λ excitation of an identification phase."""

    @property
    def is_procedure(self) -> bool:
        return self.kind in PROCEDURES


@dataclass(frozen=True, slots=True)
class Protocol:
    """A validated sequence of phases."""

    phases: tuple[ProtocolPhase, ...]
    period_s: float

    @property
    def ticks(self) -> int:
        """Upper bound of the length in ticks (procedures counted at their time-out)."""
        return sum(phase.ticks for phase in self.phases)


def _at(reference: ReferenceShape | None, t: float) -> float:
    return 0.0 if reference is None else reference.value_at(t)


class ProtocolPlayer:
    """The setpoints of each tick of a protocol.

    State: the phase index and the ticks spent in it. ``step(last_record)`` takes the
    pipeline's record of the previous tick (None at the start) and returns this tick's
    setpoints, or None once the protocol is over. A procedure whose record reports
    ``calibration_failed``, or that outlives its time-out, ends the protocol: ``failure`` says
    which and why. An identification phase's r_λi come from its :class:`ExcitationPlayer`
    (started with the phase), which reads θ from the record.
    """

    def __init__(self, protocol: Protocol) -> None:
        self.protocol = protocol
        self.index = 0
        self.ticks_in_phase = 0
        self.failure: str | None = None
        self.excitation: ExcitationPlayer | None = None

    @property
    def phase(self) -> ProtocolPhase | None:
        if self.index < len(self.protocol.phases):
            return self.protocol.phases[self.index]
        return None

    def step(self, last_record: Mapping[str, float] | None) -> Setpoints | None:
        phase = self.phase
        if phase is None:
            return None
        if phase.is_procedure and self.ticks_in_phase > 0 and last_record is not None:
            if last_record["calibration_failed"] == 1.0:
                self._fail(f"{phase.kind.value} failed (see the calibration results)")
                return None
            if last_record["calibration_done"] == 1.0:
                return self._advance(last_record)
        if self.ticks_in_phase >= phase.ticks:
            if phase.is_procedure:
                self._fail(f"{phase.kind.value} did not finish within its time-out")
                return None
            return self._advance(last_record)
        t = self.ticks_in_phase * self.protocol.period_s
        self.ticks_in_phase += 1
        if phase.excitation is not None:
            if self.excitation is None:
                self.excitation = ExcitationPlayer(phase.excitation, self.protocol.period_s)
            theta = None if last_record is None else last_record["theta"]
            out = self.excitation.step(theta)
            return Setpoints(phase=phase.kind, r_lambda1=out.r_lambda1, r_lambda2=out.r_lambda2)
        return Setpoints(
            phase=phase.kind,
            theta_ref=_at(phase.theta_ref, t),
            Td=_at(phase.Td, t),
            Tcc_d=_at(phase.Tcc_d, t),
            muscle=phase.muscle,
        )

    def _advance(self, last_record: Mapping[str, float] | None) -> Setpoints | None:
        self.index += 1
        self.ticks_in_phase = 0
        self.excitation = None
        return self.step(last_record)  # a new phase never reads the record of its first tick

    def _fail(self, reason: str) -> None:
        """End the protocol with a reason (step then returns None)."""
        self.failure = f"phase {self.index + 1}: {reason}"
        self.index = len(self.protocol.phases)
