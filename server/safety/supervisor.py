"""The safety supervisor: arming, the fault latch and every stop (docs/safety.md).

The supervisor owns the :class:`~server.safety.guard.StimulationGuard`'s arming and the
stimulator's stop path; the guard still does every clamping (docs/safety.md). States
(:class:`SupervisorState`): DISARMED (start-up, after a normal stop), ARMED, FAULTED (latched).

* **Arming** (§6.1) is an explicit clinician action (:meth:`SafetySupervisor.arm`, at a tick
  boundary), refused while any fault condition is present; it arms the guard, which starts
  every channel from zero and ramps (slew limit). The stimulator's channel list is
  (re)initialised before, on the caller's thread (:meth:`SafetySupervisor.prepare_arm`), never
  on the tick; an arming after a stop that followed that initialisation is refused.
* **Faults** (§6.3, :class:`FaultKind`; detection rules in :class:`SupervisorConfig` and
  :meth:`check_record`) latch stimulation off *within the tick that detects them*: the guard is
  disarmed (so this tick's pulses are already zero) and the stimulator is stopped
  (``stop``, falling back to ``emergency_stop``) by the
  :class:`~server.safety.stopper.StimulatorStopper`, which on a wall-clock runtime does that
  I/O on its own thread, so no tick waits for it. Only :meth:`arm` leaves FAULTED; nothing
  re-arms by itself. Conditions that persist (an invalid angle, a silent sensor) are reported
  once, on their rising edge, and block arming while present.
* **Emergency stop** (§6.4, :meth:`emergency_stop`) may be called from any thread: it calls
  ``stimulator.emergency_stop()`` at once on the caller's thread, ahead of every queue, then
  latches. A tick that was sending pulses at that very moment notices it (the stop
  ``generation`` changed during its update) and stops the stimulator again.
* **Shutdown** (§6.5, :meth:`shutdown`): the runtime's ``stop`` ends here on every exit path.
* **Events** (§6.6): every arming, disarming, limit change, fault and stop goes to the
  :class:`~server.safety.events.EventLog`, never to a database from here.

Threads: the control thread calls everything but :meth:`emergency_stop`, :meth:`heartbeat` and
:meth:`shutdown`, which any thread may call. The latch state is guarded by a small lock; the
guard is disarmed by whichever thread latches (a disarm racing ``guard.apply`` can only turn
pulses off, and :meth:`StimulationGuard.arm` resets the slew state).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, fields
from enum import StrEnum
from typing import Any

from control_core.errors import ParameterError
from control_core.parameters import PlantParameters
from devices.interfaces import DeviceError, DeviceTimeout, Stimulator
from server.safety.events import EventKind, EventLog
from server.safety.guard import StimulationGuard, why_limits_never_stimulate
from server.safety.limits import ChannelLimits
from server.safety.stopper import StimulatorStopper

DEFAULT_LAMBDA_INVALID_PULSES = 3
"""N of "λ̂ invalid for N pulses" (docs/safety.md): 3 periods ≈ 110 ms, a control-loop
watchdog of three missed cycles."""

DEFAULT_MAX_CONSECUTIVE_OVERRUNS = 3
"""K of "repeated loop overruns": 3 missed cycles ≈ 110 ms (docs/safety.md)."""

DEFAULT_MAX_MISSING_FRAMES = 3
"""N of "stimulus-locked eEMG frames missing in a row" (the tick clock's watchdog,
:mod:`server.runtime.tick_source`): 3 periods ≈ 110 ms, as the λ̂-invalid rule."""

DEFAULT_ANGLE_STALE_TICKS = 2
"""Ticks in a row whose angle sample is not newer than the last one: 2 periods = 72 ms is the
first tick boundary beyond the 60 ms IMU staleness limit of docs/safety.md."""

DEFAULT_FROZEN_ANGLE_TICKS = 3
"""Ticks in a row with a bit-identical angle while the same sensor reports motion (below)."""

FROZEN_MIN_RATE_RAD_S = 0.1
"""The frozen-angle rule fires only when |θ̇| ≥ this: the arm then moves ≥ 3.6 mrad per 36 ms
period, above any angle encoder's resolution, so an unchanged θ contradicts the sensor's own
rate. A sensor that freezes at rest (θ̇ = 0) is not detectable this way and is not claimed."""

DEFAULT_ANGLE_MARGIN_FRACTION = 0.1
"""Default safe range: ]θmax2, θmax1[ shrunk by 10 % of its width at each end (our choice; the
clinician sets the subject's range)."""

REST_ANGLE_RAD = 0.0
"""θ = 0 is the arm's rest position (the angle's definition): every safe range contains it, or
a session could not even be armed with the arm at rest."""

STOP_TIMEOUT_S = 0.1
"""Wait for the stimulator's Stop acknowledgement (SM2 MaxResponseTime)."""

_LAMBDA_INVALID_COUNT_FIELDS = ((1, "lambda_invalid_count1"), (2, "lambda_invalid_count2"))

INIT_TIMEOUT_S = 1.0
"""Wait for the stimulator's channel-list initialisation when arming (not on the tick path)."""


class FaultKind(StrEnum):
    """Every fault of docs/safety.md (and the stops that latch like one)."""

    STIMULATOR_ERROR = "stimulator_error"
    STIMULATOR_TIMEOUT = "stimulator_timeout"
    DEVICE_EVENT = "device_event"
    SENSOR_ERROR = "sensor_error"
    SENSOR_TIMEOUT = "sensor_timeout"
    ANGLE_INVALID = "angle_invalid"
    ANGLE_STALE = "angle_stale"
    ANGLE_FROZEN = "angle_frozen"
    ANGLE_OUT_OF_RANGE = "angle_out_of_range"
    LAMBDA_INVALID = "lambda_invalid"
    OVERRUNS = "overruns"
    HEARTBEAT_LOST = "heartbeat_lost"
    EMERGENCY_STOP = "emergency_stop"
    SHUTDOWN = "shutdown"
    RUNTIME_ERROR = "runtime_error"
    FRAMES_MISSING = "frames_missing"


FAULT_CODES: dict[FaultKind, float] = {
    FaultKind.STIMULATOR_ERROR: 1.0,
    FaultKind.STIMULATOR_TIMEOUT: 2.0,
    FaultKind.DEVICE_EVENT: 3.0,
    FaultKind.SENSOR_ERROR: 4.0,
    FaultKind.SENSOR_TIMEOUT: 5.0,
    FaultKind.ANGLE_INVALID: 6.0,
    FaultKind.ANGLE_STALE: 7.0,
    FaultKind.ANGLE_FROZEN: 8.0,
    FaultKind.ANGLE_OUT_OF_RANGE: 9.0,
    FaultKind.LAMBDA_INVALID: 10.0,
    FaultKind.OVERRUNS: 11.0,
    FaultKind.HEARTBEAT_LOST: 12.0,
    FaultKind.EMERGENCY_STOP: 13.0,
    FaultKind.SHUTDOWN: 14.0,
    FaultKind.RUNTIME_ERROR: 15.0,
    FaultKind.FRAMES_MISSING: 16.0,
}
"""The tick record's ``fault`` codes (0 = no fault latched since arming). Saved recordings
hold these numbers: they are frozen, never derived from the enum's order; a new kind gets the
next free code."""


class SupervisorState(StrEnum):
    DISARMED = "disarmed"
    ARMED = "armed"
    FAULTED = "faulted"


class ArmRefused(Exception):
    """Arming is not possible now; the message says what to fix first."""


class LimitsRefused(Exception):
    """A limit change was refused; the message says why."""


@dataclass(frozen=True, slots=True)
class Fault:
    """One latched fault."""

    kind: FaultKind
    message: str
    t_s: float
    tick: int


@dataclass(frozen=True, slots=True)
class SupervisorConfig:
    """Fault thresholds (docs/safety.md). ``None`` switches an optional check off.

    Attributes:
        angle_range_rad: (low, high): θ must stay strictly inside; use :meth:`for_plant` to
            check it lies inside the model's ]θmax2, θmax1[.
        lambda_invalid_pulses: N; fault when ``lambda_invalid_count_i`` ≥ N.
        max_consecutive_overruns: K; fault after K overrunning ticks in a row.
        max_missing_frames: fault when this many stimulus-locked eEMG frames in a row
            missed the tick clock's watchdog.
        heartbeat_timeout_s: H; while armed, :meth:`SafetySupervisor.heartbeat` must be called
            at least every H seconds (remote scripts), else stimulation stops.
        angle_stale_ticks: fault after this many ticks without a newer angle sample.
        frozen_angle_ticks: see :data:`FROZEN_MIN_RATE_RAD_S`.
    """

    angle_range_rad: tuple[float, float]
    lambda_invalid_pulses: int = DEFAULT_LAMBDA_INVALID_PULSES
    max_consecutive_overruns: int = DEFAULT_MAX_CONSECUTIVE_OVERRUNS
    max_missing_frames: int = DEFAULT_MAX_MISSING_FRAMES
    heartbeat_timeout_s: float | None = None
    angle_stale_ticks: int = DEFAULT_ANGLE_STALE_TICKS
    frozen_angle_ticks: int | None = DEFAULT_FROZEN_ANGLE_TICKS

    def __post_init__(self) -> None:
        low, high = self.angle_range_rad
        if not (math.isfinite(low) and math.isfinite(high) and low < high):
            raise ParameterError("angle_range_rad", f"need finite low < high, got {low}, {high}")
        object.__setattr__(self, "angle_range_rad", (float(low), float(high)))
        for name in (
            "lambda_invalid_pulses",
            "max_consecutive_overruns",
            "max_missing_frames",
            "angle_stale_ticks",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ParameterError(name, f"must be an integer >= 1, got {value!r}")
        frozen = self.frozen_angle_ticks
        if frozen is not None and (isinstance(frozen, bool) or not isinstance(frozen, int)):
            raise ParameterError("frozen_angle_ticks", f"must be an integer or None: {frozen!r}")
        if frozen is not None and frozen < 1:
            raise ParameterError("frozen_angle_ticks", f"must be >= 1, got {frozen}")
        timeout = self.heartbeat_timeout_s
        if timeout is not None and not (math.isfinite(timeout) and timeout > 0.0):
            raise ParameterError("heartbeat_timeout_s", f"must be > 0 or None, got {timeout!r}")

    @classmethod
    def for_plant(
        cls,
        plant: PlantParameters,
        angle_range_rad: tuple[float, float] | None = None,
        *,
        clinician_range_rad: tuple[float, float] | None = None,
        **options: Any,
    ) -> SupervisorConfig:
        """A config whose safe range lies strictly inside the plant's ]θmax2, θmax1[, inside
        the clinician's range of motion ``clinician_range_rad`` (if set) and contains the rest
        angle :data:`REST_ANGLE_RAD`.

        Without ``angle_range_rad``, the range is the model's shrunk by
        :data:`DEFAULT_ANGLE_MARGIN_FRACTION`, intersected with the clinician's: a model can
        narrow the clinician's range, never widen it. A model whose derived range leaves out
        the rest angle is refused, naming the θmax whose end of the range does.
        """
        lower, upper = plant.theta_max2, plant.theta_max1
        if angle_range_rad is None:
            margin = DEFAULT_ANGLE_MARGIN_FRACTION * (upper - lower)
            low, high = lower + margin, upper - margin
            if not low < REST_ANGLE_RAD < high:
                raise ParameterError(
                    "theta_max2" if low >= REST_ANGLE_RAD else "theta_max1",
                    f"the safe range derived from this model, {low:.4g} .. {high:.4g} rad "
                    f"(]theta_max2, theta_max1[ = ]{lower:g}, {upper:g}[ shrunk by "
                    f"{DEFAULT_ANGLE_MARGIN_FRACTION:.0%} of its width), must contain the rest "
                    f"angle {REST_ANGLE_RAD:g} rad",
                )
            if clinician_range_rad is not None:
                low = max(low, clinician_range_rad[0])
                high = min(high, clinician_range_rad[1])
            angle_range_rad = (low, high)
        low, high = angle_range_rad
        if not lower < low < high < upper:
            raise ParameterError(
                "angle_range_rad",
                f"must lie strictly within the model's range {lower:g} .. {upper:g} rad, "
                f"got {low:g} .. {high:g}",
            )
        if clinician_range_rad is not None:
            least, most = clinician_range_rad
            if not least <= low < high <= most:
                raise ParameterError(
                    "angle_range_rad",
                    f"must lie within the clinician's range of motion {least:g} .. {most:g} rad "
                    f"(angle_min_rad .. angle_max_rad of the set-up), got {low:g} .. {high:g}",
                )
        if not low < REST_ANGLE_RAD < high:
            raise ParameterError(
                "angle_range_rad",
                f"must contain the rest angle {REST_ANGLE_RAD:g} rad, got {low:g} .. {high:g}",
            )
        return cls(angle_range_rad=angle_range_rad, **options)


class SafetySupervisor:
    """Arming, fault detection and latch, and the stop path (module docstring)."""

    def __init__(
        self,
        guard: StimulationGuard,
        stimulator: Stimulator,
        *,
        channels: tuple[int, ...],
        period_s: float,
        config: SupervisorConfig,
        now_s: Callable[[], float],
        events: EventLog | None = None,
        background_stop: bool = False,
    ) -> None:
        """``background_stop``: a fault's stop I/O on the stopper thread (wall clock), else
        inline (virtual clock: deterministic)."""
        self.guard = guard
        self.stimulator = stimulator
        self.channels = channels
        self.period_s = period_s
        self.config = config
        self.events = events if events is not None else EventLog()
        self._now_s = now_s
        self._lock = threading.Lock()
        self._state = SupervisorState.DISARMED
        self._faults: list[Fault] = []
        self._generation = 0
        self._stops = 0
        """Stops requested so far: an initialisation is good until the next one."""
        self._initialised_at_stops = -1
        self._init_lock = threading.Lock()
        self.stopper = StimulatorStopper(self._stop_stimulator, background=background_stop)
        self._shut_down = False
        self._tick = -1
        self._last_heartbeat_s = now_s()
        # Conditions of the tick being checked, and those present at the last check (edges).
        self._pending: dict[FaultKind, str] = {}
        self._active: frozenset[FaultKind] = frozenset()
        self._overrunning = False
        self._last_t = -math.inf
        self._stale_ticks = 0
        self._last_theta = math.nan
        self._frozen_ticks = 0
        self.last_errors: dict[str, str] = {}
        """The last error each device reported ("stimulator", "emg", "angle"), for health."""
        guard.disarm()

    # -- state ------------------------------------------------------------------------------

    @property
    def state(self) -> SupervisorState:
        return self._state

    @property
    def armed(self) -> bool:
        return self._state is SupervisorState.ARMED

    @property
    def faults(self) -> tuple[Fault, ...]:
        """The faults latched since the last arming (oldest first)."""
        with self._lock:
            return tuple(self._faults)

    @property
    def fault_code(self) -> float:
        """:data:`FAULT_CODES` of the first fault since arming (0.0: none)."""
        faults = self._faults
        return FAULT_CODES[faults[0].kind] if faults else 0.0

    @property
    def conditions(self) -> frozenset[FaultKind]:
        """Fault conditions present at the last check (they block arming)."""
        return self._active | ({FaultKind.OVERRUNS} if self._overrunning else frozenset())

    # -- any thread -------------------------------------------------------------------------

    def emergency_stop(self, source: str) -> None:
        """Stop now, from the caller's thread, ahead of every queue; then latch (§6.4)."""
        error: DeviceError | None = None
        try:
            self.stimulator.emergency_stop()
        except DeviceError as caught:
            error = caught
        self._latch(FaultKind.EMERGENCY_STOP, f"Emergency stop ({source}).", {"source": source})
        if error is not None:
            self._emit(EventKind.STOP_UNCONFIRMED, str(error), {"source": source})
        else:
            self._emit(EventKind.STIMULATOR_STOPPED, "Emergency stop sent.", {"source": source})

    def heartbeat(self) -> None:
        """A remote script is alive (see ``SupervisorConfig.heartbeat_timeout_s``)."""
        self._last_heartbeat_s = self._now_s()

    def shutdown(self, reason: str) -> None:
        """Stimulation off for good on this runtime (process or runtime shutdown, §6.5).

        It always latches; it is announced as a fault only when something was armed (a
        shutdown after a session ended normally is no alarm for the therapist's log).
        """
        self._shut_down = True
        self._latch(FaultKind.SHUTDOWN, reason, {}, announce=self.armed)
        self._stop_stimulator(reason)  # on this thread: the process may exit right after
        self.stopper.close()

    def prepare_arm(self, clinician: str) -> None:
        """Initialise the stimulator's channel list for an arming, on the caller's thread.

        Called before the :class:`~server.runtime.commands.Arm` command is submitted, so the
        device's initialisation (up to ``INIT_TIMEOUT_S``) never runs on a tick. A stop still
        being sent goes first. ArmRefused if the stimulator cannot be initialised.
        """
        self.stopper.wait_idle(INIT_TIMEOUT_S)
        with self._init_lock:
            stops = self._stops
            if self._initialised_at_stops == stops:
                return
            try:
                self.stimulator.init(list(self.channels), self.period_s, INIT_TIMEOUT_S)
            except DeviceError as error:
                self._refuse(f"The stimulator could not be initialised: {error}", clinician)
            self._initialised_at_stops = stops

    # -- the control thread, at tick boundaries -------------------------------------------

    def begin_tick(self, tick: int) -> None:
        """Start checking tick ``tick``: heartbeat and the stimulator's asynchronous events."""
        self._tick = tick
        self._pending = {}
        timeout = self.config.heartbeat_timeout_s
        if self.armed and timeout is not None:
            silent_s = self._now_s() - self._last_heartbeat_s
            if silent_s > timeout:
                self._fault(
                    FaultKind.HEARTBEAT_LOST,
                    f"No supervisor heartbeat for {silent_s:.3f} s (limit {timeout:g} s): "
                    "the remote controller is gone.",
                )
        for event in self.stimulator.events():
            self.last_errors["stimulator"] = event.message
            self._emit(
                EventKind.DEVICE_EVENT,
                event.message,
                {"device_kind": event.kind, "device_t_s": event.t_s},
            )
            # Every asynchronous stimulator report is an error report (devices.interfaces).
            self._fault(
                FaultKind.DEVICE_EVENT, f"Stimulator reported {event.kind}: {event.message}"
            )

    def angle_error(self, error: DeviceError) -> None:
        """The angle source's read failed this tick (a condition until a read succeeds)."""
        self._sensor_failed("angle", f"Angle read failed: {error}", error)

    def emg_read(self, error: DeviceError | None, *, streaming: bool) -> None:
        """How this tick's EMG amplifier did: None (its frames, or none due), ``DeviceTimeout``
        (no data) or another error (the link failed: a condition, like any sensor error).

        Disarmed no stimulus frame is due, so a timeout is no error; only an amplifier that is
        not ``streaming`` (its state is not READY) is a condition: arming needs a connected
        amplifier. Armed, a station's stimulus-locked frames are the tick clock's to count
        (:meth:`check_missing_frames`, from the second tick after the arming on); a timeout
        reported here is the read of an amplifier that answers every tick (no stimulus-locked
        frames), a sensor timeout like the angle's.
        """
        if error is not None and (self.armed or not isinstance(error, DeviceTimeout)):
            self._sensor_failed("emg", f"EMG read failed: {error}", error)
        elif not self.armed and not streaming:
            reason = error or DeviceTimeout("no data from the EMG amplifier")
            self._sensor_failed("emg", f"The EMG amplifier is not streaming: {reason}", reason)

    def check_record(self, record: Mapping[str, float], *, measured: bool) -> None:
        """Check the pipeline's record of this tick before its pulses are sent (§6.3).

        ``measured`` is False when the angle read failed (the record then holds the last
        valid angle, the staleness and freeze counters do not advance, and the read's error
        stands for the invalid angle).
        """
        config, pending = self.config, self._pending
        if record["angle_valid"] == 0.0:
            if measured:  # a failed read is the angle source's own error (angle_error)
                pending[FaultKind.ANGLE_INVALID] = "The angle sensor reports an invalid angle."
        else:
            theta = record["theta"]
            low, high = config.angle_range_rad
            if not low < theta < high:
                pending[FaultKind.ANGLE_OUT_OF_RANGE] = (
                    f"Angle {theta:.3f} rad outside the safe range {low:.3f} .. {high:.3f} rad."
                )
            if measured:
                self._check_stale_frozen(record["t"], theta, record["theta_dot"])
        n = config.lambda_invalid_pulses
        for muscle, field in _LAMBDA_INVALID_COUNT_FIELDS:
            count = record[field]
            if count >= n:
                pending[FaultKind.LAMBDA_INVALID] = (
                    f"No valid λ̂ (eEMG) of muscle {muscle} for {count:.0f} pulses (limit {n})."
                )
        if not pending and not self._active:
            return  # the usual tick: nothing present, nothing that was (no set work)
        present = frozenset(pending)
        for kind in present - self._active:
            self._fault(kind, pending[kind])
        self._active = present

    def send_permit(self) -> int | None:
        """The stop generation if this tick may send pulses, else None (latched or disarmed)."""
        generation = self._generation  # read before the state: see confirm_sent
        return generation if self._state is SupervisorState.ARMED else None

    def confirm_sent(self, permit: int) -> None:
        """After an update: a stop that raced it (another thread) is sent again."""
        if self._generation != permit:
            self._request_stop("a stop arrived while pulses were being sent")

    def stimulator_error(self, error: DeviceError) -> None:
        """The stimulator's update failed this tick."""
        self.last_errors["stimulator"] = str(error)
        timeout = isinstance(error, DeviceTimeout)
        kind = FaultKind.STIMULATOR_TIMEOUT if timeout else FaultKind.STIMULATOR_ERROR
        self._fault(kind, f"Stimulator update failed: {error}")

    def check_overruns(self, consecutive: int) -> None:
        """Fault after K overrunning ticks in a row (once per run of overruns)."""
        k = self.config.max_consecutive_overruns
        overrunning = consecutive >= k
        if overrunning and not self._overrunning:
            self._fault(FaultKind.OVERRUNS, f"{consecutive} control ticks in a row overran.")
        self._overrunning = overrunning

    def check_missing_frames(self, consecutive: int) -> None:
        """Fault when the tick clock's watchdog counted N stimulus-locked frames missing in a
        row (once per run of them: the fault stops stimulation, and with it the frames)."""
        n = self.config.max_missing_frames
        if consecutive == n:
            self._fault(
                FaultKind.FRAMES_MISSING,
                f"No stimulus-locked eEMG frame for {consecutive} pulses in a row (limit {n}): "
                "check the EMG amplifier and its trigger cable from the stimulator.",
            )

    def runtime_error(self, error: BaseException) -> None:
        """The tick itself failed (a bug): latch and stop."""
        self._fault(FaultKind.RUNTIME_ERROR, f"The control tick failed: {error!r}")

    def arm(self, clinician: str) -> None:
        """Arm stimulation for ``clinician`` (§6.1): from zero, refused while a fault persists."""
        if not isinstance(clinician, str) or not clinician.strip():
            self._refuse("Arming needs the name of the clinician who arms.", clinician)
        conditions = self.conditions
        if conditions:
            names = ", ".join(sorted(conditions))
            self._refuse(f"Fault conditions still present: {names}. Fix them first.", clinician)
        if self._shut_down:
            self._refuse("The runtime has shut down.", clinician)
        with self._lock:
            if self._initialised_at_stops != self._stops:
                self._refuse(
                    "The stimulator is not initialised (it was stopped since): arm again.",
                    clinician,
                )
            cleared = [fault.kind.value for fault in self._faults]
            self._faults = []
            self.guard.arm()
            self._state = SupervisorState.ARMED
        self._last_heartbeat_s = self._now_s()
        self._emit(
            EventKind.ARMED,
            f"Stimulation armed by {clinician}; it starts at zero.",
            {"clinician": clinician, "cleared_faults": cleared, "limits": self._limits_data()},
        )

    def disarm(self, reason: str, by: str | None = None) -> None:
        """A normal stop: no pulse from now on, stimulator stopped; a latched fault stays."""
        with self._lock:
            self.guard.disarm()
            if self._state is SupervisorState.ARMED:
                self._state = SupervisorState.DISARMED
            self._generation += 1
        self._emit(EventKind.DISARMED, f"Stimulation disarmed: {reason}", {"by": by})
        self._request_stop(reason)

    def set_limits(
        self, channels: Mapping[int, ChannelLimits], clinician: str, *, confirm_raise: bool = False
    ) -> None:
        """Replace the clinician limits; raising any while armed needs ``confirm_raise``."""
        if set(channels) != set(self.guard.channels):
            message = f"limits must cover exactly the channels {sorted(self.guard.channels)}"
            self._emit(EventKind.LIMITS_REFUSED, message, {"clinician": clinician})
            raise LimitsRefused(message)
        for channel, new_limits in channels.items():
            problem = why_limits_never_stimulate(self.guard.device, new_limits)
            if problem is not None:
                message = f"channel {channel}: {problem}"
                self._emit(EventKind.LIMITS_REFUSED, message, {"clinician": clinician})
                raise LimitsRefused(message)
        raised = [
            channel
            for channel, new in channels.items()
            if any(
                getattr(new, f.name) > getattr(self.guard.channels[channel], f.name)
                for f in fields(new)
            )
        ]
        if raised and self.armed and not confirm_raise:
            message = f"raising limits of channels {raised} while armed needs a confirmation"
            self._emit(EventKind.LIMITS_REFUSED, message, {"clinician": clinician})
            raise LimitsRefused(message)
        old = self._limits_data()
        self.guard.channels = dict(channels)
        self._emit(
            EventKind.LIMITS_CHANGED,
            f"Clinician limits changed by {clinician}.",
            {"clinician": clinician, "old": old, "new": self._limits_data(), "raised": raised},
        )

    # -- internals --------------------------------------------------------------------------

    def _check_stale_frozen(self, t: float, theta: float, theta_dot: float) -> None:
        config, pending = self.config, self._pending
        self._stale_ticks = self._stale_ticks + 1 if t <= self._last_t else 0
        self._last_t = max(t, self._last_t)
        if self._stale_ticks >= config.angle_stale_ticks:
            pending[FaultKind.ANGLE_STALE] = (
                f"No new angle sample for {self._stale_ticks} ticks: the sensor is stale."
            )
        moving = abs(theta_dot) >= FROZEN_MIN_RATE_RAD_S
        self._frozen_ticks = self._frozen_ticks + 1 if moving and theta == self._last_theta else 0
        self._last_theta = theta
        frozen = config.frozen_angle_ticks
        if frozen is not None and self._frozen_ticks >= frozen:
            pending[FaultKind.ANGLE_FROZEN] = (
                f"The angle has not changed for {self._frozen_ticks} ticks although its "
                f"sensor reports {theta_dot:.2f} rad/s: the sensor is frozen."
            )

    def _sensor_failed(self, device: str, message: str, error: DeviceError) -> None:
        """``device``'s read failed this tick: its own last error, and a pending condition
        (both sensors' messages when both failed alike)."""
        self.last_errors[device] = str(error)
        kind = (
            FaultKind.SENSOR_TIMEOUT if isinstance(error, DeviceTimeout) else FaultKind.SENSOR_ERROR
        )
        pending = self._pending
        pending[kind] = f"{pending[kind]}; {message}" if kind in pending else message

    def _fault(self, kind: FaultKind, message: str) -> None:
        """Latch ``kind`` and stop the stimulator (control thread)."""
        self._latch(kind, message, {})
        # Always: a stop costs nothing when idle, and "idle" is the host's belief, not the device's.
        self._request_stop(message)

    def _latch(
        self, kind: FaultKind, message: str, data: Mapping[str, Any], *, announce: bool = True
    ) -> None:
        """FAULTED, guard off, stop generation bumped, event (unless ``announce`` is False)."""
        now = self._now_s()
        with self._lock:
            was_armed = self._state is SupervisorState.ARMED
            self.guard.disarm()
            self._state = SupervisorState.FAULTED
            self._faults.append(Fault(kind, message, now, self._tick))
            self._generation += 1
            self._stops += 1
        if announce:
            self._emit(
                EventKind.FAULT, message, {"fault": kind.value, "was_armed": was_armed, **data}
            )

    def _request_stop(self, reason: str) -> None:
        """The stimulator's stop, handed to the stopper (the latch already holds)."""
        with self._lock:
            self._stops += 1  # a stopped ScienceMode session needs init to resume
        self.stopper.request(reason)

    def _stop_stimulator(self, reason: str) -> None:
        """Stop, falling back to the emergency stop; an unconfirmed stop is an event."""
        try:
            self.stimulator.stop(STOP_TIMEOUT_S)
        except DeviceError as stop_error:
            try:
                self.stimulator.emergency_stop()
            except DeviceError as error:
                self._emit(
                    EventKind.STOP_UNCONFIRMED,
                    f"Stop not confirmed ({stop_error}; {error}).",
                    {"reason": reason},
                )
                return
        self._emit(EventKind.STIMULATOR_STOPPED, f"Stimulator stopped: {reason}", {})

    def _refuse(self, message: str, clinician: object) -> None:
        self._emit(EventKind.ARM_REFUSED, message, {"clinician": str(clinician)})
        raise ArmRefused(message)

    def _limits_data(self) -> dict[str, Any]:
        return {str(channel): asdict(limits) for channel, limits in self.guard.channels.items()}

    def _emit(self, kind: EventKind, message: str, data: Mapping[str, Any]) -> None:
        self.events.emit(self._now_s(), kind, message, data, tick=self._tick)
