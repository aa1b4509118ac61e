"""``fes-station devices``: run the byte-level emulators, and check a station's devices.

``devices emulate`` starts emulators on pty pairs and prints one line per emulator
(``role name port``) so that a station configuration, a GUI or a third-party tool can be
pointed at them; it runs until SIGINT/SIGTERM or ``--duration``. With ``--subject`` one virtual
subject drives them all (:mod:`devices.subject_drive`): the stimulator's pulses move it,
the EMG, encoder and Razor show it; ``--all`` then starts one emulator per role (the RehaStim 2
for the stimulator; name ``rehastim1`` instead to drive it with a RehaStim 1). ``--clock-ppm``
runs the stimulator's and the EMG amplifier's crystals that far off the host's
(:mod:`devices.device_clock`), to try the station's ticks against a drifting device. With
``--link-dir DIR`` each port is also published under a stable name, a link ``DIR/<role>``
(:mod:`devices.emulator_links`), and the line reads ``role name link pty``: a station file
naming the links survives a restart of the emulators. The emulators' threads run under
SCHED_FIFO where the host permits it (:data:`devices.realtime.EMULATOR_FIFO_PRIORITY`), as a
device answers in its own time whatever else the host runs.

``devices check CONFIG`` connects to each configured device with a timeout, prints its state,
and exits 1 with one line per failing device on stderr.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

from devices.device_clock import MAX_CLOCK_PPM
from devices.emulator_registry import EMULATORS

if TYPE_CHECKING:
    from devices.serial_sensor import SerialSensor
    from devices.station import StationDevices

EXIT_OK = 0
EXIT_DEVICE_FAILED = 1
EXIT_BAD_INPUT = 2
#: Per-device connection timeout of ``devices check``: a Razor answers its synch within one
#: 200 ms retry, a RehaStim 2 repeats Init every 500 ms; 2 s covers both with margin.
DEFAULT_CHECK_TIMEOUT_S = 2.0


def register(commands: argparse._SubParsersAction) -> None:
    group = commands.add_parser(
        "devices",
        help="emulate devices, check a station's devices",
        description="Byte-level device emulators and station device checks.",
    )
    actions = group.add_subparsers(dest="action", required=True, metavar="ACTION")

    emulate = actions.add_parser(
        "emulate",
        help="run device emulators on pseudo-terminals and print their ports",
        description="Starts the named emulators (or --all) on pty pairs, prints one line "
        "'role name port' per emulator and runs until SIGINT/SIGTERM or --duration. "
        f"Emulators: {', '.join(sorted(EMULATORS))}. With --link-dir DIR each port also gets "
        "a stable name, a symbolic link DIR/ROLE (stimulator, emg, imu, angle_encoder; the "
        "emulator's name when two share a role) to its pty, and the line reads "
        "'role name link pty': name the links in a station file (port = \"DIR/emg\") and it "
        "still works after the emulators restart, whose new ptys the links then point at. "
        "The links are removed on exit. Where the host permits (root, CAP_SYS_NICE) the "
        "emulators' threads run under SCHED_FIFO, so that they answer in device time on a "
        "loaded machine.",
    )
    emulate.add_argument("names", nargs="*", metavar="NAME", help="emulators to start")
    emulate.add_argument("--all", action="store_true", help="start every available emulator")
    emulate.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="stop after S seconds (default: until a signal)",
    )
    emulate.add_argument(
        "--seed", type=int, default=0, help="seed of the emulators' noise (and of the subject)"
    )
    emulate.add_argument(
        "--subject",
        metavar="PRESET",
        help="drive every emulator from one virtual subject: a preset name (e.g. nominal) or "
        "a subject TOML/JSON file (default: built-in signals)",
    )
    emulate.add_argument(
        "--clock-ppm",
        type=float,
        default=0.0,
        metavar="PPM",
        help="run the stimulator's and the EMG amplifier's clocks PPM parts per million fast "
        f"(negative: slow) against the host's, at most ±{MAX_CLOCK_PPM:g} (default 0)",
    )
    emulate.add_argument(
        "--link-dir",
        type=Path,
        metavar="DIR",
        help="publish each port as a symbolic link DIR/ROLE to its pty (created if missing), "
        "a name that survives a restart",
    )
    emulate.set_defaults(run=run_emulate_command)

    check = actions.add_parser(
        "check",
        help="connect to each device of a station configuration and report its state",
        description="Connects to each configured device with a timeout, prints its state, "
        "and exits 1 with one line per failing device.",
    )
    check.add_argument("config", type=Path, metavar="CONFIG", help="station TOML file")
    check.add_argument(
        "--timeout",
        type=float,
        default=DEFAULT_CHECK_TIMEOUT_S,
        metavar="S",
        help=f"per-device connection timeout (default {DEFAULT_CHECK_TIMEOUT_S} s)",
    )
    check.set_defaults(run=run_check_command)


def _error(message: str) -> int:
    print(f"fes-station: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


@contextmanager
def _stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGINT/SIGTERM set ``stop`` (main thread only; elsewhere only --duration ends a run)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: FrameType | None) -> None:  # noqa: ARG001
        stop.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def run_emulate_command(args: argparse.Namespace) -> int:
    from control_core.errors import ParameterError
    from devices.emulator_links import LinkDirError, publish_links, remove_links
    from devices.emulator_registry import ROLES, start_emulators, stop_emulators
    from devices.realtime import EMULATOR_FIFO_PRIORITY
    from devices.simulated import load_subject_config
    from devices.station import DEFAULT_STIMULATOR_EMULATOR, EMG, STIMULATOR
    from devices.subject_drive import SubjectDrive, make_subject_drive

    if args.duration is not None and not args.duration > 0:
        return _error(f"--duration must be > 0 s, got {args.duration}")
    if not abs(args.clock_ppm) <= MAX_CLOCK_PPM:
        return _error(f"--clock-ppm must be within ±{MAX_CLOCK_PPM:g}, got {args.clock_ppm}")
    if args.all == bool(args.names):
        return _error("name the emulators to start, or give --all (not both)")
    if args.all:
        names = list(EMULATORS)
    else:
        names = args.names
        for name in names:
            if name not in EMULATORS:
                return _error(
                    f"unknown emulator {name!r}; available: {', '.join(sorted(EMULATORS))}"
                )
    drive: SubjectDrive | None = None
    if args.subject is not None:
        try:
            drive = make_subject_drive(load_subject_config(args.subject), args.seed)
        except ParameterError as error:
            return _error(f"--subject: {error}")
        stimulators = [name for name in names if ROLES[name] == STIMULATOR]
        if len(stimulators) > 1 and not args.all:
            return _error(f"--subject follows one stimulator; name one of {', '.join(stimulators)}")
        if args.all:
            for name in stimulators:
                if name != DEFAULT_STIMULATOR_EMULATOR:
                    names.remove(name)
                    print(
                        f"note: {name} skipped: the subject follows {DEFAULT_STIMULATOR_EMULATOR} "
                        f"(name {name} instead of --all to use it)",
                        file=sys.stderr,
                    )
    stop = threading.Event()
    with _stop_on_signals(stop):
        clocked = {
            name: {"clock_ppm": args.clock_ppm}
            for name in names
            if args.clock_ppm and ROLES[name] in (STIMULATOR, EMG)
        }
        running = start_emulators(
            names,
            seed=args.seed,
            options=clocked,
            drive=drive,
            fifo_priority=EMULATOR_FIFO_PRIORITY,
        )
        links: dict[str, Path] = {}
        try:
            if args.link_dir is not None:
                try:
                    links = publish_links(running, args.link_dir)
                except LinkDirError as error:
                    return _error(f"--link-dir: {error}")
            for item in running:
                where = f"{links[item.name]} {item.port}" if links else item.port
                print(f"{item.role} {item.name} {where}", flush=True)
            stop.wait(args.duration)
        finally:
            remove_links(links.values())
            stop_emulators(running)
    return EXIT_OK


def run_check_command(args: argparse.Namespace) -> int:
    from devices.station import DEVICE_ROLES, StationConfigError, build_station, load_station_config

    if not args.timeout > 0:
        return _error(f"--timeout must be > 0 s, got {args.timeout}")
    try:
        config = load_station_config(args.config)
    except StationConfigError as error:
        return _error(str(error))
    failures = 0
    with build_station(config) as devices:
        for role in DEVICE_ROLES:
            ok, line = _check_role(devices, role, args.timeout)
            print(line, file=sys.stdout if ok else sys.stderr, flush=True)
            failures += not ok
    return EXIT_OK if failures == 0 else EXIT_DEVICE_FAILED


def _check_role(devices: StationDevices, role: str, timeout_s: float) -> tuple[bool, str]:
    """(ok, the line to print) for one role."""
    from devices.interfaces import DeviceError, EmgAmplifier
    from devices.station import ANGLE_ENCODER, EMG, IMU, NONE, SIMULATED, STIMULATOR

    config = devices.config.role(role)
    if role in devices.unavailable:
        return False, f"{role}: unavailable: {devices.unavailable[role]}"
    if config.kind == SIMULATED:
        subject = devices.config.subject
        return True, f"{role}: simulated (subject {subject!r}, nothing to connect)"
    if role == IMU and config.kind == NONE:
        return True, f"{role}: none (the angle comes from the encoder alone)"
    where = f"{config.driver} on {devices.port_of(role)}"
    if role == STIMULATOR:
        stimulator = devices.stimulator
        assert stimulator is not None
        try:
            stimulator.connect(timeout_s)
        except DeviceError as error:
            return False, f"{role}: {stimulator.state}: {error}"
        state = stimulator.state
        stimulator.close()
        return True, f"{role}: {state} ({where})"
    sensors: dict[str, EmgAmplifier | SerialSensor | None] = {
        EMG: devices.emg,
        IMU: devices.imu,
        ANGLE_ENCODER: devices.encoder,
    }
    sensor = sensors[role]
    assert sensor is not None
    try:
        sensor.start(timeout_s)
    except DeviceError as error:
        return False, f"{role}: {sensor.state}: {error}"
    state = sensor.state
    sensor.stop()
    return True, f"{role}: {state} ({where})"
