"""The control runtime: ticks of the station on a dedicated thread, or on a virtual clock.

A small scheduler over :class:`~server.runtime.tick.StationTick` (docs/architecture.md). Each tick,
at its absolute deadline (``t_next += period``, never ``sleep(period)``), or, while stimulating
on a station with stimulus-locked eEMG, when the frame of the last pulse arrives
(:mod:`server.runtime.tick_source`):

1. ``supervisor.begin_tick``: heartbeat and the stimulator's asynchronous events; the frame
   watchdog's count of missing frames (N in a row is a fault);
2. apply the queued commands (:mod:`server.runtime.commands`), in order, and the values of
   finished fits (:mod:`server.runtime.fits`): only here; then, while armed, pause and disarm
   if the recording stalled (:meth:`ControlRuntime.watch_recording`);
3. measure: the stimulus-locked frames the tick began with (none while not stimulating), or
   on a station without them the EMG amplifier's read, then the angle source; each failed
   read is reported to the supervisor as that source's own and leaves only its part of the
   measurement invalid (the pipeline holds);
   the sensor reads and the stimulator update of step 6 share one device budget from the
   tick's deadline (:data:`~server.runtime.tick.DEVICE_BUDGET_NS`);
4. ``ControlPipeline.step`` with the setpoints of the protocol (or the manual ones, or a live
   hold reached along the nominal response: ``control_core.reference_shaping``); a fit
   request it issued goes to the fit worker, never computed here; a calibration or tuning
   result it applied is an event (``RESULTS_APPLIED``), so the session layer stores it at
   once, not at the session's end;
5. ``supervisor.check_record``: invalid/stale/frozen angle, out of range, λ̂ invalid N pulses;
   a fault found here already zeroes *this* tick's pulses;
6. guard and stimulator (``StationTick.actuate``; nothing is sent while not armed);
7. timing: an overrun (the tick ended after the next deadline) is counted and the schedule
   skips to the next free slot, keeping its phase; K in a row is a fault;
8. the record (:data:`RUNTIME_RECORD_FIELDS`) goes into the preallocated
   :class:`~server.runtime.ring_buffer.RingBuffer`; statistics are updated. The raw eEMG
   frames of step 3 (if the amplifier delivers any) were copied into the preallocated
   :class:`~server.runtime.emg_ring.EmgRing` right after the measurement.

Executors: :meth:`ControlRuntime.start` runs the ticks on a dedicated thread with the wall
clock, with the mitigations of docs/decisions.md for a thread in a busy process:
``sys.setswitchinterval`` (0.5 ms) while running, ``gc.freeze()`` at start,
SCHED_FIFO on the control thread where permitted (whether it was granted is reported). With
a :class:`~server.runtime.clock.VirtualClock`, :meth:`run_ticks` / :meth:`run_until_done` run
the same ticks synchronously, as fast as possible and deterministically.

The control thread touches only the device interfaces, the pipeline, the guard, the ring
buffer, the statistics and the event log: no database, viser or socket (docs/architecture.md). No
globals: everything lives in the instance, so the runtime can move into its own process.
"""

from __future__ import annotations

import gc
import math
import queue
import sys
import threading
from collections.abc import Callable, Mapping
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

from control_core.errors import ParameterError
from control_core.joint_angle import design_angle_controller
from control_core.pipeline import PipelineConfig, PipelinePhase, PipelineResults, Setpoints
from control_core.protocol import Protocol, ProtocolPlayer
from control_core.reference_shaping import SetpointOverride
from control_core.signals import SAMPLE_PERIOD_S
from devices.interfaces import DeviceError, DeviceState
from devices.realtime import request_fifo
from server.runtime.clock import Clock, MonotonicClock
from server.runtime.commands import (
    Arm,
    Command,
    Disarm,
    HoldSetpoints,
    LoadProtocol,
    Pause,
    Reconfigure,
    Resume,
    ReturnToProtocol,
    SetLimits,
    SetSetpoints,
)
from server.runtime.emg_ring import DEFAULT_EMG_RING_CAPACITY, EmgRing
from server.runtime.fits import FitWorker
from server.runtime.ring_buffer import RingBuffer
from server.runtime.tick import TICK_FIELDS, StationTick
from server.runtime.tick_source import TickClock, TickStart
from server.runtime.timing import TimingStatistics
from server.safety.events import EventKind, EventLog
from server.safety.limits import ChannelLimits
from server.safety.supervisor import ArmRefused, SafetySupervisor

RUNTIME_FIELDS = (
    "wake_s",
    "lateness_s",
    "compute_s",
    "command_latency_s",
    "overrun",
    "armed",
    "fault",
    "paused",
)
"""Per tick: the wake-up time on the runtime's clock, how late it was for its deadline, the
work's duration, the command latency (from the tick's deadline to the return of its stimulator
update, or of the guard when nothing is sent; NaN when the update failed), the periods skipped
after it (0 = none), whether stimulation was armed when it sent, the supervisor's fault code
(:data:`~server.safety.supervisor.FAULT_CODES`, 0 = none) and whether the protocol was
paused."""

RUNTIME_RECORD_FIELDS = TICK_FIELDS + RUNTIME_FIELDS
"""The ring buffer's schema: one schema for recorder, live view and UI."""

DEFAULT_RING_CAPACITY = 8192
"""Ticks the ring holds: ≈ 4.9 min at 36 ms, far beyond the recorder's ≥ 1 Hz reads."""

SWITCH_INTERVAL_S = 0.0005
"""GIL switch interval while running (docs/decisions.md): in a busy process p99 9.3 ms was
measured at 0.5 ms against 42 ms at the default 5 ms."""

FIFO_PRIORITY = 50
"""SCHED_FIFO priority of the control thread (docs/decisions.md)."""

JOIN_TIMEOUT_S = 1.0
"""Bound on joining the control thread in :meth:`ControlRuntime.stop` (it wakes every period;
a device call may hold it for its own timeout)."""

REST = Setpoints()
"""Setpoints while paused or without a protocol: the pipeline ramps stimulation down."""


RECORDING_RAMP_DOWN_S = 2.0
"""The longest a stalled recording's pause ramps stimulation down before it disarms: the
pipeline's rest ramp takes 1.8 s from full recruitment (0.02 of v per tick)."""


class CommandRefused(Exception):
    """A command the runtime's state refuses at its tick boundary (nothing changed): manual
    setpoints while no angle control runs, a reconfiguration of a configuration that changed
    since it was read."""


@dataclass(frozen=True, slots=True)
class RuntimeOptions:
    """How the runtime runs (not what it controls).

    Attributes:
        period_s: Ta; the paper's 36 ms.
        ring_capacity: rows of the ring buffer.
        emg_ring_capacity: rows (ticks) of the raw eEMG ring.
        fifo_priority: SCHED_FIFO priority of the control thread; None = do not ask.
        switch_interval_s: ``sys.setswitchinterval`` while running; None = leave it.
        freeze_gc: ``gc.freeze()`` at :meth:`ControlRuntime.start`.
    """

    period_s: float = SAMPLE_PERIOD_S
    ring_capacity: int = DEFAULT_RING_CAPACITY
    emg_ring_capacity: int = DEFAULT_EMG_RING_CAPACITY
    fifo_priority: int | None = FIFO_PRIORITY
    switch_interval_s: float | None = SWITCH_INTERVAL_S
    freeze_gc: bool = True


@dataclass(frozen=True, slots=True)
class AppliedResults:
    """The pipeline right after a calibration or tuning result was applied (immutable
    snapshots: what the session layer stores for that phase, whatever ran since)."""

    tick: int
    muscle: int
    procedure: str
    config: PipelineConfig
    results: PipelineResults


class ControlRuntime:
    """Runs :class:`StationTick` ticks under the :class:`SafetySupervisor` (module docstring)."""

    def __init__(
        self,
        tick: StationTick,
        supervisor: SafetySupervisor,
        *,
        clock: Clock | None = None,
        options: RuntimeOptions | None = None,
    ) -> None:
        self.tick = tick
        self.supervisor = supervisor
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        self.options = options or RuntimeOptions()
        self.period_ns = round(self.options.period_s * 1e9)
        devices = tick.devices
        self.tick_clock = TickClock(
            self.clock, self.period_ns, devices.emg if devices.stimulus_locked_emg else None
        )
        """When each tick starts: the timer, or the stimulus-locked frames while stimulating."""
        self.ring = RingBuffer(RUNTIME_RECORD_FIELDS, self.options.ring_capacity)
        self.emg_ring = EmgRing(self.options.emg_ring_capacity)
        """The raw eEMG frames of every tick once the amplifier delivered one (row i = tick
        ``emg_ring.first_tick + i``); stays empty for a feature-level amplifier."""
        self.statistics = TimingStatistics(self.options.period_s)
        self.sched_fifo: bool | None = None
        """Whether SCHED_FIFO was granted to the control thread (None: not started)."""
        self.error: BaseException | None = None
        """What ended the control thread, if a failure did."""
        self._commands: queue.SimpleQueue[tuple[Command, Future[None]]] = queue.SimpleQueue()
        self.fits = FitWorker(virtual=self.clock.virtual)
        self.applied_results: list[AppliedResults] = []
        """Every result application, in order (the ``index`` of its RESULTS_APPLIED event)."""
        self._player: ProtocolPlayer | None = None
        self.protocol_failure: str | None = None
        """Why the last protocol failed (None: it completed, or none ended yet)."""
        self._manual = REST
        parameters = tick.pipeline.config.parameters
        self._override = SetpointOverride(
            design_angle_controller(parameters.plant, parameters.controller)
        )
        """Live manual setpoints over the protocol (:class:`HoldSetpoints`)."""
        self._paused = False
        self._last_record: dict[str, float] | None = None
        self._ticks = 0
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._old_switch_interval: float | None = None
        self._recording_watch: tuple[Callable[[], float | None], float] | None = None
        self._stall_ramp_end_ns: int | None = None
        """While a stalled recording's pause ramps stimulation down: when it disarms at the
        latest."""

    # -- events and status (any thread) ---------------------------------------------------

    @property
    def events(self) -> EventLog:
        """The supervisor's event log (drain it, or subscribe a non-blocking callback)."""
        return self.supervisor.events

    @property
    def running(self) -> bool:
        """True while the control thread runs."""
        return self._thread is not None and self._thread.is_alive()

    @property
    def protocol_active(self) -> bool:
        """True while a protocol is loaded and not finished."""
        return self._player is not None

    @property
    def ticks(self) -> int:
        return self._ticks

    def device_status(self) -> dict[str, Any]:
        """Per device: its state and last error, plus the supervisor (health RuntimeStatus)."""
        devices = self.tick.devices
        errors = self.supervisor.last_errors
        supervisor = self.supervisor
        return {
            "stimulator": {
                "state": devices.stimulator.state.value,
                "last_error": errors.get("stimulator"),
            },
            "emg": {"state": devices.emg.state.value, "last_error": errors.get("emg")},
            "angle": {"state": devices.angle.state.value, "last_error": errors.get("angle")},
            "supervisor": {
                "state": supervisor.state.value,
                "faults": [fault.kind.value for fault in supervisor.faults],
                "conditions": sorted(supervisor.conditions),
            },
            "runtime": {
                "running": self.running,
                "error": None if self.error is None else repr(self.error),
            },
        }

    def timing_statistics(self) -> dict[str, float]:
        """Lateness/compute percentiles, overrun counts, and the mitigations in effect."""
        statistics = self.statistics.snapshot()
        statistics["sched_fifo"] = float(bool(self.sched_fifo))
        statistics["switch_interval_s"] = sys.getswitchinterval()
        return statistics

    # -- commands (any thread) ---------------------------------------------------------------

    def submit(self, command: Command) -> Future[None]:
        """Queue ``command`` for the next tick boundary; the future completes when applied
        (with the exception, e.g. ``ArmRefused``, when it was refused)."""
        future: Future[None] = Future()
        self._commands.put((command, future))
        return future

    def arm(self, clinician: str) -> Future[None]:
        """Initialise the stimulator on this thread (not the tick's), then queue the arming;
        the future fails with ``ArmRefused`` if the initialisation failed."""
        try:
            self.supervisor.prepare_arm(clinician)
        except ArmRefused as refused:
            future: Future[None] = Future()
            future.set_exception(refused)
            return future
        return self.submit(Arm(clinician))

    def disarm(self, reason: str, by: str | None = None) -> Future[None]:
        return self.submit(Disarm(reason, by))

    def set_setpoints(self, setpoints: Setpoints) -> Future[None]:
        return self.submit(SetSetpoints(setpoints))

    def hold_setpoints(self, theta_ref: float | None, Tcc_d: float | None) -> Future[None]:
        return self.submit(HoldSetpoints(theta_ref, Tcc_d))

    def return_to_protocol(self) -> Future[None]:
        return self.submit(ReturnToProtocol())

    @property
    def setpoint_override(self) -> SetpointOverride:
        """The live manual setpoints (read-only outside the control thread)."""
        return self._override

    def load_protocol(self, protocol: Protocol) -> Future[None]:
        return self.submit(LoadProtocol(protocol))

    def pause(self) -> Future[None]:
        return self.submit(Pause())

    def resume(self) -> Future[None]:
        return self.submit(Resume())

    def reconfigure(
        self, config: PipelineConfig, *, based_on: PipelineConfig | None = None
    ) -> Future[None]:
        return self.submit(Reconfigure(config, based_on))

    def set_limits(
        self, channels: Mapping[int, ChannelLimits], clinician: str, *, confirm_raise: bool = False
    ) -> Future[None]:
        return self.submit(SetLimits(channels, clinician, confirm_raise))

    def emergency_stop(self, source: str) -> None:
        """Stop stimulation now from this thread, ahead of every queue, and latch (§6.4)."""
        self.supervisor.emergency_stop(source)

    def heartbeat(self) -> None:
        """A remote script is alive (supervisor heartbeat, if configured)."""
        self.supervisor.heartbeat()

    def watch_recording(
        self, unrecorded_since_s: Callable[[], float | None], grace_s: float
    ) -> None:
        """Pause, ramp down and disarm at the first tick boundary, while armed, at which
        ``unrecorded_since_s()`` (None: recording works; else a time on this runtime's clock)
        lies ``grace_s`` or more in the past: no stimulation goes on unrecorded. ``Pause``
        ramps the pipeline's stimulation down at its transition slew (from full recruitment in
        50 ticks, 1.8 s); ``Disarm`` follows at the first tick whose last pulses were zero, and
        at the latest :data:`RECORDING_RAMP_DOWN_S` after the pause. Set before arming."""
        self._recording_watch = (unrecorded_since_s, grace_s)

    # -- executors ---------------------------------------------------------------------------

    def start(self) -> None:
        """Run the ticks on a dedicated thread with the wall clock (module docstring)."""
        if self.clock.virtual:
            raise RuntimeError("a virtual clock runs synchronously: use run_ticks/run_until_done")
        if self._thread is not None:
            raise RuntimeError("the runtime was started already (a stopped runtime stays stopped)")
        options = self.options
        if options.switch_interval_s is not None:
            self._old_switch_interval = sys.getswitchinterval()
            sys.setswitchinterval(options.switch_interval_s)
        if options.freeze_gc:
            # What exists now into the permanent generation: later collections skip it. No
            # full collection here: it holds the GIL for all of it (~25 ms of CPU time on the
            # server's heap, ~1 s of wall time on a loaded 2-CPU host) while the station's
            # devices are connected, and their threads would miss the devices' watchdogs.
            # The station collects once before it connects them (Station.from_config).
            gc.freeze()
        started = threading.Event()
        self._thread = threading.Thread(
            target=self._run_thread, args=(started,), name="fes-control", daemon=True
        )
        self._thread.start()
        started.wait(JOIN_TIMEOUT_S)
        self._emit(
            EventKind.RUNTIME_STARTED,
            "Control runtime started.",
            {
                "period_s": options.period_s,
                "sched_fifo": self.sched_fifo,
                "switch_interval_s": sys.getswitchinterval(),
            },
        )

    def stop(self, reason: str = "the control runtime stopped") -> None:
        """Stop stimulation (at once, from this thread), then end the control thread.

        Safe to call on every exit path and more than once; the owner wires it to atexit and
        signal handlers (docs/safety.md).
        """
        self.supervisor.shutdown(reason)
        self._stopping.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(JOIN_TIMEOUT_S)
        if self._old_switch_interval is not None:
            sys.setswitchinterval(self._old_switch_interval)
            self._old_switch_interval = None
        self._fail_pending("the runtime stopped")
        self.fits.close()
        self._emit(EventKind.RUNTIME_STOPPED, f"Control runtime stopped: {reason}", {})

    def run_ticks(self, n: int) -> int:
        """Run ``n`` ticks on this thread (virtual clock: as fast as possible); returns n."""
        self._require_synchronous()
        for _ in range(n):
            self._guarded_cycle(stop_at_protocol_end=False)
        return n

    def run_until_done(self, max_ticks: int | None = None) -> int:
        """Run ticks until the protocol ends (or ``max_ticks``); returns the ticks run.

        Queued commands apply first, so a protocol loaded just before counts; without a
        protocol nothing runs.
        """
        self._require_synchronous()
        done = 0
        while max_ticks is None or done < max_ticks:
            if not self._guarded_cycle(stop_at_protocol_end=True):
                break
            done += 1
        return done

    # -- the tick ----------------------------------------------------------------------------

    def _require_synchronous(self) -> None:
        if self.running:
            raise RuntimeError("the control thread is running: it owns the ticks")

    def _run_thread(self, started: threading.Event) -> None:
        priority = self.options.fifo_priority
        self.sched_fifo = priority is not None and request_fifo(priority)
        started.set()
        try:
            while not self._stopping.is_set():
                self._guarded_cycle(stop_at_protocol_end=False)
        except BaseException as error:  # latched by _guarded_cycle; reported
            self.error = error

    def _guarded_cycle(self, *, stop_at_protocol_end: bool) -> bool:
        """:meth:`_cycle`; any failure in it latches stimulation off before it propagates."""
        try:
            return self._cycle(stop_at_protocol_end=stop_at_protocol_end)
        except BaseException as error:
            self.supervisor.runtime_error(error)
            raise

    def _cycle(self, *, stop_at_protocol_end: bool) -> bool:
        """Wait for the tick's start, run one tick; False if the protocol ended instead."""
        clock, supervisor, tick_clock = self.clock, self.supervisor, self.tick_clock
        stimulating = supervisor.armed and (
            self.tick.devices.stimulator.state is DeviceState.STIMULATING
        )
        start = tick_clock.next_tick(stimulating)
        deadline = start.deadline_ns
        wake = clock.now_ns()
        supervisor.begin_tick(self._ticks)
        supervisor.check_missing_frames(start.missing_frames)
        self._apply_commands()
        self._check_recording(wake)
        if self.fits.busy:
            self._apply_fits()
        setpoints = self._next_setpoints()
        if stop_at_protocol_end and self._player is None:
            tick_clock.end_tick(start, deadline)  # the slot passes without a tick
            return False
        if setpoints is None:
            setpoints = REST
        record = self._tick_body(setpoints, start)
        end = clock.now_ns()
        # An overrun skips the timer to the next free slot, keeping the phase.
        missed = tick_clock.end_tick(start, end)
        lateness_s = (wake - deadline) / 1e9
        compute_s = (end - wake) / 1e9
        self.statistics.add(lateness_s, compute_s, missed)
        supervisor.check_overruns(self.statistics.consecutive_overruns)
        record["wake_s"] = wake / 1e9
        record["lateness_s"] = lateness_s
        record["compute_s"] = compute_s
        record["overrun"] = float(missed)
        record["fault"] = supervisor.fault_code
        record["paused"] = 1.0 if self._paused else 0.0
        self.ring.append(record)
        self._last_record = record
        self._ticks += 1
        return True

    def _tick_body(self, setpoints: Setpoints, start: TickStart) -> dict[str, float]:
        """Measure, compute, check, actuate (module docstring, steps 3-6), the device calls
        within one budget from the tick's deadline."""
        tick, supervisor = self.tick, self.supervisor
        budget_end = tick.budget_end_ns(start.deadline_ns)
        readings = tick.read_sensors(budget_end, start.frames)
        supervisor.emg_read(
            start.error or readings.emg_error,
            streaming=tick.devices.emg.state is DeviceState.READY,
        )
        if readings.angle_error is not None:
            supervisor.angle_error(readings.angle_error)
        measurement = readings.measurement
        self.emg_ring.append_frames(self._ticks, measurement.emg_frames)  # one copy, no alloc
        pipeline = tick.pipeline
        result = pipeline.step(measurement, setpoints)
        request = pipeline.take_fit_request()
        if request is not None:
            self.fits.submit(request, self._ticks)
        for muscle, procedure in pipeline.take_applied_results():
            index = len(self.applied_results)
            self.applied_results.append(
                AppliedResults(self._ticks, muscle, procedure, pipeline.config, pipeline.results)
            )
            self._emit(
                EventKind.RESULTS_APPLIED,
                f"The {procedure.replace('_', ' ')} result of muscle {muscle} is applied.",
                {"muscle": muscle, "procedure": procedure, "index": index},
            )
        supervisor.check_record(result.record, measured=readings.angle_error is None)
        permit = supervisor.send_permit()
        result.record["armed"] = 0.0 if permit is None else 1.0
        try:
            record = tick.actuate(result, budget_end_ns=budget_end, send=permit is not None)
        except DeviceError as error:
            result.record["command_latency_s"] = math.nan
            supervisor.stimulator_error(error)
            return result.record
        record["command_latency_s"] = (self.clock.now_ns() - start.deadline_ns) / 1e9
        if permit is not None:
            supervisor.confirm_sent(permit)
        return record

    def _next_setpoints(self) -> Setpoints | None:
        """This tick's setpoints; None when the protocol just ended (then disarmed)."""
        if self._paused:
            return REST
        override = self._override
        if override.holding:  # the protocol waits where it is
            return override.step(None)
        player = self._player
        if player is None:
            return override.step(self._manual)
        setpoints = override.step(player.step(self._last_record))
        if setpoints is None:
            self._player = None
            failure = self.protocol_failure = player.failure
            self._emit(
                EventKind.PROTOCOL_ENDED,
                "The protocol ended." if failure is None else f"The protocol failed: {failure}",
                {"failure": failure},
            )
            self._manual = REST
            self.supervisor.disarm("the protocol ended")
        return setpoints

    def _apply_fits(self) -> None:
        """Hand the finished fits back to the pipeline (a failed fit raises here: a bug,
        latched as a runtime error like any other failure of the tick)."""
        pipeline = self.tick.pipeline
        for request, future in self.fits.ready(self._ticks):
            pipeline.complete_fit(request, future.result())

    def _apply_commands(self) -> None:
        if self._commands.empty():  # the usual tick: no exception raised and caught
            return
        while True:
            try:
                command, future = self._commands.get_nowait()
            except queue.Empty:
                return
            if not future.set_running_or_notify_cancel():
                continue
            try:
                self._apply(command)
            except Exception as error:  # handed to the caller via the future
                future.set_exception(error)
            else:
                future.set_result(None)

    def _apply(self, command: Command) -> None:
        supervisor = self.supervisor
        match command:
            case Arm(clinician):
                supervisor.arm(clinician)
            case Disarm(reason, by):
                supervisor.disarm(reason, by)
            case SetSetpoints(setpoints):
                if self._player is not None:
                    self._player = None
                    self._emit(
                        EventKind.SETPOINTS_MANUAL, "Protocol replaced by manual setpoints.", {}
                    )
                self._manual = setpoints
            case HoldSetpoints(theta_ref, Tcc_d):
                self._hold(theta_ref, Tcc_d)
            case ReturnToProtocol():
                if self._override.holding:
                    self._override.release()
                    self._emit(
                        EventKind.SETPOINTS_PROTOCOL,
                        "Manual setpoints released: the protocol continues.",
                        {},
                    )
            case LoadProtocol(protocol):
                self._player = ProtocolPlayer(protocol)
                self._emit(
                    EventKind.PROTOCOL_LOADED,
                    f"Protocol of {len(protocol.phases)} phases loaded.",
                    {"phases": [phase.kind.value for phase in protocol.phases]},
                )
            case Pause():
                self._paused = True
                self._emit(EventKind.PAUSED, "Paused: the pipeline rests.", {})
            case Resume():
                self._paused = False
                self._emit(EventKind.RESUMED, "Resumed.", {})
            case Reconfigure(config, based_on):
                pipeline = self.tick.pipeline
                if based_on is not None and pipeline.config is not based_on:
                    raise CommandRefused(
                        "the pipeline's configuration changed since it was read (a "
                        "calibration or tuning result was applied): read it again"
                    )
                pipeline.reconfigure(config)
                self._emit(
                    EventKind.PARAMETERS_CHANGED, "Pipeline reconfigured.", {"config": repr(config)}
                )
            case SetLimits(channels, clinician, confirm_raise):
                supervisor.set_limits(channels, clinician, confirm_raise=confirm_raise)

    def _hold(self, theta_ref: float | None, Tcc_d: float | None) -> None:
        """Apply :class:`HoldSetpoints`: only over a running angle control, the target
        strictly inside the safe angle range (checked here, at the tick boundary, where the
        state cannot change under the check; a refusal changes nothing)."""
        override = self._override
        phase = self.tick.pipeline.phase
        if not override.holding and (self._paused or phase is not PipelinePhase.ANGLE_CONTROL):
            state = "paused" if self._paused else f"in {phase.value}"
            raise CommandRefused(
                f"manual setpoints need a running angle control; the pipeline is {state}"
            )
        low, high = self.supervisor.config.angle_range_rad
        if theta_ref is not None and not low < theta_ref < high:
            raise ParameterError(
                "theta_ref_rad",
                f"must lie strictly within the safe angle range {low:g} .. {high:g} rad, "
                f"got {theta_ref:g}",
            )
        override.hold(theta_ref, Tcc_d)
        self._emit(
            EventKind.SETPOINTS_MANUAL,
            "Manual setpoints: the protocol waits.",
            {"theta_ref_rad": override.theta_target, "Tcc_d": override.Tcc_target},
        )

    def _check_recording(self, wake_ns: int) -> None:
        """See :meth:`watch_recording`; after the commands, so a fresh arming is checked too."""
        watch = self._recording_watch
        if watch is None or not self.supervisor.armed:
            self._stall_ramp_end_ns = None
            return
        if self._stall_ramp_end_ns is not None:  # ramping down: disarm once it is done
            if self._last_pulses_zero() or wake_ns >= self._stall_ramp_end_ns:
                self._stall_ramp_end_ns = None
                self._apply(Disarm("the recording stalled"))
            return
        unrecorded_since_s, grace_s = watch
        since_s = unrecorded_since_s()
        if since_s is None or wake_ns / 1e9 - since_s < grace_s:
            return
        unrecorded_s = wake_ns / 1e9 - since_s
        self._emit(
            EventKind.RECORDING_STALLED,
            f"Nothing recorded for {unrecorded_s:.1f} s (grace {grace_s:g} s): "
            "stimulation ramps down and pauses until the recording works and a clinician "
            "resumes.",
            {"unrecorded_s": unrecorded_s, "grace_s": grace_s},
        )
        self._apply(Pause())
        if self._last_pulses_zero():  # nothing to ramp down (e.g. a fresh arming)
            self._apply(Disarm("the recording stalled"))
        else:
            self._stall_ramp_end_ns = wake_ns + round(RECORDING_RAMP_DOWN_S * 1e9)

    def _last_pulses_zero(self) -> bool:
        """Whether the last tick sent nothing on either channel."""
        last = self._last_record
        return last is None or (
            last["stim_pulse_width_us1"] == 0.0 and last["stim_pulse_width_us2"] == 0.0
        )

    def _fail_pending(self, reason: str) -> None:
        """Commands nobody will apply any more fail instead of waiting forever."""
        while True:
            try:
                _, future = self._commands.get_nowait()
            except queue.Empty:
                return
            if future.set_running_or_notify_cancel():
                future.set_exception(RuntimeError(reason))

    def _emit(self, kind: EventKind, message: str, data: Mapping[str, Any]) -> None:
        self.events.emit(self.clock.now_ns() / 1e9, kind, message, data, tick=self._ticks)
