"""Driver conformance: every driver satisfies its device protocol, and every stimulator session
and every serial sensor behaves the same on its emulated device for what the protocol promises.

The structural checks cover every driver (the RehaStim 1 session in both trigger modes, the
RehaStim 2 session, the simulated stimulator; the framed EMG amplifier and angle encoder, the
fused angle source and the simulated sensors). The behavioural checks run each pty-backed
stimulator session and serial sensor against its byte-exact emulator; what only one device
does stays in its family's test module.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest

from control_core.signals import PulseCommand, PulseMode
from devices.errors import ResolutionError
from devices.framed.driver import FramedAngleEncoder, FramedEmgAmplifier
from devices.fusion.driver import FusedAngleSource
from devices.interfaces import (
    AngleSource,
    DeviceAbsent,
    DeviceState,
    DeviceTimeout,
    EmgAmplifier,
    Stimulator,
)
from devices.pty_emulator import PtyEmulator
from devices.razor.driver import RazorImu
from devices.rehastim1.emulator import AppliedPulse, StimulatorEmulator
from devices.rehastim1.session import RehaStim1Session
from devices.rehastim2 import codec as sm2
from devices.rehastim2.session import RehaStim2Session
from devices.serial_sensor import SerialSensor
from devices.simulated.config import load_subject_config
from devices.simulated.rig import SimulatedRig, make_simulated_rig
from devices.stimulator_session import MAX_ATTEMPTS, CommandCancelled
from tests import budgets
from tests.devices.emulated_devices import (
    CHANNEL_LIST_SESSIONS,
    DETECT_BOUND_S,
    EVERY_SERIAL_SENSOR,
    EVERY_SESSION,
    PERIOD_S,
    STALL_TIMEOUT_S,
    TIMEOUT_S,
    EmulatedSensor,
    EmulatedStimulator,
    Session,
)
from tests.waiting import wait_until

NO_PORT = "/dev/null"


def _simulated_rig() -> SimulatedRig:
    return make_simulated_rig(load_subject_config("nominal"), seed=1)


# --- structure: every driver is its protocol ----------------------------------------------------


def _typed_stimulators() -> list[Stimulator]:
    """Each stimulator driver assigned to the protocol type: a type checker checks the
    assignments structurally, the test below checks the same at run time."""
    rehastim1: Stimulator = RehaStim1Session(NO_PORT)
    rehastim1_host: Stimulator = RehaStim1Session(NO_PORT, trigger="host")
    rehastim2: Stimulator = RehaStim2Session(NO_PORT)
    simulated: Stimulator = _simulated_rig().stimulator
    return [rehastim1, rehastim1_host, rehastim2, simulated]


def _typed_emg_amplifiers() -> list[EmgAmplifier]:
    framed: EmgAmplifier = FramedEmgAmplifier(NO_PORT)
    simulated: EmgAmplifier = _simulated_rig().emg
    return [framed, simulated]


def _typed_angle_sources() -> list[AngleSource]:
    encoder = FramedAngleEncoder(NO_PORT)
    framed: AngleSource = encoder
    fused: AngleSource = FusedAngleSource(encoder, RazorImu(NO_PORT))
    simulated: AngleSource = _simulated_rig().angle
    return [framed, fused, simulated]


def test_every_stimulator_driver_is_a_stimulator_and_none_pulses_outside_update() -> None:
    stimulators = _typed_stimulators()
    assert [type(s).__name__ for s in stimulators] == [
        "RehaStim1Session",
        "RehaStim1Session",
        "RehaStim2Session",
        "SimulatedStimulator",
    ]
    for stimulator in stimulators:
        assert isinstance(stimulator, Stimulator)
        # Every pulse goes through update, which the station feeds from the stimulation guard.
        assert not hasattr(stimulator, "single_pulse")
    assert not hasattr(Stimulator, "single_pulse")
    pty_backed = stimulators[:3]
    assert all(s.state is DeviceState.ABSENT for s in pty_backed)  # nothing opened yet


def test_every_sensor_driver_is_its_protocol() -> None:
    amplifiers = _typed_emg_amplifiers()
    angles = _typed_angle_sources()
    assert all(isinstance(a, EmgAmplifier) for a in amplifiers)
    assert all(isinstance(a, AngleSource) for a in angles)
    # An IMU alone is no angle source: the fused source turns its gyro into one.
    assert not isinstance(RazorImu(NO_PORT), AngleSource)
    assert not isinstance(RehaStim2Session(NO_PORT), EmgAmplifier | AngleSource)


def test_one_pulse_type_keyword_only_from_the_guard_to_what_the_codecs_decode() -> None:
    with pytest.raises(TypeError):
        PulseCommand(200, 20)  # type: ignore[call-arg]  # positional: current and width could swap
    doublet = PulseCommand(current_mA=20, pulse_width_us=300, mode=PulseMode.DOUBLET)
    assert sm2.parse_start_channel_list_mode(bytes([1, 0x01, 0x2C, 20])) == (doublet,)


# --- behaviour: every pty-backed stimulator session on its emulator ------------------------------


def _ids(cases: list[EmulatedStimulator]) -> list[str]:
    return [case.name for case in cases]


@pytest.fixture
def rig(
    request: pytest.FixtureRequest,
) -> Iterator[tuple[EmulatedStimulator, StimulatorEmulator, Session]]:
    """A started emulator and a connected, initialised session (not yet stimulating)."""
    case: EmulatedStimulator = request.param
    emu = case.emulator(seed=1)
    session = case.session(emu.start())
    try:
        session.connect(TIMEOUT_S)
        session.init([1, 2], PERIOD_S, TIMEOUT_S)
        emu.stop_received.clear()  # a connection probe or init may have sent Stop
        yield case, emu, session
    finally:
        session.close()
        emu.stop()


@pytest.mark.parametrize("case", EVERY_SESSION, ids=_ids(EVERY_SESSION))
def test_end_to_end_connect_init_update_stop(case: EmulatedStimulator) -> None:
    applied: list[AppliedPulse] = []
    emu = case.emulator(on_pulse=applied.append)
    try:
        with case.session(emu.start()) as session:
            session.connect(TIMEOUT_S)
            assert session.state is DeviceState.READY
            assert session.init([1, 2], PERIOD_S, TIMEOUT_S) == pytest.approx(PERIOD_S)
            session.update(case.pulses, TIMEOUT_S)
            assert session.state is DeviceState.STIMULATING
            wait_until(lambda: set(emu.last_pulse) == {1, 2})
            for channel, wanted in case.pulses.items():
                delivered = emu.last_pulse[channel]
                assert (delivered.pulse_width_us, delivered.current_mA) == (
                    wanted.pulse_width_us,
                    wanted.current_mA,
                )
            assert applied  # the callback sees every delivered pulse
            session.stop(TIMEOUT_S)
            assert session.state is DeviceState.READY
            assert emu.stop_received.is_set()
            assert not emu.stimulating
        assert session.state is DeviceState.ABSENT
        assert session.counters.unmatched_acks == session.counters.decode_errors == 0
    finally:
        emu.stop()


@pytest.mark.parametrize(
    ("rig", "bad", "argument"),
    [(case, bad, argument) for case in EVERY_SESSION for bad, argument in case.off_grid],
    ids=[
        f"{case.name}-{argument}-{bad}" for case in EVERY_SESSION for bad, argument in case.off_grid
    ],
    indirect=["rig"],
)
def test_values_off_the_resolution_are_refused_not_rounded(
    rig: tuple[EmulatedStimulator, StimulatorEmulator, Session],
    bad: PulseCommand,
    argument: str,
) -> None:
    case, emu, session = rig
    with pytest.raises(ResolutionError) as caught:
        session.update({1: case.pulses[1], 2: bad}, TIMEOUT_S)
    assert caught.value.argument == argument
    assert emu.received(case.pulse_command) == []  # nothing rounded reached the device
    assert emu.stop_received.wait(TIMEOUT_S)  # a refused update ends in Stop


def _silent_connect_s(case: EmulatedStimulator) -> float:
    """Connect with a 0.3 s timeout to a port nothing answers on; how long it took to give up."""
    with PtyEmulator() as silent:
        session = case.session(silent.path)
        start = time.monotonic()
        with pytest.raises(DeviceAbsent, match=case.silence_message):
            session.connect(0.3)
        elapsed_s = time.monotonic() - start
        assert session.state is DeviceState.ABSENT
    return elapsed_s


@pytest.mark.parametrize("case", EVERY_SESSION, ids=_ids(EVERY_SESSION))
def test_silence_is_absent(case: EmulatedStimulator) -> None:
    _silent_connect_s(case)


@pytest.mark.timing
@pytest.mark.parametrize("case", EVERY_SESSION, ids=_ids(EVERY_SESSION))
def test_silence_is_absent_within_the_timeout(case: EmulatedStimulator) -> None:
    assert _silent_connect_s(case) < 0.3 + budgets.CALL_TIMEOUT_OVERSHOOT_S


@pytest.mark.parametrize(
    "rig", CHANNEL_LIST_SESSIONS, ids=_ids(CHANNEL_LIST_SESSIONS), indirect=True
)
def test_one_dropped_ack_is_retried(
    rig: tuple[EmulatedStimulator, StimulatorEmulator, Session],
) -> None:
    case, emu, session = rig
    emu.drop_next_acks(1, "update")
    session.update(case.pulses, TIMEOUT_S)
    assert session.counters.ack_timeouts == 1
    assert session.counters.retries == 1
    assert len(emu.received("update")) == 2  # the identical update, sent again
    assert session.state is DeviceState.STIMULATING


@pytest.mark.timing
@pytest.mark.parametrize("fault", ["dropped acks", "stall"])
@pytest.mark.parametrize(
    "rig", CHANNEL_LIST_SESSIONS, ids=_ids(CHANNEL_LIST_SESSIONS), indirect=True
)
def test_an_unanswered_update_times_out_after_every_attempt_s_deadline(
    rig: tuple[EmulatedStimulator, StimulatorEmulator, Session], fault: str
) -> None:
    case, emu, session = rig
    session.update(case.pulses, TIMEOUT_S)
    if fault == "stall":
        emu.stall()
    else:
        emu.drop_next_acks(MAX_ATTEMPTS, "update")
    start = time.monotonic()
    with pytest.raises(DeviceTimeout):
        session.update(case.pulses, TIMEOUT_S)
    budget_s = MAX_ATTEMPTS * session.ack_deadline_s + budgets.ACK_GIVE_UP_SLACK_S
    assert time.monotonic() - start < budget_s


@pytest.mark.timing
@pytest.mark.parametrize(
    "rig", CHANNEL_LIST_SESSIONS, ids=_ids(CHANNEL_LIST_SESSIONS), indirect=True
)
def test_a_disconnect_is_seen_promptly(
    rig: tuple[EmulatedStimulator, StimulatorEmulator, Session],
) -> None:
    case, emu, session = rig
    session.update(case.pulses, TIMEOUT_S)
    start = time.monotonic()
    emu.disconnect()
    wait_until(lambda: session.state is DeviceState.FAULTED)
    assert time.monotonic() - start < budgets.LINK_LOSS_DETECT_S


def _emergency_stop_behind_a_backlog_s(
    rig: tuple[EmulatedStimulator, StimulatorEmulator, Session],
) -> float:
    """Jump a backlog of queued updates with an emergency stop; the Stop's latency on the wire."""
    case, emu, session = rig
    session.update(case.pulses, TIMEOUT_S)
    emu.drop_next_acks(100, "update")  # the next update stays in flight, the rest queue
    outcomes: list[BaseException | None] = []

    def update(current: int) -> None:
        try:
            session.update(
                {
                    1: PulseCommand(current_mA=current, pulse_width_us=200),
                    2: PulseCommand(current_mA=current, pulse_width_us=200),
                },
                1.0,
            )
            outcomes.append(None)
        except Exception as error:
            outcomes.append(error)

    workers = [threading.Thread(target=update, args=(40 + 2 * i,)) for i in range(10)]
    for worker in workers:
        worker.start()
    wait_until(lambda: len(session._queue) >= 8)  # the backlog
    start = time.monotonic()
    session.emergency_stop()
    emergency = next(c for c in emu.received("stop") if c.t_s >= start)  # not a probe's Stop
    latency_s = emergency.t_s - start
    for worker in workers:
        worker.join(TIMEOUT_S)
    stop_index = emu.commands.index(emergency)
    assert [c for c in emu.commands[stop_index + 1 :] if c.name == "update"] == []
    assert not emu.stimulating
    assert sum(isinstance(e, CommandCancelled) for e in outcomes) >= 8
    assert session.state is DeviceState.READY
    return latency_s


@pytest.mark.parametrize(
    "rig", CHANNEL_LIST_SESSIONS, ids=_ids(CHANNEL_LIST_SESSIONS), indirect=True
)
def test_emergency_stop_jumps_a_backlog_of_queued_updates(
    rig: tuple[EmulatedStimulator, StimulatorEmulator, Session],
) -> None:
    _emergency_stop_behind_a_backlog_s(rig)


@pytest.mark.timing
@pytest.mark.parametrize(
    "rig", CHANNEL_LIST_SESSIONS, ids=_ids(CHANNEL_LIST_SESSIONS), indirect=True
)
def test_emergency_stop_jumps_a_backlog_promptly(
    rig: tuple[EmulatedStimulator, StimulatorEmulator, Session],
) -> None:
    assert _emergency_stop_behind_a_backlog_s(rig) < budgets.EMERGENCY_STOP_ON_WIRE_S


def _stimulate_then_fail(case: EmulatedStimulator, emu: StimulatorEmulator) -> None:
    assert emu.path is not None
    with case.session(emu.path) as session:
        session.connect(TIMEOUT_S)
        session.init([1, 2], PERIOD_S, TIMEOUT_S)
        session.update(case.pulses, TIMEOUT_S)
        emu.stop_received.clear()
        raise RuntimeError("controller bug")


@pytest.mark.parametrize("case", EVERY_SESSION, ids=_ids(EVERY_SESSION))
def test_context_exit_on_an_exception_stops(case: EmulatedStimulator) -> None:
    with case.emulator() as emu:
        with pytest.raises(RuntimeError, match="controller bug"):
            _stimulate_then_fail(case, emu)
        assert emu.stop_received.wait(TIMEOUT_S)
        assert not emu.stimulating


# --- behaviour: every serial sensor on its emulator ----------------------------------------------


@pytest.fixture(params=EVERY_SERIAL_SENSOR, ids=[case.name for case in EVERY_SERIAL_SENSOR])
def streaming(request: pytest.FixtureRequest) -> Iterator[tuple[PtyEmulator, SerialSensor]]:
    """A started emulator and its driver, started with a 0.1 s stall timeout."""
    case: EmulatedSensor = request.param
    emulator = case.emulator(seed=1)
    sensor = case.driver(emulator.start(), stall_timeout_s=STALL_TIMEOUT_S)
    try:
        sensor.start(TIMEOUT_S)
        wait_until(lambda: sensor.state is DeviceState.READY, DETECT_BOUND_S)
        yield emulator, sensor
    finally:
        sensor.stop()
        emulator.stop()


def test_a_stall_is_stalled_and_clears_when_data_flows_again(
    streaming: tuple[PtyEmulator, SerialSensor],
) -> None:
    emulator, sensor = streaming
    emulator.stall(True)
    wait_until(lambda: sensor.state is DeviceState.STALLED, DETECT_BOUND_S)
    emulator.stall(False)
    wait_until(lambda: sensor.state is DeviceState.READY, DETECT_BOUND_S)


def test_a_disconnect_latches_faulted_with_the_reason(
    streaming: tuple[PtyEmulator, SerialSensor],
) -> None:
    emulator, sensor = streaming
    emulator.disconnect()
    wait_until(lambda: sensor.state is DeviceState.FAULTED, DETECT_BOUND_S)
    assert sensor.fault is not None


@pytest.mark.parametrize("case", EVERY_SERIAL_SENSOR, ids=[c.name for c in EVERY_SERIAL_SENSOR])
def test_an_unopenable_port_is_absent(case: EmulatedSensor) -> None:
    sensor = case.driver("/dev/does-not-exist")
    with pytest.raises(DeviceAbsent, match="Cannot open /dev/does-not-exist"):
        sensor.start(0.5)
    assert sensor.state is DeviceState.ABSENT
