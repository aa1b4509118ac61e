"""Shared base of the byte-level emulators: a device served on a pseudo-terminal pair.

docs/devices.md (layer 4, after pyserial's ``test/test_pty.py`` and BrainFlow's
``emulate_common.py``): the emulator owns the *master* end of ``os.openpty()``; the driver under
test opens the *slave* path (``/dev/pts/N``) with ``serial.serial_for_url(path)`` exactly as it
opens ``/dev/ttyUSB0``. Baud rate, parity and RTS/CTS are accepted but not emulated on a pty.

API (everything else is private)::

    emu = MyEmulator(tick_period_s=0.02, seed=1)   # subclass of PtyEmulator
    path = emu.start()          # -> "/dev/pts/N"; serves the master end from a daemon thread
    emu.path                    # the same path (None before start), handy after ``with``
    emu.on_bytes(data)          # override: bytes the host wrote (called on the emulator thread)
    emu.tick()                  # override: called every tick_period_s (streaming devices)
    emu.send(data)              # write one device message to the host (any thread)
    emu.now()                   # seconds on the emulator's clock (``clock``, run ``clock_ppm``
                                # fast or slow: the device's own crystal, devices.device_clock)
    emu.stop()                  # join the thread, close the pty; idempotent
    emu.fifo_priority = 40      # before start: the serving thread under SCHED_FIFO where
                                # permitted (devices.realtime); emu.realtime says if granted
    with MyEmulator() as emu: ...   # start() on entry, stop() on exit

Fault injection (any thread, takes effect for the next message)::

    emu.drop_probability = 0.1  # each send() is dropped with this probability (seeded rng)
    emu.corrupt_probability = 0.1   # each send() gets one bit flipped in one byte
    emu.drop_next(n)            # drop exactly the next n messages
    emu.corrupt_next(n, bit=None)   # flip a bit (given or random) of one random byte, n times
    emu.stall(True/False)       # stop answering and streaming: send() discards, tick() paused;
                                # the host's bytes are still delivered to on_bytes (the device
                                # still hears the host, its answers are lost)
    emu.disconnect()            # close the master: the host sees an I/O error (USB unplug);
                                # tick() keeps running (the device is unplugged, not off)
    emu.counters                # messages sent / dropped / corrupted / suppressed, bytes read

A "message" is one ``send()`` call; subclasses send one packet or ack per call, so the knobs
act on whole device messages. Randomness comes from one ``numpy.random.Generator`` seeded by
``seed`` so a failing test replays exactly.

Private attributes and methods are prefixed ``_pty_`` so that subclasses can use plain private
names without shadowing the base's.

Nothing blocks forever: the serving thread waits in ``select`` for at most ``poll_s`` so that
``stop()`` and ``disconnect()`` take effect within one poll; writes to a host that has stopped
reading give up after ``write_timeout_s`` and count the bytes as overflowed (a real USB-serial
adapter drops them too).
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Self

import numpy as np

from devices.device_clock import DriftingClock, check_clock_ppm
from devices.realtime import request_fifo

#: Longest wait of the serving thread in ``select``: bounds the latency of ``stop()``.
DEFAULT_POLL_S = 0.005
#: How long ``send()`` waits for a host that does not read before dropping the bytes.
DEFAULT_WRITE_TIMEOUT_S = 0.2
#: Bound on ``stop()``: the thread wakes every ``poll_s``, so this only trips on a hung callback.
JOIN_TIMEOUT_S = 2.0
_READ_CHUNK = 4096
_BITS_PER_BYTE = 8


class EmulatorCrashed(RuntimeError):
    """A subclass callback (``on_bytes``/``tick``) raised; the emulator thread ended."""


@dataclass
class EmulatorCounters:
    """What the base did with the traffic (for assertions and diagnostics)."""

    bytes_received: int = 0
    messages_sent: int = 0
    messages_dropped: int = 0
    messages_corrupted: int = 0
    messages_suppressed: int = 0
    """Not sent because the emulator was stalled or disconnected."""
    bytes_overflowed: int = 0
    """Not sent because the host stopped reading for longer than ``write_timeout_s``."""


class PtyEmulator:
    """A device emulator serving the master end of a pty pair from a daemon thread.

    Subclasses override :meth:`on_bytes` (and :meth:`tick` for streaming devices) and answer
    with :meth:`send`. Both callbacks run on the emulator thread, one at a time, so subclass
    state touched only there needs no lock.
    """

    def __init__(
        self,
        *,
        tick_period_s: float | None = None,
        seed: int | None = 0,
        poll_s: float = DEFAULT_POLL_S,
        write_timeout_s: float = DEFAULT_WRITE_TIMEOUT_S,
        clock: Callable[[], float] = time.monotonic,
        clock_ppm: float = 0.0,
        name: str = "emulator",
    ) -> None:
        if tick_period_s is not None and not tick_period_s > 0:
            raise ValueError(f"tick_period_s must be positive, got {tick_period_s!r}")
        if not poll_s > 0:
            raise ValueError(f"poll_s must be positive, got {poll_s!r}")
        self.tick_period_s = tick_period_s
        self.drop_probability = 0.0
        self.corrupt_probability = 0.0
        self.counters = EmulatorCounters()
        self.disconnected = threading.Event()
        """Set once the master end is closed by :meth:`disconnect` (the host sees EOF/EIO)."""
        self.fifo_priority: int | None = None
        """SCHED_FIFO priority of the serving thread (set before :meth:`start`), so that it
        answers in device time on a loaded host; None: the default policy."""
        self.realtime: bool | None = None
        """Whether SCHED_FIFO was granted to the serving thread (None: not asked)."""
        self._pty_poll_s = poll_s
        self._pty_write_timeout_s = write_timeout_s
        self._pty_clock = (
            clock if check_clock_ppm(clock_ppm) == 0 else DriftingClock(clock_ppm, clock)
        )
        self._pty_name = name
        self._pty_rng = np.random.default_rng(seed)
        self._pty_lock = threading.Lock()  # guards the master fd, the fault knobs and the counters
        self._pty_stop = threading.Event()
        self._pty_disconnect_requested = threading.Event()
        self._pty_stalled = False
        self._pty_drop_next = 0
        self._pty_corrupt_next: list[int | None] = []
        self._pty_master: int | None = None
        self._pty_slave: int | None = None
        self._pty_thread: threading.Thread | None = None
        self._pty_path: str | None = None
        self._pty_crash: BaseException | None = None

    # --- to override -------------------------------------------------------------------------

    def on_bytes(self, data: bytes) -> None:
        """Bytes the host wrote, in arrival chunks (not message boundaries). Default: ignore."""

    def tick(self) -> None:
        """Called every ``tick_period_s`` while started and not stalled. Default: nothing."""

    # --- lifecycle ---------------------------------------------------------------------------

    def start(self) -> str:
        """Open the pty pair, start serving it and return the slave path for the host."""
        if self._pty_thread is not None:
            raise RuntimeError(f"{self._pty_name} is already started")
        master, slave = os.openpty()
        # Raw on both ends: no echo, no line discipline, no CR/LF translation, 8-bit clean.
        tty.setraw(master)
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._pty_master, self._pty_slave = master, slave
        # Our copy of the slave fd stays open until stop(): without it the master would read
        # EIO whenever the host has the port closed (before it opens it, between reconnects).
        path = self._pty_path = os.ttyname(slave)
        self._pty_thread = threading.Thread(
            target=self._pty_serve, name=f"{self._pty_name}-pty", daemon=True
        )
        self._pty_thread.start()
        return path

    def stop(self) -> None:
        """Stop the thread and close the pty; re-raises a callback crash as EmulatorCrashed."""
        self._pty_stop.set()
        if self._pty_thread is not None and self._pty_thread is not threading.current_thread():
            self._pty_thread.join(JOIN_TIMEOUT_S)
        with self._pty_lock:
            self._pty_close_master()
            if self._pty_slave is not None:
                os.close(self._pty_slave)
                self._pty_slave = None
        crash, self._pty_crash = self._pty_crash, None
        if crash is not None:
            raise EmulatorCrashed(f"{self._pty_name} crashed: {crash!r}") from crash

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc is None:
            self.stop()
            return
        # Do not mask the exception that is already propagating with an emulator crash.
        with contextlib.suppress(EmulatorCrashed):
            self.stop()

    @property
    def path(self) -> str | None:
        """The slave path ``start`` returned (None before start)."""
        return self._pty_path

    def now(self) -> float:
        """Seconds on the emulator's clock (``time.monotonic`` unless injected, ``clock_ppm``
        fast)."""
        return self._pty_clock()

    # --- output and fault injection ------------------------------------------------------------

    def send(self, data: bytes) -> None:
        """Write one device message to the host, after applying the fault knobs."""
        with self._pty_lock:
            if (
                self._pty_master is None
                or self._pty_stalled
                or self._pty_disconnect_requested.is_set()
            ):
                self.counters.messages_suppressed += 1
                return
            if self._pty_drop_next > 0:
                self._pty_drop_next -= 1
                self.counters.messages_dropped += 1
                return
            if self.drop_probability > 0 and self._pty_rng.random() < self.drop_probability:
                self.counters.messages_dropped += 1
                return
            bit: int | None = None
            corrupt = False
            if self._pty_corrupt_next:
                bit, corrupt = self._pty_corrupt_next.pop(0), True
            elif self.corrupt_probability > 0 and self._pty_rng.random() < self.corrupt_probability:
                corrupt = True
            if corrupt and data:
                data = self._pty_flip_bit(data, bit)
                self.counters.messages_corrupted += 1
            self._pty_write_all(data)
            self.counters.messages_sent += 1

    def drop_next(self, count: int = 1) -> None:
        """Drop exactly the next ``count`` messages (e.g. the next ack)."""
        with self._pty_lock:
            self._pty_drop_next += count

    def corrupt_next(self, count: int = 1, *, bit: int | None = None) -> None:
        """Flip bit ``bit`` (0–7; random if None) of one random byte of each next message."""
        if bit is not None and not 0 <= bit < _BITS_PER_BYTE:
            raise ValueError(f"bit must be 0…7, got {bit!r}")
        with self._pty_lock:
            self._pty_corrupt_next.extend([bit] * count)

    def stall(self, stalled: bool = True) -> None:
        """Stop (or resume) answering and streaming; the host's bytes still reach on_bytes."""
        with self._pty_lock:
            self._pty_stalled = stalled

    @property
    def stalled(self) -> bool:
        """Whether :meth:`stall` is in effect."""
        return self._pty_stalled

    def disconnect(self) -> None:
        """Unplug: the thread closes the master within one poll; the host then gets EIO/EOF.

        ``tick`` keeps running afterwards (its ``send`` calls are suppressed), so a device's
        own timers, such as the RehaStim 2 watchdog, still act on its state.
        """
        self._pty_disconnect_requested.set()

    # --- internals ---------------------------------------------------------------------------

    def _pty_flip_bit(self, data: bytes, bit: int | None) -> bytes:
        out = bytearray(data)
        index = int(self._pty_rng.integers(len(out)))
        chosen = int(self._pty_rng.integers(_BITS_PER_BYTE)) if bit is None else bit
        out[index] ^= 1 << chosen
        return bytes(out)

    def _pty_write_all(self, data: bytes) -> None:
        """Write with a bounded wait; called with the lock held and the master open."""
        assert self._pty_master is not None
        deadline = time.monotonic() + self._pty_write_timeout_s
        view = memoryview(data)
        while view:
            try:
                written = os.write(self._pty_master, view)
            except BlockingIOError:
                written = 0
            except OSError:
                # The pty is going away (stop/disconnect race): the bytes are lost, as on a cable.
                self.counters.bytes_overflowed += len(view)
                return
            view = view[written:]
            if not view:
                return
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self.counters.bytes_overflowed += len(view)
                return
            select.select([], [self._pty_master], [], remaining)

    def _pty_close_master(self) -> None:
        if self._pty_master is not None:
            os.close(self._pty_master)
            self._pty_master = None

    def _pty_serve(self) -> None:
        if self.fifo_priority is not None:
            self.realtime = request_fifo(self.fifo_priority)
        period = self.tick_period_s
        next_tick = None if period is None else time.monotonic() + period
        try:
            while not self._pty_stop.is_set():
                if self._pty_disconnect_requested.is_set() and not self.disconnected.is_set():
                    with self._pty_lock:
                        self._pty_close_master()
                    self.disconnected.set()
                timeout = self._pty_poll_s
                if next_tick is not None:
                    timeout = max(0.0, min(timeout, next_tick - time.monotonic()))
                master = self._pty_master
                if master is None:
                    # Unplugged, not switched off: the device keeps running its ticks (e.g. a
                    # stimulator's own watchdog), its output going nowhere.
                    self._pty_stop.wait(timeout)
                elif select.select([master], [], [], timeout)[0]:
                    data = self._pty_read(master)
                    if data:
                        self.counters.bytes_received += len(data)
                        self.on_bytes(data)
                if next_tick is not None and period is not None and time.monotonic() >= next_tick:
                    if not self._pty_stalled:
                        self.tick()
                    # Keep the raster, but never try to catch up on ticks missed in a stall.
                    next_tick = max(next_tick + period, time.monotonic())
        except BaseException as crash:  # reported by stop(); a daemon thread must not die silently
            self._pty_crash = crash

    def _pty_read(self, master: int) -> bytes:
        try:
            return os.read(master, _READ_CHUNK)
        except BlockingIOError:
            return b""
        except OSError as error:
            # EIO on the master means no slave fd is open; ours always is until stop().
            if error.errno == errno.EIO:
                return b""
            raise
