"""Lost sensors are re-opened when the next session begins; stale reports do not carry over.

The EMG amplifier is the real framed driver on its byte-level emulator behind a symlink (as a
station file names a port): the emulator is killed, the driver reports the fault, and the next
session of the same station re-opens it once the emulator is back under the same name, or is
refused naming the amplifier while it is not. A stimulator report queued while no session ran
(the ``link_lost`` of a device process that died between sessions) does not fault the next
session, while one reported during a session still does. Through the REST API, arming a
session while a sensor stays lost is a 409 naming it, and arming again once it is back works.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy.engine import URL

from control_core.pipeline import PipelineConfig
from devices.framed.codec import EMG_INT24_2CH_4KHZ
from devices.framed.emg_emulator import EmgEmulator
from devices.interfaces import DeviceAbsent, DeviceEvent, DeviceState, EmgAmplifier, EmgFrames
from devices.simulated import load_subject_config
from devices.station import station_config_from_mapping
from server.api import create_app
from server.runtime.sensor_recovery import SensorNotRecovered
from server.runtime.tick import StationDevices
from server.safety.events import EventKind, SafetyEvent
from server.safety.limits import ChannelLimits
from server.safety.supervisor import FaultKind, SupervisorConfig
from server.security import Role
from server.simulation import true_parameters
from server.station_service import RuntimePlan, Station
from tests.devices.emulated_devices import DETECT_BOUND_S
from tests.server.api_settings import settings_for
from tests.server.device_wrappers import SpyStimulator
from tests.server.station_api import Wiring, logged_in
from tests.waiting import wait_until

LIMITS = ChannelLimits(
    max_current_mA=20.0,
    max_pulse_width_us=300.0,
    max_charge_nC=6000.0,
    max_current_slew_mA_per_pulse=2.0,
    max_pulse_width_slew_us_per_pulse=20.0,
)


def _plan() -> RuntimePlan:
    parameters = true_parameters(load_subject_config("nominal"))
    return RuntimePlan(
        PipelineConfig(parameters=parameters),
        {1: LIMITS, 2: LIMITS},
        SupervisorConfig.for_plant(parameters.plant),
    )


def _point(link: Path, target: str) -> None:
    link.unlink(missing_ok=True)
    link.symlink_to(target)


def _kinds(events: list[SafetyEvent]) -> list[EventKind]:
    return [event.kind for event in events]


def test_a_station_reopens_its_restarted_emg_amplifier_for_the_next_session(
    tmp_path: Path,
) -> None:
    link = tmp_path / "emg"
    first, second = EmgEmulator(seed=1), EmgEmulator(seed=2)
    _point(link, first.start())
    config = station_config_from_mapping(
        {"emg": {"driver": f"framed-emg:{EMG_INT24_2CH_4KHZ.name}", "port": str(link)}}
    )
    station = Station.from_config("emg-reconnect", config, virtual=True)
    emg = station.devices.emg
    try:
        station.begin(1, _plan())
        first.disconnect()  # the amplifier's process dies: the host's port breaks
        wait_until(lambda: emg.state is DeviceState.FAULTED, DETECT_BOUND_S)
        station.end("session 1 over")
        first.stop()
        # Still gone: the next session is refused, naming the amplifier and the port's error.
        link.unlink()
        with pytest.raises(
            SensorNotRecovered, match=f"EMG amplifier was faulted.*Cannot open {link}"
        ):
            station.begin(2, _plan())
        assert emg.state is DeviceState.ABSENT
        assert station.view is not None
        assert station.view.session_id == 1
        # Back under the same name: the next session re-opens it and arms, no server restart.
        _point(link, second.start())
        runtime = station.begin(3, _plan())
        assert emg.state is DeviceState.READY
        station.apply(runtime.arm("clin"))
        assert station.view is not None
        assert station.view.session_id == 3
        assert EventKind.ARMED in _kinds(list(station.view.events))
    finally:
        station.close("test over")
        first.stop()
        second.stop()


def test_a_stimulator_report_queued_between_sessions_does_not_fault_the_next_one() -> None:
    spies: list[SpyStimulator] = []

    def spy(devices: StationDevices) -> StationDevices:
        spies.append(SpyStimulator(devices.stimulator))
        return StationDevices(spies[0], devices.emg, devices.angle, devices.channels)

    station = Station.from_config("stale-report", virtual=True, wrap_devices=spy)
    stimulator = spies[0]
    lost = DeviceEvent(0.0, "link_lost", "the link to the stimulator was lost")
    try:
        station.begin(1, _plan())
        station.end("session 1 over")
        stimulator.pending_events.append(lost)  # reported while no session runs
        runtime = station.begin(2, _plan())
        station.apply(runtime.arm("clin"))
        station.run_virtual(max_ticks=3)
        assert runtime.supervisor.armed
        assert runtime.supervisor.faults == ()
        # The same report during the session latches stimulation off.
        stimulator.pending_events.append(lost)
        station.run_virtual(max_ticks=1)
        assert not runtime.supervisor.armed
        assert [fault.kind for fault in runtime.supervisor.faults] == [FaultKind.DEVICE_EVENT]
    finally:
        station.close("test over")


class LosableEmg:
    """An EMG wrapper whose device can be declared lost (FAULTED, and it cannot be opened)."""

    def __init__(self, inner: EmgAmplifier) -> None:
        self.inner = inner
        self.lost: str | None = None
        """Why the amplifier cannot be opened, or None (it behaves as the inner one)."""

    @property
    def state(self) -> DeviceState:
        return DeviceState.FAULTED if self.lost is not None else self.inner.state

    @property
    def sample_rate_hz(self) -> float:
        return self.inner.sample_rate_hz

    def start(self, timeout_s: float) -> None:
        if self.lost is not None:
            raise DeviceAbsent(self.lost)
        self.inner.start(timeout_s)

    def read_frames(self, timeout_s: float) -> EmgFrames:
        return self.inner.read_frames(timeout_s)

    def stop(self) -> None:
        self.inner.stop()


def test_arming_while_a_sensor_stays_lost_is_a_409_naming_it(tmp_path: Path) -> None:
    emg: list[LosableEmg] = []
    wiring = Wiring()

    def wrap(devices: StationDevices) -> StationDevices:
        emg.append(LosableEmg(devices.emg))
        wrapped = wiring.wrap(devices)
        return StationDevices(wrapped.stimulator, emg[0], wrapped.angle, wrapped.channels)

    url = URL.create("sqlite", database=str(tmp_path / "fes.sqlite3"))
    station = Station.from_config("lost-emg", virtual=True, wrap_devices=wrap)
    app = create_app(settings_for(tmp_path, url), station=station)
    for api in logged_in(app, wiring):
        session_id = api.session(api.subject())
        emg[0].lost = "Cannot open /dev/ttyEMG for the EMG amplifier (no such file)"
        refused = api.post(f"/sessions/{session_id}/arm", Role.CLINICIAN)
        assert refused.status_code == 409, refused.text
        assert "EMG amplifier was faulted" in refused.text
        assert "Cannot open /dev/ttyEMG" in refused.text
        assert api.ok(api.get(f"/sessions/{session_id}"))["state"] == "created"
        emg[0].lost = None  # back: the same session arms
        armed = api.ok(api.post(f"/sessions/{session_id}/arm", Role.CLINICIAN))
        assert armed["state"] == "armed"
