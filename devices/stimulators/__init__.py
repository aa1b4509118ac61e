"""Device sessions: the Hasomed RehaStim stimulators behind devices.interfaces.Stimulator.

- :class:`RehaStim1Session` — ScienceMode 1 (RehaStim 1), :mod:`devices.stimulators.sciencemode1`
- :class:`RehaStim2Session` — ScienceMode 2 (RehaStim 2), :mod:`devices.stimulators.sciencemode2`

Both open their port with ``serial.serial_for_url`` (a device path, a pty from
:mod:`devices.emulators`, or any pyserial URL) and share the lifecycle of
:mod:`devices.stimulators._session`: one session thread owning the port, acks matched with
deadlines, a priority Stop path that jumps the queue, typed states and errors, and Stop on every
exit path (``with session:``, ``close``, a failed update, garbage collection and interpreter exit).
"""

from devices.stimulators._session import CommandCancelled, CommandRejected, SessionCounters
from devices.stimulators.sciencemode1 import RehaStim1Session
from devices.stimulators.sciencemode2 import RehaStim2Session

__all__ = [
    "CommandCancelled",
    "CommandRejected",
    "RehaStim1Session",
    "RehaStim2Session",
    "SessionCounters",
]
