"""Opening a serial port: every way it can fail becomes :class:`~devices.interfaces.DeviceAbsent`.

``serial.serial_for_url`` opens *and configures* the port, and each step has its own error type:
``serial.SerialException`` (no such port, busy), ``OSError`` (permissions, a vanished USB
device), ``ValueError`` (a setting the handler refuses) and, on POSIX, ``termios.error`` from
``tcsetattr``, which is no ``OSError`` subclass. Drivers catch :data:`PORT_ERRORS` and say in
one line which port failed and what to check, so ``fes-station devices check`` and ``serve``
report the device instead of dying with a traceback.

Some pseudo-terminal implementations refuse ``tcsetattr`` with EINVAL when it changes the parity
at an unchanged baud rate (they do not emulate parity and silently drop it when the baud rate
changes too). A port left at its last session's settings then fails on the second open, as an
emulator's port does on a second ``devices check``. :func:`open_port` retries such a refusal
once by opening at another baud rate and then switching to the wanted one, which those ptys
accept and which is harmless on a real adapter.
"""

from __future__ import annotations

from typing import Any

import serial

from devices.interfaces import DeviceAbsent

try:
    import termios

    _TERMIOS_ERRORS: tuple[type[Exception], ...] = (termios.error,)
except ImportError:  # not POSIX: pyserial's Windows backend raises SerialException only
    _TERMIOS_ERRORS = ()

PORT_ERRORS: tuple[type[Exception], ...] = (
    serial.SerialException,
    OSError,
    ValueError,
    *_TERMIOS_ERRORS,
)
"""Everything opening, configuring, reading or writing a port may raise."""

#: The baud rate of the retry's first step; any rate other than the wanted one works.
_DETOUR_BAUD_RATES = (9600, 19200)


def open_port(url: str, settings: dict[str, Any], device: str) -> serial.Serial:
    """Open and configure ``url``; raises DeviceAbsent naming ``device`` on any port error."""
    try:
        try:
            return serial.serial_for_url(url, **settings)
        except _TERMIOS_ERRORS:
            return _open_by_detour(url, settings)
    except PORT_ERRORS as error:
        raise DeviceAbsent(
            f"Cannot open {url} for the {device} ({type(error).__name__}: {error}). Check that "
            "it is switched on, that its USB cable is plugged in, that the port name is right "
            "and that this user may open it (group dialout)."
        ) from error


def _open_by_detour(url: str, settings: dict[str, Any]) -> serial.Serial:
    wanted = settings.get("baudrate", 9600)
    detour = next(rate for rate in _DETOUR_BAUD_RATES if rate != wanted)
    port = serial.serial_for_url(url, do_not_open=True, **{**settings, "baudrate": detour})
    port.open()
    try:
        port.baudrate = wanted
    except BaseException:
        port.close()
        raise
    return port
