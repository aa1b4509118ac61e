"""Station configuration: validation with errors naming the key, the default, the factory."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from control_core.signals import PulseCommand
from devices.framed.codec import EMG_INT24_2CH_4KHZ, load_frame_spec
from devices.framed.driver import FramedAngleEncoder, FramedEmgAmplifier
from devices.fusion.driver import FusedAngleSource
from devices.interfaces import DeviceState
from devices.razor.driver import RazorImu, RazorMode
from devices.razor.emulator import RazorEmulator
from devices.rehastim1.session import RehaStim1Session
from devices.rehastim2.session import RehaStim2Session
from devices.simulated.rig import SimulatedRig
from devices.station import (
    DEFAULT_CONFIG,
    DriverUnavailable,
    StationConfigError,
    build_station,
    load_station_config,
    station_config_from_mapping,
)

STATIONS = Path(__file__).parent.parent / "data" / "stations"
DEVICE_DATA = Path(__file__).parent.parent / "data" / "devices"


def test_default_and_empty_file_are_all_simulated(tmp_path: Path) -> None:
    assert all(role.driver == "simulated" for role in DEFAULT_CONFIG.roles)
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    config = load_station_config(empty)
    assert config.roles == DEFAULT_CONFIG.roles
    assert config.subject == "nominal"


def test_lab_example_is_valid() -> None:
    config = load_station_config(STATIONS / "lab.toml")
    assert config.stimulator.driver == "sciencemode2"
    assert config.emg.spec is EMG_INT24_2CH_4KHZ
    assert config.emg.baud_rate == 460800
    assert config.imu.mode is RazorMode.BINARY
    assert config.angle_encoder.port == "/dev/ttyUSB3"


@pytest.mark.parametrize(
    ("data", "key", "message"),
    [
        ({"stimulatr": {}}, "stimulatr", "unknown table"),
        (
            {"imu": {"driver": "razor", "port": "/dev/x", "baudrate": 1}},
            "imu.baudrate",
            "unknown key",
        ),
        ({"emg": {"driver": "cyton"}}, "emg.driver", "unknown driver 'cyton'"),
        ({"emg": {"driver": "framed-emg:nope"}}, "emg.driver", "unknown frame spec 'nope'"),
        ({"emg": {"driver": "razor", "port": "/dev/x"}}, "emg.driver", "unknown driver"),
        ({"stimulator": {"driver": "sciencemode1"}}, "stimulator.port", "needs the serial port"),
        ({"emg": {"driver": "simulated", "port": "/dev/x"}}, "emg.port", "takes no port"),
        ({"stimulator": {"driver": "emulated", "emulator": "p24"}}, "stimulator.emulator", "p24"),
        ({"imu": {"driver": "razor", "port": "/x", "mode": "hex"}}, "imu.mode", "binary, text"),
        ({"imu": {"driver": "none", "gyro_axis": "q"}}, "imu.gyro_axis", "x, y or z"),
        ({"emg": {"driver": "emulated", "baud_rate": -1}}, "emg.baud_rate", "positive"),
        ({"simulated": {"seed": "1"}}, "simulated.seed", "integer"),
        ({"imu": {"driver": "razor", "port": "/x"}}, "imu.driver", 'must be "simulated"'),
        ({"angle_encoder": {"driver": "emulated"}}, "imu.driver", "cannot be fused"),
        (
            {"stimulator": {"driver": "sciencemode1", "port": "/x", "trigger": "external"}},
            "stimulator.trigger",
            "unknown trigger 'external'; allowed: device, host",
        ),
        (
            {"stimulator": {"driver": "sciencemode2", "port": "/x", "trigger": "host"}},
            "stimulator.trigger",
            "only for the ScienceMode 1 stimulator",
        ),
        (
            {"stimulator": {"driver": "emulated", "emulator": "rehastim2", "trigger": "host"}},
            "stimulator.trigger",
            "only for the ScienceMode 1 stimulator",
        ),
    ],
)
def test_invalid_configs_name_the_key(data: dict, key: str, message: str) -> None:
    with pytest.raises(StationConfigError, match=message) as caught:
        station_config_from_mapping(data)
    assert caught.value.key == key
    assert str(caught.value).startswith(f"{key}: ")


def test_unreadable_and_malformed_files(tmp_path: Path) -> None:
    with pytest.raises(StationConfigError, match="cannot read"):
        load_station_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[emg\n")
    with pytest.raises(StationConfigError, match="not valid TOML"):
        load_station_config(bad)


def test_factory_builds_the_simulated_rig() -> None:
    with build_station(load_station_config(STATIONS / "simulated.toml")) as devices:
        assert isinstance(devices.rig, SimulatedRig)
        assert devices.stimulator is devices.rig.stimulator
        assert devices.emg is devices.rig.emg
        assert devices.angle is devices.rig.angle
        assert devices.emulators == []


def test_factory_builds_real_drivers_without_touching_the_ports() -> None:
    with build_station(load_station_config(STATIONS / "lab.toml")) as devices:
        assert isinstance(devices.stimulator, RehaStim2Session)
        assert isinstance(devices.emg, FramedEmgAmplifier)
        assert isinstance(devices.imu, RazorImu)
        assert isinstance(devices.encoder, FramedAngleEncoder)
        assert isinstance(devices.angle, FusedAngleSource)
        assert devices.rig is None
        assert devices.emg.state is DeviceState.ABSENT  # constructed, not started


def test_factory_starts_emulators_for_emulated_roles() -> None:
    with build_station(load_station_config(STATIONS / "emulated.toml")) as devices:
        assert sorted(r.role for r in devices.emulators) == [
            "angle_encoder",
            "emg",
            "imu",
            "stimulator",
        ]
        assert devices.port_of("emg").startswith("/dev/")
        devices.angle.start(2.0)
        sample = devices.angle.read(0.5)
        assert abs(sample.theta_rad) <= 0.55  # the emulators' built-in ±0.5 rad sine
        devices.emg.start(2.0)
        frames = devices.emg.read_frames(0.3)
        assert all(frame is not None for frame in frames.frames)
    assert devices.emulators == []


def test_encoder_alone_when_the_imu_is_none() -> None:
    config = station_config_from_mapping(
        {"imu": {"driver": "none"}, "angle_encoder": {"driver": "emulated"}}
    )
    with build_station(config) as devices:
        assert devices.imu is None
        assert isinstance(devices.angle, FramedAngleEncoder)


def test_subject_driven_example_is_valid() -> None:
    config = load_station_config(STATIONS / "emulated_subject.toml")
    assert config.emulated_subject == "nominal"
    assert config.emulated_seed == 3
    assert config.imu.gyro_axis == "-y"
    assert all(role.kind == "emulated" for role in config.roles)


@pytest.mark.parametrize(
    ("data", "key", "message"),
    [
        ({"emulated": {"subjct": "nominal"}}, "emulated.subjct", "unknown key"),
        ({"emulated": {"seed": 1.5}}, "emulated.seed", "integer"),
        ({"emulated": {"subject": ""}}, "emulated.subject", "preset name or a file path"),
        ({"emulated": {"subject": "nominal"}}, "stimulator.driver", 'must be "emulated"'),
        (
            {
                "emulated": {"subject": "nominal"},
                "stimulator": {"driver": "emulated"},
                "emg": {"driver": "emulated"},
                "imu": {"driver": "razor", "port": "/dev/x"},
                "angle_encoder": {"driver": "emulated"},
            },
            "imu.driver",
            'may also be "none"',
        ),
    ],
)
def test_invalid_emulated_tables_name_the_key(data: dict, key: str, message: str) -> None:
    with pytest.raises(StationConfigError, match=message) as caught:
        station_config_from_mapping(data)
    assert caught.value.key == key


def test_runtime_devices_for_every_kind_of_station() -> None:
    # The lab's framed amplifier streams each pulse's frame on the RehaStim's clock, so its
    # ticks can follow the frames; the simulated subject answers each read at once.
    for name, stimulus_locked in (("simulated.toml", False), ("lab.toml", True)):
        with build_station(load_station_config(STATIONS / name)) as devices:
            runtime = devices.runtime()
            assert runtime == (
                devices.stimulator,
                devices.emg,
                devices.angle,
                (1, 2),
                stimulus_locked,
            )
            assert runtime.channels == devices.channels == (1, 2)
    # ScienceMode 1's host trigger: the host's ticks time the pulses themselves.
    host_triggered = station_config_from_mapping(
        {
            "stimulator": {"driver": "sciencemode1", "port": "/dev/null", "trigger": "host"},
            "emg": {"driver": "framed-emg:generic-emg-int24-2ch-4k", "port": "/dev/null"},
        }
    )
    with build_station(host_triggered) as devices:
        assert not devices.runtime().stimulus_locked_emg
    config = station_config_from_mapping({"stimulator": {"driver": "emulated"}})
    with build_station(config) as devices:
        devices.stimulator = None  # as when its session could not be built
        devices.unavailable["stimulator"] = "not installed"
        with pytest.raises(DriverUnavailable, match="stimulator: not installed"):
            devices.runtime()


def test_frame_spec_files_are_accepted_relative_to_the_station_file(tmp_path: Path) -> None:
    spec_file = DEVICE_DATA / "emg_int16_2ch_4k.toml"
    (tmp_path / "specs").mkdir()
    (tmp_path / "specs" / "emg.toml").write_text(spec_file.read_text())
    station = tmp_path / "station.toml"
    station.write_text(
        '[emg]\ndriver = "framed-emg:specs/emg.toml"\nport = "/dev/ttyUSB1"\n'
        f'[angle_encoder]\ndriver = "framed-angle:{DEVICE_DATA / "angle_deg_float32.toml"}"\n'
        'port = "/dev/ttyUSB3"\n[imu]\ndriver = "none"\n'
    )
    config = load_station_config(station)
    assert config.emg.spec == load_frame_spec(spec_file)
    assert config.emg.spec is not None
    assert config.emg.spec.name == "example-emg-int16-2ch-4k"
    assert config.angle_encoder.spec is not None
    assert config.angle_encoder.spec.unit == "deg"
    (tmp_path / "specs" / "emg.toml").write_text(spec_file.read_text() + "\nsamples = 3\n")
    with pytest.raises(StationConfigError, match="samples: unknown key") as caught:
        load_station_config(station)
    assert caught.value.key == "emg.driver"
    assert "emg.toml" in str(caught.value)
    station.write_text('[emg]\ndriver = "framed-emg:nope"\nport = "/dev/x"\n')
    with pytest.raises(StationConfigError, match=r"or a spec file path ending in \.toml"):
        load_station_config(station)


def test_subject_driven_station_wires_one_subject() -> None:
    with build_station(load_station_config(STATIONS / "emulated_subject.toml")) as devices:
        assert devices.drive is not None
        assert devices.rig is None
        razor = next(r.emulator for r in devices.emulators if r.role == "imu")
        assert isinstance(razor, RazorEmulator)
        assert razor.gyro_axis == "-y"
        assert razor.signal == devices.drive.joint
        devices.angle.start(2.0)
        deadline = time.monotonic() + 1.0
        while devices.drive.idle_steps < 3:  # not stimulated: time runs with zero pulses
            assert time.monotonic() < deadline, "the subject did not evolve without stimulation"
            # The subject rests at its initial angle (nominal: 0 rad).
            assert devices.angle.read(0.5).theta_rad == pytest.approx(0.0, abs=0.01)


def test_sciencemode1_trigger_is_selected_by_the_config() -> None:
    real = {"stimulator": {"driver": "sciencemode1", "port": "/dev/ttyUSB0", "trigger": "host"}}
    config = station_config_from_mapping(real)
    assert config.stimulator.trigger == "host"
    with build_station(config) as devices:
        assert isinstance(devices.stimulator, RehaStim1Session)
        assert devices.stimulator.trigger == "host"
        assert devices.stimulator.state is DeviceState.ABSENT  # constructed, not connected
    default = {"stimulator": {"driver": "sciencemode1", "port": "/dev/ttyUSB0"}}
    with build_station(station_config_from_mapping(default)) as devices:
        assert isinstance(devices.stimulator, RehaStim1Session)
        assert devices.stimulator.trigger == "device"

    emulated = {"stimulator": {"driver": "emulated", "emulator": "rehastim1", "trigger": "host"}}
    with build_station(station_config_from_mapping(emulated)) as devices:
        stimulator = devices.stimulator
        assert isinstance(stimulator, RehaStim1Session)
        stimulator.connect(2.0)
        assert stimulator.init([1, 2], 0.036, 2.0) == 0.036  # host period, no channel list
        stimulator.update(
            {
                1: PulseCommand(current_mA=20, pulse_width_us=200),
                2: PulseCommand(current_mA=16, pulse_width_us=250),
            },
            2.0,
        )
        assert stimulator.state is DeviceState.STIMULATING
