"""The bounded retry policy for re-opening a device link after a fault.

A fault latches a device off (FAULTED) and nothing resumes by itself. The *explicit* next step
— initialising the stimulator again, i.e. the clinician's next arming, or restarting a sensor —
re-opens the link: close the faulted port, then up to :data:`RECONNECT_ATTEMPTS` attempts to open
it and run the device's handshake, :data:`RECONNECT_PAUSE_S` apart, all within the caller's
timeout. A device that was unplugged or whose emulator restarted (under the same port name)
is then back without restarting the server; one that is still gone fails with the last
attempt's typed error (DeviceAbsent, WrongDevice, …), and the next explicit step tries again.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from devices.interfaces import DeviceError, DeviceTimeout

RECONNECT_ATTEMPTS = 3
RECONNECT_PAUSE_S = 0.1


def retry_open(open_once: Callable[[float], None], timeout_s: float, what: str) -> None:
    """Call ``open_once(remaining timeout)`` until it succeeds, at most RECONNECT_ATTEMPTS times
    within ``timeout_s``; re-raises the last attempt's DeviceError."""
    deadline = time.monotonic() + timeout_s
    last: DeviceError | None = None
    for attempt in range(1, RECONNECT_ATTEMPTS + 1):
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            break
        try:
            open_once(remaining)
        except DeviceError as error:
            last = error
        else:
            return
        if attempt < RECONNECT_ATTEMPTS:
            time.sleep(min(RECONNECT_PAUSE_S, max(0.0, deadline - time.monotonic())))
    if last is not None:
        raise last
    raise DeviceTimeout(f"no time left to reconnect {what} (timeout {timeout_s:.3f} s)")
