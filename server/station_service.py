"""The station of this server: its devices, and the control runtime of the session it runs.

docs/architecture.md: one station, one set of devices, at most one runtime ticking them. A
:class:`Station` builds a new :class:`~server.runtime.runtime.ControlRuntime` for each session
(:func:`~server.runtime.assembly.assemble_runtime`, the assembly headless runs and
``simulate session`` use too) from a :class:`~server.runtime.assembly.RuntimePlan` (the
session's model, calibrations, clinician limits and safe angle range, all fixed at
construction, so nothing can change them mid-session by accident),
and keeps the last one after it stopped, so that the health check, the live view and the
clinician UI still show its timing and its final ticks. It knows nothing of the database: the
session layer (:mod:`server.services.sessions`) decides what runs and records it.

Two executors, chosen once: the wall clock (``virtual=False``: the runtime ticks
on its own thread) or a virtual clock (``virtual=True``: nothing ticks until
:meth:`Station.run_virtual` or a command is applied, which makes tests and headless runs
deterministic). Command futures complete at the next tick boundary, which on the virtual clock
is a tick that :meth:`Station.apply` runs itself.
"""

from __future__ import annotations

import contextlib
import gc
import threading
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

from control_core.pipeline import PHASE_CODES
from devices.interfaces import DeviceError
from devices.station import DEFAULT_CONFIG, StationConfig, build_station
from devices.stimulator_limits import StimulatorLimits
from server.runtime.assembly import RuntimePlan, assemble_runtime, start_devices
from server.runtime.clock import MonotonicClock, VirtualClock
from server.runtime.ring_buffer import RingBuffer
from server.runtime.runtime import ControlRuntime, RuntimeOptions
from server.runtime.sensor_recovery import recover_sensors
from server.runtime.tick import StationDevices
from server.safety.events import SafetyEvent
from server.safety.supervisor import SupervisorState
from server.session_clock import SessionClock

COMMAND_TIMEOUT_S = 2.0
"""Wall clock: how long a caller waits for a command to apply: at the next tick boundary
(≤ 36 ms; arming initialises the stimulator before, on the caller's thread)."""

_PHASE_NAMES = {code: phase.value for phase, code in PHASE_CODES.items()}


class StationBusy(RuntimeError):
    """A runtime of another session still runs on this station, or it is shutting down."""


LIVE_EVENT_BACKLOG = 1024
"""Events a live view keeps until the publisher takes them (a poll brings a handful)."""


@dataclass(frozen=True, slots=True)
class LiveView:
    """The ring of the current (or last) runtime and the session it belongs to."""

    session_id: int
    ring: RingBuffer
    runtime: ControlRuntime
    session_clock: SessionClock
    """Session time 0: read on the runtime's clock and the wall clock just before it starts."""
    events: deque[SafetyEvent] = field(default_factory=lambda: deque(maxlen=LIVE_EVENT_BACKLOG))
    """The runtime's events from its start, for the live view to take (oldest first; the
    control thread only appends, the oldest go once the backlog is full)."""


@dataclass(frozen=True, slots=True)
class StationStatus:
    """What the clinician UI and the live statistics show (JSON-ready)."""

    station_id: str
    session_id: int | None
    running: bool
    supervisor: str
    armed: bool
    faulted: bool
    faults: list[str]
    ticks: int
    phase: str | None
    latest: dict[str, float] | None


class Station:
    """The station's devices and the runtime of its current session (module docstring)."""

    def __init__(
        self,
        station_id: str,
        devices: StationDevices,
        *,
        virtual: bool = False,
        stimulator_limits: StimulatorLimits | None = None,
        options: RuntimeOptions | None = None,
        close_devices: Callable[[], None] | None = None,
    ) -> None:
        self.station_id = station_id
        self.devices = devices
        self.virtual = virtual
        self.stimulator_limits = (
            devices.stimulator.limits if stimulator_limits is None else stimulator_limits
        )
        """The guard's device limits: the configured stimulator's own."""
        self.options = options
        self._close_devices = close_devices
        self._lock = threading.Lock()  # the current runtime and its ticks (virtual clock)
        self._view: LiveView | None = None
        self._active = False  # the view's runtime was begun and not yet ended
        self._shut_down = False  # no runtime begins any more (see shut_down)

    @classmethod
    def from_config(
        cls,
        station_id: str,
        config: StationConfig = DEFAULT_CONFIG,
        *,
        virtual: bool = False,
        wrap_devices: Callable[[StationDevices], StationDevices] | None = None,
        options: RuntimeOptions | None = None,
    ) -> Station:
        """Build and start the devices of ``config`` (default: all simulated).

        ``wrap_devices`` may wrap them (tests inject faults this way); the guard's device
        limits are the configured stimulator's, whatever wraps it.
        """
        if not virtual and (options is None or options.freeze_gc):
            # The start-up heap collected and frozen now, while no device is connected: a full
            # collection holds the GIL throughout (about 1 s of wall time on a loaded 2-CPU
            # host), which would starve a connected stimulator's keep-alive past its device's
            # watchdog; the runtime only freezes (ControlRuntime.start).
            gc.collect()
            gc.freeze()
        built = build_station(config)
        try:
            devices = StationDevices(*built.runtime())
            stimulator_limits = devices.stimulator.limits
            if wrap_devices is not None:
                devices = wrap_devices(devices)
            start_devices(devices)
        except BaseException:
            built.close()
            raise
        return cls(
            station_id,
            devices,
            virtual=virtual,
            stimulator_limits=stimulator_limits,
            options=options,
            close_devices=built.close,
        )

    @property
    def channels(self) -> tuple[int, int]:
        """Stimulator channel of muscle 1 and of muscle 2."""
        return self.devices.channels

    @property
    def view(self) -> LiveView | None:
        """The current or last session's runtime (None before the first session)."""
        return self._view

    # -- the session's runtime --------------------------------------------------------------

    def begin(self, session_id: int, plan: RuntimePlan) -> ControlRuntime:
        """A new runtime for ``session_id``, ticking (wall clock) but not armed; lost sensors
        are re-opened first (:mod:`server.runtime.sensor_recovery`)."""
        with self._lock:
            if self._shut_down:
                raise StationBusy(f"station {self.station_id} is shutting down")
            view = self._view
            if view is not None and self._active:
                raise StationBusy(
                    f"session {view.session_id} still runs on station {self.station_id}"
                )
            self._prepare_devices()
            runtime = assemble_runtime(
                self.devices,
                plan,
                device_limits=self.stimulator_limits,
                clock=VirtualClock() if self.virtual else MonotonicClock(),
                options=self.options,
            )
            self._view = LiveView(
                session_id, runtime.ring, runtime, SessionClock.read(runtime.clock)
            )
            runtime.events.subscribe(self._view.events.append)
            self._active = True
        if not self.virtual:
            runtime.start()
        return runtime

    def _prepare_devices(self) -> None:
        """Between sessions (nothing ticks, nothing is armed): forget the stimulator's reports
        of the time no session ran, and re-open lost sensors (SensorNotRecovered if one stays
        lost).

        A report queued then (typically ``link_lost`` when the device process died) concerns a
        link that stimulated nothing and that the arming's ``init`` re-opens anyway; handed to
        the new runtime it would latch a fault on its first tick, after the arming cleared
        faults. The device's state still shows it until then (:meth:`device_status`).
        """
        self.devices.stimulator.events()
        recover_sensors(self.devices)

    def apply(self, future: Future[None]) -> None:
        """Wait until a command submitted to the current runtime has applied (or raise its
        refusal); on the virtual clock the tick that applies it runs here."""
        if self.virtual:
            with self._lock:
                if self._view is not None and self._active:
                    self._view.runtime.run_ticks(1)
        future.result(timeout=COMMAND_TIMEOUT_S)

    def run_virtual(self, max_ticks: int | None = None) -> int:
        """Virtual clock only: run the current runtime until its protocol ends (or
        ``max_ticks``); returns the ticks run. Tests and headless tools drive sessions so."""
        if not self.virtual:
            raise RuntimeError("the wall-clock runtime ticks on its own thread")
        with self._lock:
            if self._view is None or not self._active:
                return 0
            return self._view.runtime.run_until_done(max_ticks)

    def emergency_stop(self, source: str) -> None:
        """Stop stimulation now, from this thread, ahead of every queue and lock (§6.4);
        before the first session there is no latch, but the stimulator still gets the stop."""
        view = self._view
        if view is not None:
            view.runtime.emergency_stop(source)
            return
        with contextlib.suppress(DeviceError):  # not connected: it does not stimulate either
            self.devices.stimulator.emergency_stop()

    def end(self, reason: str) -> None:
        """Stop the current runtime: stimulation off at once, its thread joined; idempotent."""
        view = self._view
        if view is None:
            return
        # Stimulation off before waiting for a virtual tick that may hold the lock.
        view.runtime.stop(reason)
        with self._lock:
            self._active = False

    def shut_down(self, reason: str) -> None:
        """Stimulation off for good: the current runtime stops and no new one begins (the
        server is about to shut down; its sessions are ended afterwards); idempotent."""
        self._shut_down = True
        self.end(reason)

    def close(self, reason: str) -> None:
        """Stimulation off for good (:meth:`shut_down`), then release the devices; idempotent."""
        self.shut_down(reason)
        if self._close_devices is not None:
            self._close_devices()
            self._close_devices = None

    # -- status (any thread; health's RuntimeStatus) -----------------------------------------

    def device_status(self) -> dict[str, Any]:
        """The last runtime's device report, or the devices' states before the first one."""
        view = self._view
        if view is not None:
            return view.runtime.device_status()
        devices = self.devices
        return {
            "stimulator": {"state": devices.stimulator.state.value, "last_error": None},
            "emg": {"state": devices.emg.state.value, "last_error": None},
            "angle": {"state": devices.angle.state.value, "last_error": None},
        }

    def timing_statistics(self) -> dict[str, float]:
        """Loop timing of the current or last runtime (empty before the first session)."""
        view = self._view
        return {} if view is None else view.runtime.timing_statistics()

    def status(self) -> StationStatus:
        """A snapshot for the clinician UI and the live statistics."""
        view = self._view
        if view is None:
            return StationStatus(
                self.station_id, None, False, SupervisorState.DISARMED.value, False, False, [],
                0, None, None,
            )  # fmt: skip
        runtime = view.runtime
        supervisor = runtime.supervisor
        latest = view.ring.latest()
        return StationStatus(
            station_id=self.station_id,
            session_id=view.session_id,
            running=self._active,
            supervisor=supervisor.state.value,
            armed=supervisor.armed,
            faulted=supervisor.state is SupervisorState.FAULTED,
            faults=[fault.message for fault in supervisor.faults],
            ticks=runtime.ticks,
            phase=None if latest is None else _PHASE_NAMES.get(latest["phase"]),
            latest=latest,
        )
