"""A station on the virtual subject under the runtime: headless sessions, CI and benches.

The station's own assembly (:func:`~server.runtime.assembly.assemble_runtime`, as
:func:`server.simulation.run_session` uses it: the subject's true model, the rig stimulator's
limits and simulation clinician limits, its default protocol), with the runtime handed to the
caller,
so a headless run exercises exactly what the clinic runs (docs/architecture.md: one pipeline, three
executors). With a :class:`~server.runtime.clock.VirtualClock` (the default) it runs as fast as
possible and is deterministic for a seed; with :class:`~server.runtime.clock.MonotonicClock` it
runs in real time on its own thread (``runtime.start()``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from control_core.protocol import Protocol
from devices.simulated import SubjectConfig, VirtualSubject
from devices.simulated.rig import SimulatedRig
from server.runtime.assembly import assemble_runtime, start_devices
from server.runtime.clock import Clock, VirtualClock
from server.runtime.runtime import ControlRuntime, RuntimeOptions
from server.runtime.tick import StationDevices
from server.safety.supervisor import SafetySupervisor, SupervisorConfig
from server.simulation import session_protocol, simulation_plan


@dataclass(frozen=True, slots=True)
class SimulatedStation:
    """The parts of a simulated station, for tests and tools that need to reach inside."""

    runtime: ControlRuntime
    rig: SimulatedRig
    devices: StationDevices
    supervisor: SafetySupervisor
    protocol: Protocol


def simulated_station(
    subject: SubjectConfig,
    *,
    seed: int,
    eemg_mode: str = "raw",
    protocol: Protocol | None = None,
    duration_s: float = 90.0,
    clock: Clock | None = None,
    supervisor_config: SupervisorConfig | None = None,
    options: RuntimeOptions | None = None,
    wrap_devices: Callable[[StationDevices], StationDevices] | None = None,
) -> SimulatedStation:
    """A runtime over a new virtual subject, its protocol loaded, devices started, not armed.

    ``protocol`` defaults to :func:`server.simulation.session_protocol` for ``duration_s``;
    ``supervisor_config`` to :meth:`SupervisorConfig.for_plant` of the subject's true model
    (:func:`server.simulation.true_parameters`).
    ``wrap_devices`` may wrap the rig's devices (e.g. to inject faults in tests). Arming
    stays the caller's explicit action (``runtime.arm(clinician)``).
    """
    rig = SimulatedRig(VirtualSubject(subject, seed, eemg_mode))
    devices = StationDevices(rig.stimulator, rig.emg, rig.angle)
    if wrap_devices is not None:
        devices = wrap_devices(devices)
    runtime = assemble_runtime(
        devices,
        simulation_plan(subject, devices.channels, supervisor_config),
        device_limits=rig.stimulator.limits,
        clock=clock if clock is not None else VirtualClock(),
        options=options,
    )
    start_devices(devices)
    protocol = protocol or session_protocol(subject, None, duration_s)
    runtime.load_protocol(protocol)
    return SimulatedStation(runtime, rig, devices, runtime.supervisor, protocol)
