"""Every byte-level emulator by name, the station role it stands in for, and starting them.

``fes-station devices emulate`` and the ``emulated`` driver of a station configuration
(:mod:`devices.station`) both come here. Names:

============= ============= =============================================================
name          role          emulator
============= ============= =============================================================
rehastim1     stimulator    RehaStim 1 / ScienceMode 1 (:mod:`devices.rehastim1.emulator`)
rehastim2     stimulator    RehaStim 2 / ScienceMode 2 (:mod:`devices.rehastim2.emulator`)
razor         imu           Razor IMU, AHRS firmware (:mod:`devices.razor.emulator`)
emg           emg           framed EMG amplifier with trigger (:mod:`devices.framed.emg_emulator`)
angle         angle_encoder framed angle encoder (:mod:`devices.framed.angle_emulator`)
============= ============= =============================================================
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from devices.pty_emulator import PtyEmulator
    from devices.subject_drive import SubjectDrive

#: Emulator name → the station role it stands in for.
ROLES = {
    "rehastim1": "stimulator",
    "rehastim2": "stimulator",
    "razor": "imu",
    "emg": "emg",
    "angle": "angle_encoder",
}

EmulatorFactory = Callable[..., "PtyEmulator"]


def _imported_when_called(module: str, name: str) -> EmulatorFactory:
    """The class ``module.name``, imported on the first call: naming the emulators (``fes-station
    devices emulate --help``) loads none of them, nor the virtual subject's scipy."""

    def create(**options: object) -> PtyEmulator:
        emulator_class: EmulatorFactory = getattr(importlib.import_module(module), name)
        return emulator_class(**options)

    return create


EMULATORS: dict[str, EmulatorFactory] = {
    "rehastim1": _imported_when_called("devices.rehastim1.emulator", "RehaStim1Emulator"),
    "rehastim2": _imported_when_called("devices.rehastim2.emulator", "RehaStim2Emulator"),
    "razor": _imported_when_called("devices.razor.emulator", "RazorEmulator"),
    "emg": _imported_when_called("devices.framed.emg_emulator", "EmgEmulator"),
    "angle": _imported_when_called("devices.framed.angle_emulator", "AngleEncoderEmulator"),
}
"""Emulator name → factory of its class (called with keyword arguments only, e.g. ``seed``)."""


def create_emulator(name: str, **options: object) -> PtyEmulator:
    """A new (not started) emulator; the error lists the available names."""
    if name not in EMULATORS:
        raise KeyError(f"unknown emulator {name!r}; available: {', '.join(sorted(EMULATORS))}")
    return EMULATORS[name](**options)


@dataclass(frozen=True)
class RunningEmulator:
    """A started emulator and where the host finds it."""

    name: str
    role: str
    port: str
    emulator: PtyEmulator


def start_emulators(
    names: Iterable[str] | None = None,
    *,
    seed: int = 0,
    options: Mapping[str, Mapping[str, Any]] | None = None,
    drive: SubjectDrive | None = None,
    fifo_priority: int | None = None,
) -> list[RunningEmulator]:
    """Start the named emulators (default: every available one), each seeded with ``seed``.

    ``options`` adds constructor keywords per name (e.g. ``{"razor": {"gyro_axis": "-y"}}``);
    with ``drive`` every emulator is attached to that simulated subject before it starts
    (:mod:`devices.subject_drive`); with ``fifo_priority`` their serving threads ask for
    SCHED_FIFO (:attr:`PtyEmulator.fifo_priority`). All or nothing: if one fails to start,
    those already started are stopped again.
    """
    chosen = list(EMULATORS) if names is None else list(names)
    options = options or {}
    running: list[RunningEmulator] = []
    try:
        for name in chosen:
            emulator = create_emulator(name, seed=seed, **options.get(name, {}))
            if drive is not None:
                drive.attach(emulator)
            emulator.fifo_priority = fifo_priority
            port = emulator.start()
            running.append(RunningEmulator(name, ROLES[name], port, emulator))
    except BaseException:
        stop_emulators(running)
        raise
    return running


def stop_emulators(running: Iterable[RunningEmulator]) -> None:
    """Stop every emulator, even if one of them reports a crash (the first crash is raised)."""
    first: BaseException | None = None
    for item in running:
        try:
            item.emulator.stop()
        except Exception as error:  # EmulatorCrashed or a subclass' own error: stop the rest
            first = first or error
    if first is not None:
        raise first
