"""The lifecycle shared by the ScienceMode 1 and 2 sessions (docs/devices.md).

One *session thread* owns the port: it is the only reader, and it writes every queued command
(stop-and-wait: one command in flight at a time, plus any priority Stop). Callers enqueue a
request and wait on its :class:`threading.Event` with their own timeout, so no call can hang.

The **priority path** (``stop``, ``emergency_stop``, and the automatic stops on stall and on
errors) jumps the queue in two ways: every queued command not yet written is cancelled before
it reaches the wire (:class:`CommandCancelled`), and the Stop frame is written at once *from the
calling thread* under the same write lock the session thread uses, so it never waits for the
session thread's poll and its bytes never interleave with another frame. This is the one
exception to "one writer"; the lock keeps it a single byte stream. The session thread still
matches the Stop's acknowledgement. After a Stop, updates are refused until ``init`` is called
again (docs/safety.md: never auto-resume).

Timing: the injected ``clock`` drives the session's bookkeeping (ack deadlines, keep-alive
schedule, event time stamps); the timeouts callers pass are waited in real time, so nothing
hangs whatever the clock does.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Self

import serial

from control_core.signals import PulseCommand
from devices.decode_error_limit import DecodeErrorLimit
from devices.errors import ArgumentRangeError
from devices.interfaces import (
    DeviceAbsent,
    DeviceError,
    DeviceEvent,
    DeviceFault,
    DeviceState,
    DeviceTimeout,
    WrongDevice,
)
from devices.realtime import DEVICE_IO_FIFO_PRIORITY, request_fifo
from devices.reconnect import retry_open
from devices.serial_port import PORT_ERRORS, open_port
from devices.stimulator_limits import StimulatorLimits

#: How long one ``read`` of the session thread blocks: bounds how late a queued command, a
#: deadline check or ``close`` is noticed (our choice; ≪ the 36 ms control period).
READ_POLL_S = 0.002
#: A write that cannot complete in this time (e.g. RTS/CTS held off) is a broken link.
WRITE_TIMEOUT_S = 0.2
#: Bound on joining the session thread in ``close`` (it wakes every READ_POLL_S).
JOIN_TIMEOUT_S = 1.0
#: Attempts for an idempotent command whose ack is missing, corrupted or "transfer error";
#: bounded so a dead link is reported within ATTEMPTS × ack deadline (our policy).
MAX_ATTEMPTS = 3
#: Stop attempts of ``emergency_stop`` before it tells the operator to use the hardware stop
#: (docs/safety.md: confirm the Ack, otherwise retry and tell the operator).
EMERGENCY_STOP_ATTEMPTS = 3
#: Timeout of the Stop sent on ``close`` / context exit.
CLOSE_STOP_TIMEOUT_S = 0.5

HARDWARE_STOP_HINT = (
    "Press the emergency stop (quick stop) on the stimulator now and check the patient."
)


class CommandRejected(DeviceError):
    """The device answered a command with an error code (``code`` as the device sent it)."""

    def __init__(self, message: str, code: int) -> None:
        super().__init__(message)
        self.code = code


class CommandCancelled(DeviceError):
    """The command was never sent: a Stop jumped the queue, or the session is disarmed."""


@dataclass
class SessionCounters:
    """Link statistics, for the UI's diagnostics panel and for tests."""

    commands_sent: int = 0
    acks_matched: int = 0
    ack_timeouts: int = 0
    retries: int = 0
    decode_errors: int = 0
    """Received bytes that formed no valid frame (noise, corruption); discarded, resynced."""
    unmatched_acks: int = 0
    """Valid acks that answered nothing in flight (late, duplicated, or for another command)."""
    keepalives_sent: int = 0
    reconnects: int = 0
    """Links re-opened by ``init`` after a fault (devices.reconnect)."""


class Request:
    """One command on its way to the device: built when sent, settled exactly once."""

    def __init__(
        self,
        name: str,
        build: Callable[[], tuple[bytes, Any]],
        *,
        deadline_s: float,
        idempotent: bool,
        on_ok: Callable[[Any], None] | None = None,
        priority: bool = False,
    ) -> None:
        self.name = name
        self.build = build
        """Returns ``(frame, match key)``; called again for a retry (new packet number)."""
        self.deadline_s = deadline_s
        self.attempts_left = MAX_ATTEMPTS if idempotent else 1
        self.on_ok = on_ok
        self.priority = priority
        self.key: Any = None
        self.ack_deadline_s = math.inf
        self.done = threading.Event()
        self.value: Any = None
        self.error: BaseException | None = None
        self.cancelled = False
        """The caller stopped waiting: never sent if still queued, never retried."""
        self.superseded = False
        """A Stop was written after it: never sent or retried, and its ack changes nothing."""


def wire_pulse(limits: StimulatorLimits, argument: str, command: PulseCommand) -> tuple[int, int]:
    """(pulse width, current) of a guarded command as the ScienceMode wire integers (µs, mA).

    The command must be exactly on the device's grid (:meth:`StimulatorLimits.check_pulse`):
    a value out of range is an ArgumentRangeError and one off the resolution a ResolutionError,
    never rounded or clamped, because the stimulation guard upstream clamps (with an event) and
    rounds down, never the driver. Both ScienceModes' steps are whole wire units, so the
    integers are the values themselves.
    """
    limits.check_pulse(argument, command)
    return int(command.pulse_width_us), int(command.current_mA)


class SerialStimulatorSession:
    """Base of the RehaStim sessions: port, session thread, queue, priority Stop, lifecycle.

    Subclasses provide the protocol: ``limits``, ``_open_settings``, ``_handshake``,
    ``_on_bytes`` (decode and settle acks through ``_take_inflight``/``_settle``/
    ``_retry_or_fail``), the request builders, ``_stop_frame`` and optionally ``_idle``
    (keep-alive).
    """

    #: Deadline for one acknowledgement; set by the subclass from its protocol's timing.
    ack_deadline_s: float = 0.1
    device_name = "stimulator"

    def __init__(self, url: str, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.url = url
        self.counters = SessionCounters()
        self._clock = clock
        self._port: serial.SerialBase | None = None
        self._lock = threading.Lock()  # queue, in-flight list, flags, events
        self._write_lock = threading.Lock()  # one byte stream: whole frames only
        self._queue: deque[Request] = deque()
        self._inflight: list[Request] = []
        self._events: list[DeviceEvent] = []
        self._link_state = DeviceState.ABSENT
        self._fault: DeviceFault | None = None
        self._stalled = False
        self._initialised = False
        self._stimulating = False
        self._channels: tuple[int, ...] = ()
        self._last_write_s = -math.inf
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        self._finalizer: weakref.finalize | None = None
        self._decode_limit = DecodeErrorLimit()
        self._reopen_on_init = False
        """A fault closed the link and no re-open has succeeded yet: ``init`` tries again."""

    # --- protocol hooks ------------------------------------------------------------------------

    def _open_settings(self) -> dict[str, Any]:
        raise NotImplementedError

    def _handshake(self, port: serial.SerialBase, timeout_s: float) -> None:
        raise NotImplementedError

    def _on_bytes(self, data: bytes) -> None:
        raise NotImplementedError

    def _stop_request(self, name: str) -> Request:
        raise NotImplementedError

    def _final_stop_frame(self) -> bytes:
        """A Stop frame the finalizer can write without the session (any packet number)."""
        raise NotImplementedError

    def _idle(self, now_s: float) -> None:
        """Called every poll when nothing is in flight (SM2: keep-alive)."""

    def _link_lost_hint(self) -> str:
        """What the operator must know when the link breaks (protocol-specific)."""
        return HARDWARE_STOP_HINT

    def _update_request(
        self, pulses: Sequence[tuple[int, PulseCommand]], timeout_s: float
    ) -> Request:
        raise NotImplementedError

    def _init_request(
        self, channels: tuple[int, ...], period_s: float, timeout_s: float
    ) -> tuple[Request, float]:
        raise NotImplementedError

    # --- Stimulator protocol --------------------------------------------------------------------

    @property
    def limits(self) -> StimulatorLimits:
        """What the device delivers (range, resolution, pulse modes): the protocol's figures."""
        raise NotImplementedError

    @property
    def state(self) -> DeviceState:
        """The therapist-facing state (interfaces.DeviceState)."""
        if self._fault is not None:
            return DeviceState.FAULTED
        if self._link_state is not DeviceState.READY:
            return self._link_state
        if self._stalled:
            return DeviceState.STALLED
        return DeviceState.STIMULATING if self._stimulating else DeviceState.READY

    def connect(self, timeout_s: float) -> None:
        """Open the port, run the protocol's handshake, start the session thread."""
        if self._thread is not None:
            raise DeviceError(f"{self.device_name} on {self.url} is already connected")
        self._link_state = DeviceState.CONNECTING
        try:
            port = open_port(self.url, self._open_settings(), self.device_name)
        except DeviceAbsent:
            self._link_state = DeviceState.ABSENT
            raise
        # The FTDI latency timer adds up to 16 ms per read; not available on ptys (docs/devices.md).
        with contextlib.suppress(AttributeError, NotImplementedError, OSError, ValueError):
            port.set_low_latency_mode(True)
        try:
            self._handshake(port, timeout_s)
        except DeviceError as error:
            self._link_state = (
                DeviceState.WRONG_DEVICE if isinstance(error, WrongDevice) else DeviceState.ABSENT
            )
            port.close()
            raise
        except PORT_ERRORS as error:
            self._link_state = DeviceState.ABSENT
            with contextlib.suppress(*PORT_ERRORS):
                port.close()
            raise DeviceAbsent(
                f"The link to the {self.device_name} on {self.url} failed while connecting "
                f"({error}). Check the USB cable."
            ) from error
        self._port = port
        self._link_state = DeviceState.READY
        # Best-effort Stop on garbage collection and at interpreter exit (docs/safety.md).
        self._finalizer = weakref.finalize(
            self, _final_stop, port, self._write_lock, self._final_stop_frame()
        )
        self._thread = threading.Thread(
            target=self._run, name=f"{self.device_name}-session", daemon=True
        )
        self._thread.start()

    def init(self, channels: Sequence[int], period_s: float, timeout_s: float) -> float:
        """Channel-list mode on ``channels`` at the main time nearest ``period_s``; returns it.

        After a fault this is the explicit re-arm: the faulted link is closed and opened again
        (:mod:`devices.reconnect`), within ``timeout_s`` together with the initialisation.
        """
        deadline = time.monotonic() + timeout_s
        if self._fault is not None or self._reopen_on_init:
            self._reconnect(timeout_s)
        self._require_link("init")
        if self._stimulating:
            raise DeviceError(
                f"The {self.device_name} is stimulating; stop it before initialising again."
            )
        active = tuple(sorted(channels))
        remaining_s = max(0.0, deadline - time.monotonic())
        request, actual_period_s = self._init_request(active, period_s, remaining_s)
        self._call(request, remaining_s)
        with self._lock:
            self._channels = active
            self._initialised = True
        return actual_period_s

    def _reconnect(self, timeout_s: float) -> None:
        # No DeviceEvent: every event is an error report the supervisor latches on
        # (devices.interfaces); the fault that closed the link was reported when it latched.
        if self._fault is not None:
            self.close()  # Stop (best effort), thread joined, port closed, fault cleared
        self._reopen_on_init = True
        retry_open(self.connect, timeout_s, f"the {self.device_name} on {self.url}")
        self._reopen_on_init = False
        self.counters.reconnects += 1

    def update(self, pulses: Mapping[int, PulseCommand], timeout_s: float) -> None:
        """Set every initialised channel's next pulses; Stop is sent if this raises."""
        try:
            self._require_armed("update")
            if set(self._channels) != set(pulses):
                raise ArgumentRangeError(
                    "pulses",
                    sorted(pulses),
                    f"exactly the initialised channels {list(self._channels)}",
                )
            request = self._update_request(
                [(channel, pulses[channel]) for channel in self._channels], timeout_s
            )
            self._call(request, timeout_s)
        except CommandCancelled:
            raise  # a Stop already went out, or the session is disarmed
        except BaseException:
            # A failed update leaves the device at its old parameters (docs/safety.md).
            with contextlib.suppress(DeviceError):
                self._priority_stop("stop after a failed update")
            raise

    def stop(self, timeout_s: float) -> None:
        """Stop stimulation via the priority path and wait for the device's confirmation."""
        if self._port is None:
            return
        request = self._priority_stop("stop")
        if not request.done.wait(timeout_s):
            raise DeviceTimeout(
                f"The {self.device_name} did not confirm Stop within {timeout_s:.3f} s. "
                + HARDWARE_STOP_HINT
            )
        if request.error is not None:
            raise request.error

    def emergency_stop(self) -> None:
        """Write Stop now, ahead of every queued command; retry until the device confirms.

        Raises DeviceTimeout (and latches FAULTED) when no Stop is confirmed after
        EMERGENCY_STOP_ATTEMPTS, DeviceFault when the link is broken: in both cases the
        message tells the operator to use the hardware emergency stop.
        """
        if self._port is None:
            return
        for _ in range(EMERGENCY_STOP_ATTEMPTS):
            try:
                request = self._priority_stop("emergency stop")
            except DeviceFault as error:
                raise DeviceFault(f"{error} {HARDWARE_STOP_HINT}") from error
            if request.done.wait(self.ack_deadline_s) and request.error is None:
                return
        message = (
            f"The {self.device_name} did not confirm the emergency stop after "
            f"{EMERGENCY_STOP_ATTEMPTS} attempts. {HARDWARE_STOP_HINT}"
        )
        self._latch_fault("emergency_stop_unconfirmed", message)
        raise DeviceTimeout(message)

    def events(self) -> list[DeviceEvent]:
        """Drain the events reported since the last call."""
        with self._lock:
            events, self._events = self._events, []
        return events

    def close(self) -> None:
        """Stop stimulation (best effort, bounded), end the session thread, close the port."""
        if self._port is not None:
            with contextlib.suppress(DeviceError):
                self.stop(CLOSE_STOP_TIMEOUT_S)
        self._closing.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(JOIN_TIMEOUT_S)
        if self._finalizer is not None:
            self._finalizer.detach()
        if self._port is not None:
            with contextlib.suppress(serial.SerialException, OSError):
                self._port.close()
        with self._lock:
            pending = [*self._queue, *self._inflight]
            self._queue.clear()
            self._inflight.clear()
        for request in pending:
            self._finish(request, error=CommandCancelled("the session was closed"))
        self._port = None
        self._thread = None
        self._finalizer = None
        self._fault = None
        self._stalled = self._initialised = self._stimulating = False
        self._link_state = DeviceState.ABSENT
        self._closing = threading.Event()
        self._decode_limit = DecodeErrorLimit()
        self._reopen_on_init = False

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # --- for subclasses -----------------------------------------------------------------------

    def _now(self) -> float:
        return self._clock()

    def _add_event(self, kind: str, message: str) -> None:
        with self._lock:
            self._events.append(DeviceEvent(self._now(), kind, message))

    def _latch_fault(self, kind: str, message: str) -> None:
        """FAULTED until close: fail everything pending with the same DeviceFault."""
        fault = DeviceFault(message)
        with self._lock:
            if self._fault is None:
                self._fault = fault
                self._events.append(DeviceEvent(self._now(), kind, message))
            pending = [*self._queue, *self._inflight]
            self._queue.clear()
            self._inflight.clear()
            self._initialised = False
        for request in pending:
            self._finish(request, error=fault)

    def _decode_error(self) -> None:
        """Session thread: a received stretch formed no frame. Too many (the limit of
        :mod:`devices.decode_error_limit`) and the link is not trusted: Stop, then FAULTED."""
        self.counters.decode_errors += 1
        reason = self._decode_limit.error(self._now())
        if reason is None or self._fault is not None:
            return
        with contextlib.suppress(DeviceError):
            self._priority_stop("stop after decode errors")
        self._latch_fault(
            "decode_errors",
            f"The link to the {self.device_name} is corrupt: {reason}. Stop was sent. Check the "
            "USB cable and that the port is this device's, then reconnect. "
            + self._link_lost_hint(),
        )

    def _decoded(self) -> None:
        """Session thread: a valid frame arrived (ends a run of decode errors)."""
        self._decode_limit.valid()

    def _take_inflight(self, match: Callable[[Request], bool]) -> Request | None:
        """Remove and return the oldest in-flight request the ack answers, or count it."""
        with self._lock:
            for request in self._inflight:
                if match(request):
                    self._inflight.remove(request)
                    self.counters.acks_matched += 1
                    self._stalled = False  # the device answers again
                    return request
            self.counters.unmatched_acks += 1
            return None

    def _settle(self, request: Request, value: Any = None) -> None:
        """The device accepted the command: apply its effect, then wake the caller."""
        if request.superseded:
            # Its effect was overridden by the Stop that followed (the device executes in order).
            self._finish(request, error=CommandCancelled(f"{request.name} superseded by Stop"))
            return
        if request.on_ok is not None:
            with self._lock:
                request.on_ok(value)
        self._finish(request, value=value)

    def _retry_or_fail(self, request: Request, error: DeviceError) -> None:
        """Resend an idempotent command while attempts and the caller's deadline allow."""
        if request.superseded:
            self._finish(request, error=CommandCancelled(f"{request.name} superseded by Stop"))
            return
        with self._lock:
            request.attempts_left -= 1
            retry = (
                request.attempts_left > 0
                and not request.cancelled
                and self._now() < request.deadline_s
                and self._fault is None
            )
            if retry:
                self.counters.retries += 1
                self._queue.appendleft(request)
                return
        self._finish(request, error=error)
        if isinstance(error, DeviceTimeout):
            self._on_stall(request)

    def _after_stop(self, _value: Any) -> None:
        """on_ok of every Stop (``_lock`` held): stimulation is confirmed off."""
        self._stimulating = self._initialised = False
        self._stalled = False

    # --- internals ------------------------------------------------------------------------------

    def _require_link(self, action: str) -> None:
        if self._fault is not None:
            raise DeviceFault(f"{action} refused, the session is faulted: {self._fault}")
        if self._port is None:
            raise DeviceAbsent(f"{action} refused: the {self.device_name} is not connected.")

    def _require_armed(self, action: str) -> None:
        self._require_link(action)
        if not self._initialised:
            raise CommandCancelled(
                f"{action} refused: the {self.device_name} is not initialised (after a stop, "
                "a stall or a fault, call init again to re-arm)."
            )

    def _call(self, request: Request, timeout_s: float) -> Any:
        with self._lock:
            if self._fault is not None:
                raise DeviceFault(f"{request.name} refused: {self._fault}")
            self._queue.append(request)
        self._wake()
        if not request.done.wait(timeout_s):
            with self._lock:
                request.cancelled = True  # if still queued it is never sent
            raise DeviceTimeout(
                f"The {self.device_name} did not acknowledge {request.name} within "
                f"{timeout_s:.3f} s. Check the USB cable and that the device is in ScienceMode."
            )
        if request.error is not None:
            raise request.error
        return request.value

    def _wake(self) -> None:
        """Interrupt the session thread's blocking read so a queued command goes out now.

        pyserial's POSIX port aborts its ``select`` on ``cancel_read``; other URL handlers
        lack it and the command waits at most READ_POLL_S.
        """
        cancel_read = getattr(self._port, "cancel_read", None)
        if cancel_read is not None:
            with contextlib.suppress(serial.SerialException, OSError):
                cancel_read()

    def _priority_stop(self, name: str) -> Request:
        """Cancel the queue and write Stop from this thread now (see the module docstring)."""
        request = self._stop_request(name)
        request.priority = True
        with self._lock:
            cancelled = list(self._queue)
            self._queue.clear()
            for in_flight in self._inflight:
                # Already on the wire: never resent after the Stop, its ack changes nothing.
                in_flight.superseded = in_flight.superseded or not in_flight.priority
            self._initialised = False  # disarmed until init
            frame, request.key = request.build()
            request.ack_deadline_s = self._now() + self.ack_deadline_s
            self._inflight.append(request)
        for queued in cancelled:
            self._finish(queued, error=CommandCancelled(f"{queued.name} cancelled by {name}"))
        self._write(frame)
        return request

    @staticmethod
    def _finish(request: Request, *, value: Any = None, error: BaseException | None = None) -> None:
        if request.done.is_set():
            return
        request.value, request.error = value, error
        request.done.set()

    def _write(self, frame: bytes) -> None:
        port = self._port
        if port is None:
            raise DeviceAbsent(f"the {self.device_name} is not connected")
        try:
            with self._write_lock:
                port.write(frame)
        except (serial.SerialException, OSError) as error:
            message = (
                f"The link to the {self.device_name} broke ({error}). Check the USB cable. "
                + self._link_lost_hint()
            )
            self._latch_fault("link_lost", message)
            raise DeviceFault(message) from error
        with self._lock:
            self._last_write_s = self._now()
            self.counters.commands_sent += 1

    def _on_stall(self, request: Request) -> None:
        """No ack after every attempt: STALLED, and a Stop (never for a Stop itself)."""
        with self._lock:
            self._stalled = True
            self._events.append(
                DeviceEvent(
                    self._now(),
                    "stalled",
                    f"No acknowledgement for {request.name}: the {self.device_name} stopped "
                    "answering. Stop was sent; check the cable and the device display.",
                )
            )
        if not request.priority:
            with contextlib.suppress(DeviceError):
                self._priority_stop("stop after a stall")

    def _run(self) -> None:
        port = self._port
        if port is None:
            return
        request_fifo(DEVICE_IO_FIFO_PRIORITY)  # every update waits for this thread's ack
        try:
            while not self._closing.is_set():
                self._send_next()
                data = port.read(port.in_waiting or 1)  # type: ignore[attr-defined]  # every port serial_for_url opens has it; SerialBase's stub not
                if data:
                    self._on_bytes(data)
                self._check_deadlines()
                with self._lock:
                    idle = not self._inflight and not self._queue and self._fault is None
                if idle:
                    self._idle(self._now())
        except (serial.SerialException, OSError) as error:
            if not self._closing.is_set():
                self._latch_fault(
                    "link_lost",
                    f"The link to the {self.device_name} broke ({error}). Check the USB cable. "
                    + self._link_lost_hint(),
                )
        except DeviceFault:
            pass  # a failed write already latched the fault

    def _send_next(self) -> None:
        with self._lock:
            if any(not r.priority for r in self._inflight) or not self._queue:
                return
            request = self._queue.popleft()
            if request.cancelled or request.superseded or request.done.is_set():
                return
            frame, request.key = request.build()
            request.ack_deadline_s = self._now() + self.ack_deadline_s
            self._inflight.append(request)
        self._write(frame)

    def _check_deadlines(self) -> None:
        now = self._now()
        with self._lock:
            expired = [r for r in self._inflight if now > r.ack_deadline_s]
            for request in expired:
                self._inflight.remove(request)
                self.counters.ack_timeouts += 1
        for request in expired:
            self._retry_or_fail(
                request,
                DeviceTimeout(
                    f"The {self.device_name} did not acknowledge {request.name} within "
                    f"{self.ack_deadline_s * 1000:.0f} ms ({MAX_ATTEMPTS} attempts at most). "
                    "Check the USB cable and the device display."
                ),
            )


def _final_stop(port: serial.SerialBase, write_lock: threading.Lock, frame: bytes) -> None:
    """Finalizer / atexit: write Stop if the port is still open (no ack awaited)."""
    if not port.is_open:
        return
    if write_lock.acquire(timeout=WRITE_TIMEOUT_S):
        try:
            with contextlib.suppress(serial.SerialException, OSError):
                port.write(frame)
        finally:
            write_lock.release()
