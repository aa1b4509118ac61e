"""Every byte-level emulator by name, the station role it stands in for, and starting them.

``fes-station devices emulate`` and the ``emulated`` driver of a station configuration
(:mod:`devices.station`) both come here. Names:

============= ============= =============================================================
name          role          emulator
============= ============= =============================================================
rehastim1     stimulator    RehaStim 1 / ScienceMode 1 (:mod:`devices.emulators.rehastim1`)
rehastim2     stimulator    RehaStim 2 / ScienceMode 2 (:mod:`devices.emulators.rehastim2`)
razor         imu           Razor IMU, AHRS firmware (:mod:`devices.emulators.razor`)
emg           emg           framed EMG amplifier with trigger (:mod:`devices.emulators.emg`)
angle         angle_encoder framed angle encoder (:mod:`devices.emulators.angle`)
============= ============= =============================================================

The stimulator emulators are written separately; a name whose module is not installed is
listed by :func:`missing_emulators` with the reason instead of failing at import.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from devices.emulators.angle import AngleEncoderEmulator
from devices.emulators.emg import EmgEmulator
from devices.emulators.pty import PtyEmulator
from devices.emulators.razor import RazorEmulator

#: Emulator name → the station role it stands in for.
ROLES = {
    "rehastim1": "stimulator",
    "rehastim2": "stimulator",
    "razor": "imu",
    "emg": "emg",
    "angle": "angle_encoder",
}

#: Stimulator emulators written elsewhere: name → (module, class).
_OPTIONAL = {
    "rehastim1": ("devices.emulators.rehastim1", "RehaStim1Emulator"),
    "rehastim2": ("devices.emulators.rehastim2", "RehaStim2Emulator"),
}

EmulatorFactory = Callable[..., PtyEmulator]


def _load() -> tuple[dict[str, EmulatorFactory], dict[str, str]]:
    found: dict[str, EmulatorFactory] = {}
    missing: dict[str, str] = {}
    for name, (module_name, class_name) in _OPTIONAL.items():
        try:
            module = importlib.import_module(module_name)
            found[name] = getattr(module, class_name)
        except (ImportError, AttributeError) as error:
            missing[name] = f"{module_name}.{class_name} is not available ({error})"
    found.update(razor=RazorEmulator, emg=EmgEmulator, angle=AngleEncoderEmulator)
    return found, missing


EMULATORS, _MISSING = _load()
"""Emulator name → class (called with keyword arguments only, e.g. ``seed``)."""


def missing_emulators() -> dict[str, str]:
    """Known names whose emulator is not installed, with the reason."""
    return dict(_MISSING)


def create_emulator(name: str, **options: object) -> PtyEmulator:
    """A new (not started) emulator; the error lists the available names."""
    if name in _MISSING:
        raise KeyError(f"emulator {name!r} is not available: {_MISSING[name]}")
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


def start_emulators(names: Iterable[str] | None = None, *, seed: int = 0) -> list[RunningEmulator]:
    """Start the named emulators (default: every available one), each seeded with ``seed``.

    All or nothing: if one fails to start, those already started are stopped again.
    """
    chosen = list(EMULATORS) if names is None else list(names)
    running: list[RunningEmulator] = []
    try:
        for name in chosen:
            emulator = create_emulator(name, seed=seed)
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
