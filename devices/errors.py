"""Error types raised by the device codecs (ScienceMode 1/2, Razor IMU, framed serial streams).

Two families, both ``ValueError`` subclasses so that callers validating user input can catch
one type:

- :class:`ArgumentRangeError` — the *host* asked a codec or driver to build a command the device
  does not accept (a programming or configuration error; fix the caller, never retry);
  :class:`ResolutionError` is the case of a value off the device's resolution.
- :class:`FrameError` — bytes *received* from a device (or handed to a decoder) do not form a valid
  frame. Incremental decoders never raise it: they return error records instead, because line
  noise is an expected event on a serial link, not an exception.

Link errors are the device interfaces' (:mod:`devices.interfaces`): every error opening or
configuring a port is ``DeviceAbsent`` (:mod:`devices.serial_port`), too many decode errors on a
running link are ``FAULTED`` (:mod:`devices.decode_error_limit`).
"""

from __future__ import annotations


class ProtocolError(ValueError):
    """Base class of every device-protocol error in :mod:`devices`."""


class ArgumentRangeError(ProtocolError):
    """A command argument is outside the range the device or protocol accepts.

    ``argument`` names the offending argument, ``allowed`` states the accepted range in words
    (with units) and ``value`` is what was passed, so a CLI, API or UI can point at the field.
    """

    def __init__(self, argument: str, value: object, allowed: str, hint: str = "") -> None:
        message = f"{argument}={value!r} is not allowed; allowed: {allowed}"
        if hint:
            message += f". {hint}"
        super().__init__(message)
        self.argument = argument
        self.value = value
        self.allowed = allowed


class ResolutionError(ArgumentRangeError):
    """A command value lies within the device's range but not on its resolution (e.g. 25 mA
    for a stimulator with 2 mA steps): drivers refuse it rather than round it past a limit."""


class FrameError(ProtocolError):
    """Received bytes do not form a valid frame (wrong start/stop byte, length, field value).

    The message says which check failed; the caller should discard the frame, count the error
    and resynchronise (the device session decides when too many errors make a fault).
    """


class ChecksumError(FrameError):
    """A received frame is well delimited but its checksum does not match its content."""
