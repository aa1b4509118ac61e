"""Shared lifecycle of the serial sensor drivers: port, reader thread, bounded buffer, state.

docs/devices.md: "parse in a dedicated reader thread that only decodes into a ring
buffer; never let GUI or control code block the reader". Every serial sensor
driver (Razor, framed EMG and angle) is a :class:`SerialSensor`: ``start`` opens the port with
``serial.serial_for_url`` (so ``/dev/ttyUSB0``, the pty of an emulator, ``loop://``
and ``socket://`` all work unchanged), performs the device's handshake on the calling thread
with a deadline, then hands the port to a daemon reader thread. The reader decodes bytes into
a bounded :class:`SampleBuffer`; consumers wait on it with a timeout and never touch the port.

States (:class:`devices.interfaces.DeviceState`) as the therapist sees them:

========== ===================================================================================
ABSENT     not started, stopped, or the port cannot be opened / nothing answers on it
WRONG_     bytes arrive, but they are not the configured device's protocol
DEVICE
CONNECTING port open, handshake running
READY      streaming: valid data arrived within ``stall_timeout_s``
STALLED    connected, but no valid data for longer than ``stall_timeout_s`` (clears when data
           resumes: a stall is reported, the control loop's safety supervisor decides)
FAULTED    the port raised (unplugged, I/O error); latched until ``stop``
========== ===================================================================================
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque
from typing import Any, Generic, TypeVar

import serial

from devices.decode_error_limit import DecodeErrorLimit
from devices.interfaces import (
    DeviceAbsent,
    DeviceError,
    DeviceFault,
    DeviceState,
    DeviceTimeout,
    WrongDevice,
)
from devices.realtime import DEVICE_IO_FIFO_PRIORITY, request_fifo
from devices.reconnect import retry_open
from devices.serial_port import open_port

#: Read timeout of the reader thread: bounds how long ``stop`` waits for it (pyserial also
#: offers ``cancel_read``, which we call, but not every URL handler implements it).
READ_POLL_S = 0.02
#: Bound on joining the reader thread in ``stop``; it wakes every ``READ_POLL_S``.
JOIN_TIMEOUT_S = 1.0
#: Largest single read: a few milliseconds of the fastest stream (EMG, 30 kB/s).
READ_CHUNK_BYTES = 4096

T = TypeVar("T")

_STATE_AFTER_FAILED_START = {
    DeviceAbsent: DeviceState.ABSENT,
    WrongDevice: DeviceState.WRONG_DEVICE,
    DeviceTimeout: DeviceState.STALLED,
    DeviceFault: DeviceState.FAULTED,
}


class SampleBuffer(Generic[T]):
    """Bounded FIFO between the reader thread and the consumer; the oldest item goes first.

    ``overflowed`` counts items pushed out because the consumer did not keep up: the reader
    never blocks on a slow consumer.
    """

    def __init__(self, capacity: int) -> None:
        self._items: deque[T] = deque(maxlen=capacity)
        self._ready = threading.Condition()
        self.overflowed = 0

    def put(self, item: T) -> None:
        with self._ready:
            if len(self._items) == self._items.maxlen:
                self.overflowed += 1
            self._items.append(item)
            self._ready.notify_all()

    def drain(self, timeout_s: float) -> list[T]:
        """Every buffered item, waiting up to ``timeout_s`` for at least one (else ``[]``)."""
        with self._ready:
            self._ready.wait_for(lambda: bool(self._items), timeout=max(0.0, timeout_s))
            items = list(self._items)
            self._items.clear()
            return items

    def clear(self) -> None:
        with self._ready:
            self._items.clear()


class SerialSensor:
    """Base of a streaming serial sensor (see the module docstring).

    Subclasses implement :meth:`_handshake` (on the calling thread, before streaming; may be a
    no-op) and :meth:`_decode` (on the reader thread), and call :meth:`_mark_valid` whenever a
    valid sample was decoded: that is what keeps the device out of STALLED.
    """

    #: Shown in error messages: "is the <device_label> connected?"
    device_label = "device"

    def __init__(
        self,
        port: str,
        *,
        baud_rate: int,
        stall_timeout_s: float,
        serial_options: dict[str, Any] | None = None,
    ) -> None:
        if not stall_timeout_s > 0:
            raise ValueError(f"stall_timeout_s must be > 0 s, got {stall_timeout_s!r}")
        self.port = port
        self.baud_rate = baud_rate
        self.stall_timeout_s = stall_timeout_s
        self._serial_options = dict(serial_options or {})
        self._lock = threading.Lock()
        self._state = DeviceState.ABSENT
        self._fault: str | None = None
        self._serial: serial.SerialBase | None = None
        self._reader: threading.Thread | None = None
        self._stop_reader = threading.Event()
        self._last_valid_s: float | None = None
        self._valid_event = threading.Event()
        self._decode_limit = DecodeErrorLimit()
        self.bytes_received = 0

    # --- public lifecycle --------------------------------------------------------------------

    @property
    def state(self) -> DeviceState:
        with self._lock:
            last = self._last_valid_s
            if (
                self._state is DeviceState.READY
                and last is not None
                and time.monotonic() - last > self.stall_timeout_s
            ):
                return DeviceState.STALLED
            return self._state

    @property
    def fault(self) -> str | None:
        """Why the device is FAULTED (the serial exception's text), or None."""
        return self._fault

    def start(self, timeout_s: float) -> None:
        """Open the port, run the handshake and start streaming; wait for the first sample.

        Raises DeviceAbsent (cannot open / silence), WrongDevice (unexpected bytes) or
        DeviceTimeout, each within ``timeout_s``; the device is then closed again.
        """
        if self._reader is not None:
            raise RuntimeError(f"{self.device_label} on {self.port} is already started")
        deadline = time.monotonic() + timeout_s
        self._set_state(DeviceState.CONNECTING)
        try:
            port = self._open()
            self._handshake(port, deadline)
            self._start_reader(port)
            self._wait_first_sample(deadline, timeout_s)
        except DeviceError as error:
            self.stop()
            # The state after a failed start says why (stop() alone would say ABSENT).
            with self._lock:
                self._state = _STATE_AFTER_FAILED_START.get(type(error), DeviceState.ABSENT)
            raise
        except BaseException:
            self.stop()
            raise
        self._set_state(DeviceState.READY)

    def reconnect(self, timeout_s: float) -> None:
        """Stop, then start again under the bounded retry policy of :mod:`devices.reconnect`
        (e.g. after a FAULTED link, once the device is back under the same port name)."""
        self.stop()
        retry_open(self.start, timeout_s, f"the {self.device_label} on {self.port}")

    def stop(self) -> None:
        """Stop the reader, close the port; idempotent. The state returns to ABSENT."""
        self._stop_reader.set()
        port, reader = self._serial, self._reader
        if port is not None and reader is not None:
            # Wake a blocking read now rather than after READ_POLL_S (a no-op on some handlers).
            cancel = getattr(port, "cancel_read", None)
            if cancel is not None:
                # A broken port cannot be cancelled; the read then ends by its own timeout.
                with contextlib.suppress(OSError, serial.SerialException):
                    cancel()
        if reader is not None and reader is not threading.current_thread():
            reader.join(JOIN_TIMEOUT_S)
        if port is not None:
            # Closing a port whose device vanished may raise; there is nothing left to release.
            with contextlib.suppress(OSError, serial.SerialException):
                port.close()
        self._serial = None
        self._reader = None
        self._stop_reader = threading.Event()
        self._last_valid_s = None
        self._decode_limit = DecodeErrorLimit()
        self._valid_event.clear()
        self._fault = None
        self._set_state(DeviceState.ABSENT)

    # --- for subclasses ----------------------------------------------------------------------

    def _handshake(self, port: serial.SerialBase, deadline: float) -> None:
        """Bring the device into streaming mode before the reader starts. Default: nothing."""

    def _decode(self, data: bytes, t_s: float) -> None:
        """Decode bytes that arrived at host time ``t_s`` (reader thread)."""
        raise NotImplementedError

    def _first_sample_error(self, timeout_s: float) -> Exception:
        """The error for "no valid sample within the start timeout"."""
        if self.bytes_received == 0:
            return DeviceAbsent(
                f"no data on {self.port} within {timeout_s:.1f} s — is the {self.device_label} "
                "connected, switched on and streaming?"
            )
        return WrongDevice(
            f"{self.bytes_received} bytes arrived on {self.port} within {timeout_s:.1f} s but "
            f"no valid sample — is it really the {self.device_label}, at {self.baud_rate} baud?"
        )

    def _mark_valid(self, t_s: float) -> None:
        self._last_valid_s = t_s
        self._decode_limit.valid()
        self._valid_event.set()

    def _decode_error(self, t_s: float) -> None:
        """Reader thread: a received stretch formed no sample. Once the device has streamed,
        too many (:mod:`devices.decode_error_limit`) latch FAULTED: the link is not trusted.
        Before the first sample, garbage is what start() reports as the wrong device."""
        if self._last_valid_s is None:
            return
        reason = self._decode_limit.error(t_s)
        if reason is not None:
            self._latch_fault(
                DeviceFault(f"the link is corrupt: {reason} — is it still the {self.device_label}?")
            )

    def _write(self, data: bytes) -> None:
        """Write a command (handshake or reader thread); a failure latches FAULTED."""
        port = self._serial
        if port is None:
            return
        try:
            port.write(data)
        except (OSError, serial.SerialException) as error:
            self._latch_fault(error)

    def _set_state(self, state: DeviceState) -> None:
        with self._lock:
            if self._state is not DeviceState.FAULTED or state is DeviceState.ABSENT:
                self._state = state

    @staticmethod
    def _read_some(port: serial.SerialBase) -> bytes:
        """Whatever is waiting (at least one byte or the read timeout)."""
        return port.read(min(max(1, port.in_waiting), READ_CHUNK_BYTES))  # type: ignore[attr-defined]  # every port serial_for_url opens has it; SerialBase's stub not

    # --- internals ---------------------------------------------------------------------------

    def _open(self) -> serial.SerialBase:
        settings = {
            "baudrate": self.baud_rate,
            "timeout": READ_POLL_S,
            "write_timeout": READ_POLL_S * 10,
            **self._serial_options,
        }
        try:
            port = open_port(self.port, settings, self.device_label)
        except DeviceAbsent:
            self._set_state(DeviceState.ABSENT)
            raise
        # What the device sent while nobody listened is stale (an emulator's pty buffers it):
        # its samples would arrive stamped as new.
        port.reset_input_buffer()
        self._serial = port
        return port

    def _start_reader(self, port: serial.SerialBase) -> None:
        self._reader = threading.Thread(
            target=self._read_loop,
            args=(port, self._stop_reader),
            name=f"{self.device_label}-reader",
            daemon=True,
        )
        self._reader.start()

    def _wait_first_sample(self, deadline: float, timeout_s: float) -> None:
        if not self._valid_event.wait(max(0.0, deadline - time.monotonic())):
            raise self._first_sample_error(timeout_s)
        if self._fault is not None:
            raise DeviceFault(
                f"{self.port} failed while starting: {self._fault} — check the cable and the "
                f"{self.device_label}'s power"
            )

    def _read_loop(self, port: serial.SerialBase, stop: threading.Event) -> None:
        request_fifo(DEVICE_IO_FIFO_PRIORITY)  # a tick may wait for what this thread decodes
        while not stop.is_set():
            try:
                data = self._read_some(port)
            except (OSError, TypeError, serial.SerialException) as error:
                # TypeError: pyserial's posix read on a port closed under it (fd is None).
                if not stop.is_set():
                    self._latch_fault(error)
                return
            if data:
                self.bytes_received += len(data)
                self._decode(data, time.monotonic())
                if self._fault is not None:
                    return  # FAULTED is latched until stop(): no samples from a corrupt link

    def _latch_fault(self, error: BaseException) -> None:
        with self._lock:
            self._fault = f"{type(error).__name__}: {error}"
            self._state = DeviceState.FAULTED
        self._valid_event.set()  # wake a start() waiting for its first sample
