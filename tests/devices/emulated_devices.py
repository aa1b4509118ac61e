"""The pty-backed stimulator sessions and serial sensors with their byte-exact emulators, and
what differs between the devices: shared by the conformance suite and the link-fault tests."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from control_core.signals import PulseCommand
from devices.framed.angle_emulator import AngleEncoderEmulator
from devices.framed.driver import FramedAngleEncoder, FramedEmgAmplifier
from devices.framed.emg_emulator import EmgEmulator
from devices.pty_emulator import PtyEmulator
from devices.razor.driver import RazorImu
from devices.razor.emulator import RazorEmulator
from devices.rehastim1.emulator import RehaStim1Emulator, StimulatorEmulator
from devices.rehastim1.session import RehaStim1Session
from devices.rehastim2.emulator import RehaStim2Emulator
from devices.rehastim2.session import RehaStim2Session
from devices.serial_sensor import SerialSensor

Session = RehaStim1Session | RehaStim2Session

TIMEOUT_S = 2.0
PERIOD_S = 0.036


@dataclass(frozen=True)
class EmulatedStimulator:
    """One stimulator session and its emulator, with what differs between the devices."""

    name: str
    emulator: Callable[..., StimulatorEmulator]
    session: Callable[[str], Session]
    pulses: dict[int, PulseCommand]
    """Pulses on the device's grid for channels 1 and 2."""
    off_grid: tuple[tuple[PulseCommand, str], ...]
    """Channel-2 pulses off the device's resolution, and the argument the refusal names."""
    silence_message: str
    """What DeviceAbsent tells the user when nothing answers."""
    pulse_command: str
    """The emulator's name for the command that carries pulses."""


REHASTIM1 = EmulatedStimulator(
    name="rehastim1",
    emulator=RehaStim1Emulator,
    session=RehaStim1Session,
    pulses={
        1: PulseCommand(current_mA=20, pulse_width_us=200),
        2: PulseCommand(current_mA=16, pulse_width_us=250),
    },
    off_grid=(
        (
            PulseCommand(current_mA=21, pulse_width_us=200),
            "pulses[2].current_mA",
        ),  # odd: the RehaStim 1 has 2 mA steps
        (PulseCommand(current_mA=24.6, pulse_width_us=200), "pulses[2].current_mA"),
        (PulseCommand(current_mA=20, pulse_width_us=203.25), "pulses[2].pulse_width_us"),
    ),
    silence_message="ScienceMode is active",
    pulse_command="update",
)
REHASTIM1_HOST = EmulatedStimulator(
    name="rehastim1-host",
    emulator=RehaStim1Emulator,
    session=lambda port: RehaStim1Session(port, trigger="host"),
    pulses=REHASTIM1.pulses,
    off_grid=REHASTIM1.off_grid,
    silence_message=REHASTIM1.silence_message,
    pulse_command="single_pulse",
)
REHASTIM2 = EmulatedStimulator(
    name="rehastim2",
    emulator=RehaStim2Emulator,
    session=RehaStim2Session,
    pulses={
        1: PulseCommand(current_mA=20, pulse_width_us=200),
        2: PulseCommand(current_mA=15, pulse_width_us=250),
    },
    off_grid=(
        (
            PulseCommand(current_mA=24.6, pulse_width_us=200),
            "pulses[2].current_mA",
        ),  # the 24.6 mA x 203.25 us
        (PulseCommand(current_mA=24, pulse_width_us=203.25), "pulses[2].pulse_width_us"),
    ),
    silence_message="switched on",
    pulse_command="update",
)
EVERY_SESSION = [REHASTIM1, REHASTIM1_HOST, REHASTIM2]
CHANNEL_LIST_SESSIONS = [REHASTIM1, REHASTIM2]
"""The sessions that queue channel-list updates behind acks (host-triggered pulses are never
resent and have their own tests in the RehaStim 1 module)."""


#: Bound on detecting a fault: a stall timeout of 0.1 s plus generous scheduling slack.
DETECT_BOUND_S = 1.0
STALL_TIMEOUT_S = 0.1


@dataclass(frozen=True)
class EmulatedSensor:
    """One serial sensor driver and the emulator of its device."""

    name: str
    emulator: Callable[..., PtyEmulator]
    driver: Callable[..., SerialSensor]


EVERY_SERIAL_SENSOR = [
    EmulatedSensor("emg", EmgEmulator, FramedEmgAmplifier),
    EmulatedSensor("angle-encoder", AngleEncoderEmulator, FramedAngleEncoder),
    EmulatedSensor("razor", RazorEmulator, RazorImu),
]
