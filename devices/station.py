"""Station configuration: which driver and port serve each device role, and building them.

A station is four roles — ``stimulator``, ``emg``, ``imu``, ``angle_encoder`` — each served by
a driver chosen in a TOML file (as in BrainFlow: simulation and emulation are ordinary
devices chosen by configuration, never a code path in the runtime)::

    [stimulator]
    driver = "sciencemode2"          # simulated | emulated | sciencemode1 | sciencemode2
    port = "/dev/ttyUSB0"
    trigger = "host"                 # optional, ScienceMode 1 only: device (default) | host

    [emg]
    driver = "framed-emg:generic-emg-int24-2ch-4k"   # simulated | emulated | framed-emg:<spec>
    port = "/dev/ttyUSB1"            # <spec>: a built-in name, or a spec TOML file (*.toml)
    baud_rate = 460800               # optional; default per driver

    [imu]
    driver = "razor"                 # simulated | emulated | razor | none
    port = "/dev/ttyUSB2"
    mode = "binary"                  # optional: binary | text
    gyro_axis = "z"                  # optional: the gyro axis on the joint axis, e.g. "-y"

    [angle_encoder]
    driver = "framed-angle:generic-angle-encoder-int16-200hz"
    port = "/dev/ttyUSB3"

    [simulated]                      # the virtual subject behind every "simulated" role
    subject = "nominal"              # a preset of devices.simulated, or a TOML/JSON file
    seed = 0

    [emulated]                       # what the byte-level emulators of "emulated" roles play
    subject = "nominal"              # optional: one virtual subject drives them all
    seed = 0                         # seeds the emulators' noise (and that subject)

A role left out is ``simulated``; an empty file (and :data:`DEFAULT_CONFIG`) is the all-simulated
station. ``emulated`` starts the role's byte-level emulator (:mod:`devices.emulator_registry`)
on a pty and connects the real driver to it (the stimulator picks its emulator with
``emulator = "rehastim1" | "rehastim2"``). ``stimulator.trigger`` selects the ScienceMode 1
session's trigger (``driver = "sciencemode1"``, or ``"emulated"`` with ``emulator =
"rehastim1"``): ``"device"`` = channel-list mode, ``"host"`` = host-triggered single pulses
(:mod:`devices.rehastim1.session`). Without ``emulated.subject`` the emulators play
built-in signals (a ±0.5 rad sine, fixed M-waves on their own 36 ms raster); with it every role
must be emulated (``imu`` may be ``none``) and one virtual subject closes the loop through the
real drivers: the emulated stimulator's pulses drive it, the EMG emulator streams its eEMG
under the triggers of the same pulses, the encoder and Razor emulators its angle and rate
(:mod:`devices.subject_drive`). Real drivers need ``port``; a frame-spec file path is
relative to the station file. Unknown tables and keys are errors that name the key. The joint
angle is the encoder fused with the IMU gyro (``imu.driver = "none"``: the encoder alone); the
simulated angle needs a simulated IMU.

:func:`build_station` returns :class:`StationDevices` for every kind of configuration;
:meth:`StationDevices.runtime` gives the four things the control runtime needs
(``server.runtime.tick.StationDevices(*devices.runtime())``).
"""

from __future__ import annotations

import contextlib
import importlib
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, NamedTuple, Self, overload

from devices.emulator_registry import ROLES, RunningEmulator, start_emulators, stop_emulators
from devices.framed.spec import (
    BUILTIN_SPECS,
    FrameSpec,
    FrameSpecFileError,
    builtin_spec,
    load_frame_spec,
)
from devices.interfaces import AngleSource, EmgAmplifier, Stimulator
from devices.razor.driver import RazorMode
from devices.realtime import EMULATOR_FIFO_PRIORITY

# The drivers and the simulated subject (numpy, scipy) are imported when a station is built
# (:func:`_build`): reading a configuration, as ``fes-station serve`` does before it listens,
# needs none of them.
if TYPE_CHECKING:
    from devices.framed.driver import FramedAngleEncoder
    from devices.razor.driver import RazorImu
    from devices.simulated.rig import SimulatedRig
    from devices.subject_drive import SubjectDrive

STIMULATOR, EMG, IMU, ANGLE_ENCODER = "stimulator", "emg", "imu", "angle_encoder"
DEVICE_ROLES = (STIMULATOR, EMG, IMU, ANGLE_ENCODER)
SIMULATED, EMULATED, NONE = "simulated", "emulated", "none"
FRAMED_EMG, FRAMED_ANGLE = "framed-emg", "framed-angle"

#: Stimulator drivers → the session class that speaks them and the
#: emulator of the same device.
STIMULATOR_SESSIONS = {
    "sciencemode1": ("devices.rehastim1.session", "RehaStim1Session"),
    "sciencemode2": ("devices.rehastim2.session", "RehaStim2Session"),
}
_STIMULATOR_EMULATORS = {"rehastim1": "sciencemode1", "rehastim2": "sciencemode2"}
#: The emulated stimulator when none is named (also ``devices emulate --all --subject``).
DEFAULT_STIMULATOR_EMULATOR = "rehastim2"
#: ``stimulator.trigger`` values (devices.rehastim1.session.TRIGGERS) and the one driver
#: that takes them.
HOST_TRIGGER = "host"
STIMULATOR_TRIGGERS = ("device", HOST_TRIGGER)
_TRIGGER_DRIVER = "sciencemode1"
#: Emulator of each sensor role (registry names).
_EMULATOR_OF_ROLE = {role: name for name, role in ROLES.items() if role != STIMULATOR}

_COMMON_KEYS = ("driver", "port", "baud_rate")
_ROLE_KEYS = {
    STIMULATOR: (*_COMMON_KEYS, "emulator", "trigger"),
    EMG: _COMMON_KEYS,
    IMU: (*_COMMON_KEYS, "mode", "gyro_axis"),
    ANGLE_ENCODER: _COMMON_KEYS,
}
_SIMULATED_KEYS = ("subject", "seed")
_EMULATED_KEYS = ("subject", "seed")
DEFAULT_SUBJECT = "nominal"
#: A frame spec given by file rather than by built-in name.
SPEC_FILE_SUFFIX = ".toml"


class StationConfigError(ValueError):
    """A station configuration is invalid; ``key`` is the dotted key to fix."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(f"{key}: {reason}")
        self.key = key
        self.reason = reason


def _role_drivers(role: str) -> str:
    """The allowed drivers of ``role``, in words, for error messages."""
    if role == STIMULATOR:
        return ", ".join((SIMULATED, EMULATED, *STIMULATOR_SESSIONS))
    specs = "|".join(sorted(BUILTIN_SPECS)) + f"|<file{SPEC_FILE_SUFFIX}>"
    if role == EMG:
        return f"{SIMULATED}, {EMULATED}, {FRAMED_EMG}:<{specs}>"
    if role == ANGLE_ENCODER:
        return f"{SIMULATED}, {EMULATED}, {FRAMED_ANGLE}:<{specs}>"
    return f"{SIMULATED}, {EMULATED}, razor, {NONE}"


@dataclass(frozen=True)
class RoleConfig:
    """One role's driver, validated. ``spec`` is set for the framed drivers."""

    role: str
    driver: str = SIMULATED
    port: str | None = None
    baud_rate: int | None = None
    spec: FrameSpec | None = None
    mode: RazorMode = RazorMode.BINARY
    gyro_axis: str = "z"
    emulator: str | None = None
    trigger: str | None = None
    """ScienceMode 1 trigger (``device`` | ``host``); None = the session's default."""

    @property
    def kind(self) -> str:
        """The driver without its ``:<spec>`` suffix."""
        return self.driver.partition(":")[0]

    @property
    def is_real(self) -> bool:
        return self.kind not in (SIMULATED, EMULATED, NONE)


@dataclass(frozen=True)
class StationConfig:
    """Every role's driver plus the simulated subject (see the module docstring)."""

    stimulator: RoleConfig = field(default_factory=lambda: RoleConfig(STIMULATOR))
    emg: RoleConfig = field(default_factory=lambda: RoleConfig(EMG))
    imu: RoleConfig = field(default_factory=lambda: RoleConfig(IMU))
    angle_encoder: RoleConfig = field(default_factory=lambda: RoleConfig(ANGLE_ENCODER))
    subject: str = DEFAULT_SUBJECT
    seed: int = 0
    emulated_subject: str | None = None
    """The subject behind the emulators (``[emulated] subject``); None = built-in signals."""
    emulated_seed: int = 0
    source: str = "built-in default"

    def role(self, name: str) -> RoleConfig:
        return getattr(self, name)

    @property
    def roles(self) -> tuple[RoleConfig, ...]:
        return tuple(self.role(name) for name in DEVICE_ROLES)


#: The all-simulated station.
DEFAULT_CONFIG = StationConfig()


def load_station_config(path: str | Path) -> StationConfig:
    """Read and validate a station TOML file; errors name the file and the key."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise StationConfigError(str(path), f"cannot read it: {error.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise StationConfigError(str(path), f"not valid TOML: {error}") from None
    return station_config_from_mapping(data, source=str(path), base_dir=path.parent)


def station_config_from_mapping(
    data: Mapping[str, Any], *, source: str = "mapping", base_dir: Path | None = None
) -> StationConfig:
    """Validate a parsed configuration (unknown tables and keys are errors).

    Relative frame-spec paths are taken from ``base_dir`` (default: the working directory).
    """
    allowed = (*DEVICE_ROLES, SIMULATED, EMULATED)
    for key in data:
        if key not in allowed:
            raise StationConfigError(key, f"unknown table; allowed: {', '.join(allowed)}")
    base = Path.cwd() if base_dir is None else base_dir
    roles = {role: _role(role, data.get(role, {}), base) for role in DEVICE_ROLES}
    simulated = _table(SIMULATED, data.get(SIMULATED, {}), _SIMULATED_KEYS)
    emulated = _table(EMULATED, data.get(EMULATED, {}), _EMULATED_KEYS)
    subject = _subject(simulated, SIMULATED, DEFAULT_SUBJECT)
    emulated_subject = _subject(emulated, EMULATED, None)
    _check_angle_roles(roles[IMU], roles[ANGLE_ENCODER])
    if emulated_subject is not None:
        _check_subject_roles(roles)
    return StationConfig(
        **roles,
        subject=subject,
        seed=_seed(simulated, SIMULATED),
        emulated_subject=emulated_subject,
        emulated_seed=_seed(emulated, EMULATED),
        source=source,
    )


@overload
def _subject(table: dict[str, Any], name: str, default: str) -> str: ...
@overload
def _subject(table: dict[str, Any], name: str, default: None) -> str | None: ...
def _subject(table: dict[str, Any], name: str, default: str | None) -> str | None:
    subject = table.get("subject", default)
    if subject is not None and (not isinstance(subject, str) or not subject):
        raise StationConfigError(f"{name}.subject", "must be a preset name or a file path")
    return subject


def _seed(table: dict[str, Any], name: str) -> int:
    seed = table.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise StationConfigError(f"{name}.seed", f"must be an integer, got {seed!r}")
    return seed


def _table(name: str, value: object, keys: tuple[str, ...]) -> dict[str, Any]:
    if not isinstance(value, Mapping):
        raise StationConfigError(name, "must be a table, e.g. [" + name + "]")
    for key in value:
        if key not in keys:
            raise StationConfigError(f"{name}.{key}", f"unknown key; allowed: {', '.join(keys)}")
    return dict(value)


def _role(role: str, value: object, base_dir: Path) -> RoleConfig:
    table = _table(role, value, _ROLE_KEYS[role])
    driver = table.get("driver", SIMULATED)
    if not isinstance(driver, str):
        raise StationConfigError(f"{role}.driver", f"must be a string: {_role_drivers(role)}")
    kind, _, spec_name = driver.partition(":")
    spec = None
    framed = {EMG: FRAMED_EMG, ANGLE_ENCODER: FRAMED_ANGLE}.get(role)
    if kind == framed:
        spec = _frame_spec(role, spec_name, base_dir)
    elif spec_name or kind not in _drivers_of(role):
        raise StationConfigError(
            f"{role}.driver", f"unknown driver {driver!r}; allowed: {_role_drivers(role)}"
        )
    port = table.get("port")
    real = kind not in (SIMULATED, EMULATED, NONE)
    if real and (not isinstance(port, str) or not port):
        raise StationConfigError(
            f"{role}.port", f'driver {driver!r} needs the serial port, e.g. port = "/dev/ttyUSB0"'
        )
    if port is not None and not real:
        raise StationConfigError(f"{role}.port", f"driver {driver!r} takes no port")
    baud = table.get("baud_rate")
    if baud is not None and (isinstance(baud, bool) or not isinstance(baud, int) or baud <= 0):
        raise StationConfigError(f"{role}.baud_rate", f"must be a positive integer, got {baud!r}")
    options: dict[str, Any] = {}
    if "mode" in table:
        try:
            options["mode"] = RazorMode(table["mode"])
        except ValueError:
            modes = ", ".join(m.value for m in RazorMode)
            raise StationConfigError(
                f"{role}.mode", f"must be one of {modes}, got {table['mode']!r}"
            ) from None
    if "gyro_axis" in table:
        # The fusion driver imports numpy (see the imports at the top).
        from devices.fusion.driver import parse_gyro_axis  # noqa: PLC0415

        axis = table["gyro_axis"]
        try:
            parse_gyro_axis(axis if isinstance(axis, str) else "")
        except ValueError as error:
            raise StationConfigError(f"{role}.gyro_axis", str(error)) from None
        options["gyro_axis"] = axis
    if "emulator" in table:
        emulator = table["emulator"]
        if kind != EMULATED:
            raise StationConfigError(f"{role}.emulator", 'only with driver = "emulated"')
        if emulator not in _STIMULATOR_EMULATORS:
            raise StationConfigError(
                f"{role}.emulator",
                f"unknown emulator {emulator!r}; allowed: {', '.join(_STIMULATOR_EMULATORS)}",
            )
        options["emulator"] = emulator
    elif role == STIMULATOR and kind == EMULATED:
        options["emulator"] = DEFAULT_STIMULATOR_EMULATOR
    if "trigger" in table:
        trigger = table["trigger"]
        session = _STIMULATOR_EMULATORS.get(options.get("emulator", ""), kind)
        if session != _TRIGGER_DRIVER:
            raise StationConfigError(
                f"{role}.trigger",
                f'only for the ScienceMode 1 stimulator (driver = "{_TRIGGER_DRIVER}", or '
                f'"emulated" with emulator = "rehastim1"), not driver {driver!r}',
            )
        if trigger not in STIMULATOR_TRIGGERS:
            raise StationConfigError(
                f"{role}.trigger",
                f"unknown trigger {trigger!r}; allowed: {', '.join(STIMULATOR_TRIGGERS)}",
            )
        options["trigger"] = trigger
    return RoleConfig(role, driver, port, baud, spec, **options)


def _frame_spec(role: str, name: str, base_dir: Path) -> FrameSpec:
    """A built-in spec by name, or the spec in a TOML file (relative to ``base_dir``)."""
    if name.endswith(SPEC_FILE_SUFFIX):
        try:
            return load_frame_spec(base_dir / name)
        except FrameSpecFileError as error:
            raise StationConfigError(f"{role}.driver", f"frame spec file {error}") from None
    if name not in BUILTIN_SPECS:
        raise StationConfigError(
            f"{role}.driver",
            f"unknown frame spec {name!r}; built-in: {', '.join(sorted(BUILTIN_SPECS))}, "
            f"or a spec file path ending in {SPEC_FILE_SUFFIX}",
        )
    return builtin_spec(name)


def _drivers_of(role: str) -> tuple[str, ...]:
    if role == STIMULATOR:
        return (SIMULATED, EMULATED, *STIMULATOR_SESSIONS)
    if role == IMU:
        return (SIMULATED, EMULATED, "razor", NONE)
    return (SIMULATED, EMULATED)


def _check_angle_roles(imu: RoleConfig, encoder: RoleConfig) -> None:
    if encoder.kind == SIMULATED and imu.kind != SIMULATED:
        raise StationConfigError(
            "imu.driver",
            "the simulated angle_encoder already gives the subject's angle and rate; with it "
            'the imu must be "simulated" too',
        )
    if encoder.kind != SIMULATED and imu.kind == SIMULATED:
        raise StationConfigError(
            "imu.driver",
            f"a simulated IMU cannot be fused with the {encoder.driver!r} angle encoder; use "
            '"razor", "emulated" or "none" (encoder alone)',
        )


def _check_subject_roles(roles: Mapping[str, RoleConfig]) -> None:
    """With a subject behind the emulators, every role is one of its emulators."""
    for role in DEVICE_ROLES:
        kind = roles[role].kind
        if kind != EMULATED and not (role == IMU and kind == NONE):
            raise StationConfigError(
                f"{role}.driver",
                f'must be "emulated" when [emulated] names a subject (got {roles[role].driver!r}): '
                "the subject is driven by the emulated stimulator and seen through the "
                "emulated sensors; remove emulated.subject for built-in signals"
                + (' (imu may also be "none")' if role == IMU else ""),
            )


# --- building the devices ---------------------------------------------------------------------


class DriverUnavailable(RuntimeError):
    """A configured driver's implementation is not installed (e.g. a stimulator session)."""


class RuntimeDevices(NamedTuple):
    """What the control runtime needs from a station, in the order and with the names of
    ``server.runtime.tick.StationDevices`` (devices does not import server)."""

    stimulator: Stimulator
    emg: EmgAmplifier
    angle: AngleSource
    channels: tuple[int, int]
    """Stimulator channel of muscle 1 (anterior) and of muscle 2 (posterior deltoid)."""
    stimulus_locked_emg: bool = False
    """The amplifier streams each pulse's frame on the stimulator's clock, so ticks can follow
    its frames: a framed amplifier (real or emulated) behind a stimulator that times its own
    pulses (not ScienceMode 1's host trigger, whose pulses the host's ticks time)."""


@dataclass
class StationDevices:
    """The devices of a configuration; ``close`` (or ``with``) releases all of them.

    ``emg``, ``angle``, the stimulator and ``channels`` are what the runtime uses
    (:meth:`runtime`); ``imu`` and ``encoder`` are the drivers behind a fused ``angle``, kept
    for ``devices check`` and diagnostics; ``drive`` is the subject behind subject-driven
    emulators. ``unavailable`` names each role whose driver could not be built, and why.
    """

    config: StationConfig
    stimulator: Stimulator | None = None
    emg: EmgAmplifier | None = None
    angle: AngleSource | None = None
    imu: RazorImu | None = None
    encoder: FramedAngleEncoder | None = None
    rig: SimulatedRig | None = None
    drive: SubjectDrive | None = None
    channels: tuple[int, int] = (1, 2)
    """Stimulator channel of muscle 1 and of muscle 2 (the simulated subjects' wiring)."""
    emulators: list[RunningEmulator] = field(default_factory=list)
    unavailable: dict[str, str] = field(default_factory=dict)

    def runtime(self) -> RuntimeDevices:
        """The stimulator, EMG, angle and channels; DriverUnavailable names a missing role."""
        stimulator, emg, angle = self.stimulator, self.emg, self.angle
        if stimulator is None or emg is None or angle is None:
            parts = {STIMULATOR: stimulator, EMG: emg, ANGLE_ENCODER: angle}
            reasons = "; ".join(
                f"{role}: {self.unavailable.get(role, 'not built (no port)')}"
                for role, device in parts.items()
                if device is None
            )
            raise DriverUnavailable(
                f"the station {self.config.source} cannot run: {reasons} — check those roles"
            )
        config = self.config
        stimulus_locked = config.emg.kind != SIMULATED and config.stimulator.trigger != HOST_TRIGGER
        return RuntimeDevices(stimulator, emg, angle, self.channels, stimulus_locked)

    def port_of(self, role: str) -> str | None:
        """The port a role's driver uses (an emulator's pty for ``emulated``)."""
        for running in self.emulators:
            if running.role == role:
                return running.port
        return self.config.role(role).port

    def close(self) -> None:
        """Stop every sensor, close the stimulator, stop the emulators; idempotent."""
        for sensor in (self.imu, self.encoder):
            if sensor is not None:
                sensor.stop()
        if self.emg is not None:
            self.emg.stop()
        if self.stimulator is not None:
            self.stimulator.close()
        emulators, self.emulators = self.emulators, []
        stop_emulators(emulators)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def build_station(config: StationConfig = DEFAULT_CONFIG) -> StationDevices:
    """Construct (not start) every device of ``config``; ``emulated`` roles start emulators.

    Nothing here waits on a device: ``start``/``connect`` with a timeout is the caller's.
    """
    devices = StationDevices(config)
    try:
        _build(config, devices)
    except BaseException:
        with contextlib.suppress(Exception):
            devices.close()
        raise
    return devices


def _build(config: StationConfig, devices: StationDevices) -> None:
    # Imported here, not with the configuration (see the imports at the top).
    from devices.framed.driver import FramedAngleEncoder, FramedEmgAmplifier  # noqa: PLC0415
    from devices.fusion.driver import FusedAngleSource  # noqa: PLC0415
    from devices.razor.driver import SENSOR_OUTPUT, RazorImu  # noqa: PLC0415
    from devices.simulated.config import load_subject_config  # noqa: PLC0415
    from devices.simulated.rig import make_simulated_rig  # noqa: PLC0415
    from devices.subject_drive import make_subject_drive  # noqa: PLC0415

    if any(role.kind == SIMULATED for role in config.roles):
        devices.rig = make_simulated_rig(load_subject_config(config.subject), config.seed)
        devices.channels = _channels_of(devices.rig.channels)
    if config.emulated_subject is not None:
        subject = load_subject_config(config.emulated_subject)
        devices.drive = make_subject_drive(subject, config.emulated_seed)
        devices.channels = _channels_of(devices.drive.channels)
    options = {"razor": {"gyro_axis": config.imu.gyro_axis}}
    for role in config.roles:
        if role.kind == EMULATED:
            name = str(role.emulator) if role.role == STIMULATOR else _EMULATOR_OF_ROLE[role.role]
            try:
                devices.emulators += start_emulators(
                    [name],
                    seed=config.emulated_seed,
                    options=options,
                    drive=devices.drive,
                    fifo_priority=EMULATOR_FIFO_PRIORITY,
                )
            except KeyError as error:  # a stimulator emulator that is not installed
                devices.unavailable[role.role] = str(error.args[0])
    ports = {running.role: running.port for running in devices.emulators}

    stimulator = config.stimulator
    if stimulator.kind == SIMULATED:
        assert devices.rig is not None
        devices.stimulator = devices.rig.stimulator
    else:
        assert stimulator.emulator is not None or stimulator.is_real
        driver = (
            stimulator.driver
            if stimulator.is_real
            else _STIMULATOR_EMULATORS[str(stimulator.emulator)]
        )
        port = ports.get(STIMULATOR) or stimulator.port
        if port is not None:
            try:
                devices.stimulator = _stimulator_session(driver, port, stimulator.trigger)
            except DriverUnavailable as error:
                devices.unavailable[STIMULATOR] = str(error)

    emg = config.emg
    emg_port = ports.get(EMG) or emg.port
    if emg.kind == SIMULATED:
        assert devices.rig is not None
        devices.emg = devices.rig.emg
    elif emg_port is not None:
        devices.emg = FramedEmgAmplifier(emg_port, **_serial_options(emg))

    encoder_role, imu_role = config.angle_encoder, config.imu
    if encoder_role.kind == SIMULATED:
        assert devices.rig is not None
        devices.angle = devices.rig.angle
        return
    encoder_port = ports.get(ANGLE_ENCODER) or encoder_role.port
    imu_port = ports.get(IMU) or imu_role.port
    if encoder_port is not None:
        devices.encoder = FramedAngleEncoder(encoder_port, **_serial_options(encoder_role))
    if imu_port is not None:
        imu_options = _serial_options(imu_role)
        devices.imu = RazorImu(imu_port, output=SENSOR_OUTPUT[imu_role.mode], **imu_options)
    if devices.encoder is not None and imu_role.kind == NONE:
        devices.angle = devices.encoder
    elif devices.encoder is not None and devices.imu is not None:
        devices.angle = FusedAngleSource(devices.encoder, devices.imu, gyro_axis=imu_role.gyro_axis)


def _channels_of(wiring: Mapping[int, int]) -> tuple[int, int]:
    """(channel of muscle 1, channel of muscle 2) from a channel → muscle map."""
    by_muscle = {muscle: channel for channel, muscle in wiring.items()}
    return by_muscle[1], by_muscle[2]


def _serial_options(role: RoleConfig) -> dict[str, Any]:
    """Constructor options of a serial sensor driver from its role's configuration."""
    options: dict[str, Any] = {}
    if role.spec is not None:
        options["spec"] = role.spec
    if role.baud_rate is not None:
        options["baud_rate"] = role.baud_rate
    return options


def _stimulator_session(driver: str, port: str | None, trigger: str | None = None) -> Stimulator:
    module_name, class_name = STIMULATOR_SESSIONS[driver]
    try:
        session_class = getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError) as error:
        raise DriverUnavailable(
            f"the {driver} stimulator session ({module_name}.{class_name}) is not installed "
            f"in this build ({error})"
        ) from None
    if trigger is not None:
        return session_class(port, trigger=trigger)
    return session_class(port)
