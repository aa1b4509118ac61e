"""Commands to the runtime, applied by the control thread at the next tick boundary.

Every command is a small frozen value put on a thread-safe queue by any thread
(:meth:`ControlRuntime.submit`); the control thread drains the queue at the start of each tick,
in order, so nothing changes in the middle of a tick. The emergency stop is *not* a command:
it jumps every queue (docs/safety.md, :meth:`ControlRuntime.emergency_stop`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from control_core.pipeline import PipelineConfig, Setpoints
from control_core.protocol import Protocol
from server.safety.limits import ChannelLimits


@dataclass(frozen=True, slots=True)
class SetSetpoints:
    """Manual setpoints from now on (latest wins); replaces a loaded protocol."""

    setpoints: Setpoints


@dataclass(frozen=True, slots=True)
class HoldSetpoints:
    """Hold the running angle control at a target angle and co-contraction (None: keep the
    current one), reached along the nominal response (``SetpointOverride``); the protocol
    waits where it is. Refused (``CommandRefused``) unless angle control runs."""

    theta_ref: float | None
    Tcc_d: float | None


@dataclass(frozen=True, slots=True)
class ReturnToProtocol:
    """Release :class:`HoldSetpoints`: the protocol continues where it waited, bumplessly."""


@dataclass(frozen=True, slots=True)
class LoadProtocol:
    """Play ``protocol`` from its start (replaces manual setpoints or another protocol)."""

    protocol: Protocol


@dataclass(frozen=True, slots=True)
class Pause:
    """Hold the protocol where it is; the pipeline rests (stimulation ramps down)."""


@dataclass(frozen=True, slots=True)
class Resume:
    """Continue the protocol (or the manual setpoints) where :class:`Pause` held it."""


@dataclass(frozen=True, slots=True)
class Arm:
    """Arm stimulation (docs/safety.md): an explicit action of the named clinician."""

    clinician: str


@dataclass(frozen=True, slots=True)
class Disarm:
    """A normal stop: no pulse, stimulator stopped, until the next :class:`Arm`."""

    reason: str
    by: str | None = None


@dataclass(frozen=True, slots=True)
class Reconfigure:
    """Use ``config`` from this tick on (``ControlPipeline.reconfigure``: bumpless).

    With ``based_on``, only if the pipeline's configuration is still that one (the one
    ``config`` was derived from), else refused (``CommandRefused``): a result applied in the
    meantime is never overwritten.
    """

    config: PipelineConfig
    based_on: PipelineConfig | None = None


@dataclass(frozen=True, slots=True)
class SetLimits:
    """New clinician limits per channel; raising one while armed needs ``confirm_raise``."""

    channels: Mapping[int, ChannelLimits]
    clinician: str
    confirm_raise: bool = False


Command = (
    SetSetpoints
    | HoldSetpoints
    | ReturnToProtocol
    | LoadProtocol
    | Pause
    | Resume
    | Arm
    | Disarm
    | Reconfigure
    | SetLimits
)
"""Everything :meth:`ControlRuntime.submit` accepts."""
