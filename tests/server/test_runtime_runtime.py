"""The control runtime: the batch session's ticks under a virtual clock, commands at tick
boundaries only, absolute deadlines without drift on the wall clock, overrun bookkeeping."""

from __future__ import annotations

import os
import threading
import time
from itertools import pairwise

import numpy as np
import pytest

from control_core.pipeline import PipelinePhase, Setpoints
from devices.interfaces import DeviceTimeout
from devices.simulated import load_subject_config
from server.runtime.clock import MonotonicClock, VirtualClock
from server.runtime.headless import simulated_station
from server.runtime.runtime import (
    FIFO_PRIORITY,
    RECORDING_RAMP_DOWN_S,
    RUNTIME_RECORD_FIELDS,
    RuntimeOptions,
)
from server.runtime.tick import TICK_FIELDS, StationDevices
from server.safety.events import EventKind
from server.safety.supervisor import FaultKind, SupervisorState
from server.simulation import run_session
from tests.scheduling import policy_permitted
from tests.server.device_wrappers import FaultyAngle, SpyStimulator

SEED = 7
DURATION_S = 30.0
PERIOD_S = 0.036
WALL_TICKS = 200
WALL_DEADLINE_S = 20.0
"""Bound on waiting for the 200 wall-clock ticks (7.2 s nominal)."""


@pytest.mark.parametrize("eemg_mode", ["feature", "raw"])
def test_virtual_clock_runtime_equals_the_batch_session(eemg_mode: str) -> None:
    """Same subject, seed and protocol: every TICK_FIELDS column is bit-identical."""
    subject = load_subject_config("nominal")
    batch = run_session(subject, seed=SEED, eemg_mode=eemg_mode, duration_s=DURATION_S)
    station = simulated_station(subject, seed=SEED, eemg_mode=eemg_mode, duration_s=DURATION_S)
    runtime = station.runtime
    runtime.arm("Dr. Test")
    ticks = runtime.run_until_done(max_ticks=round(DURATION_S / PERIOD_S))
    assert ticks == len(batch.columns["t"]) > 700
    rows = runtime.ring.read(0).rows
    assert rows.shape == (ticks, len(RUNTIME_RECORD_FIELDS))
    for name in TICK_FIELDS:
        np.testing.assert_array_equal(rows[:, runtime.ring.column(name)], batch.columns[name], name)
    assert rows[:, runtime.ring.column("stim_current_mA1")].max() > 0.0
    # The protocol's end disarmed and stopped stimulation, as the batch session does.
    kinds = [event.kind for event in runtime.events.drain()]
    assert kinds[-3:] == [
        EventKind.PROTOCOL_ENDED,
        EventKind.DISARMED,
        EventKind.STIMULATOR_STOPPED,
    ]
    assert station.supervisor.state is SupervisorState.DISARMED
    # Virtual time is exact: no lateness, no overrun.
    stats = runtime.timing_statistics()
    assert stats["lateness_max_s"] == 0.0
    assert stats["overruns"] == 0.0
    np.testing.assert_allclose(np.diff(rows[:, runtime.ring.column("wake_s")]), PERIOD_S)


def test_commands_apply_at_tick_boundaries_only() -> None:
    subject = load_subject_config("nominal")
    holder: dict[str, FaultyAngle] = {}

    def wrap(devices: StationDevices) -> StationDevices:
        holder["angle"] = FaultyAngle(devices.angle)
        return StationDevices(devices.stimulator, devices.emg, holder["angle"])

    station = simulated_station(subject, seed=SEED, eemg_mode="feature", wrap_devices=wrap)
    runtime = station.runtime
    runtime.run_ticks(3)
    futures = []

    def mid_tick() -> None:  # submitted while a tick is running (from inside its sensor read)
        futures.append(runtime.pause())
        futures.append(runtime.set_setpoints(Setpoints(PipelinePhase.REST, theta_ref=0.05)))
        holder["angle"].on_read = None

    holder["angle"].on_read = mid_tick
    runtime.run_ticks(1)
    assert runtime.ring.latest()["paused"] == 0.0
    assert not any(future.done() for future in futures)
    assert runtime.protocol_active
    runtime.run_ticks(1)
    record = runtime.ring.latest()
    assert record is not None
    assert record["paused"] == 1.0
    assert all(future.done() and future.exception() is None for future in futures)
    assert not runtime.protocol_active  # manual setpoints replaced the protocol
    runtime.resume()
    runtime.run_ticks(1)
    record = runtime.ring.latest()
    assert record is not None
    assert record["paused"] == 0.0
    assert record["theta_ref"] == 0.05
    kinds = [event.kind for event in runtime.events.drain()]
    assert kinds == [
        EventKind.PROTOCOL_LOADED,
        EventKind.PAUSED,
        EventKind.SETPOINTS_MANUAL,
        EventKind.RESUMED,
    ]


def test_an_overrun_skips_to_the_next_slot_keeping_the_phase() -> None:
    subject = load_subject_config("nominal")
    clock = VirtualClock()
    holder: dict[str, FaultyAngle] = {}

    def wrap(devices: StationDevices) -> StationDevices:
        holder["angle"] = FaultyAngle(devices.angle)
        return StationDevices(devices.stimulator, devices.emg, holder["angle"])

    station = simulated_station(
        subject, seed=SEED, eemg_mode="feature", clock=clock, wrap_devices=wrap
    )
    runtime = station.runtime
    period = runtime.period_ns
    runtime.run_ticks(2)
    holder["angle"].on_read = lambda: clock.advance(round(2.5 * period))  # one 90 ms tick
    runtime.run_ticks(1)
    holder["angle"].on_read = None
    runtime.run_ticks(2)
    rows = runtime.ring.read(0).rows
    wake = rows[:, runtime.ring.column("wake_s")]
    overrun = rows[:, runtime.ring.column("overrun")]
    compute = rows[:, runtime.ring.column("compute_s")]
    np.testing.assert_array_equal(overrun, [0, 0, 2, 0, 0])
    assert compute[2] == pytest.approx(2.5 * PERIOD_S)
    # Deadlines stay on the grid of the first one: slots 1, 2, 3, then 6, 7.
    np.testing.assert_allclose((wake - wake[0]) / PERIOD_S, [0, 1, 2, 5, 6], atol=1e-9)
    stats = runtime.timing_statistics()
    assert (stats["overruns"], stats["missed_slots"]) == (1.0, 2.0)
    assert station.supervisor.conditions == frozenset()  # one overrun is no fault (K = 3)


def test_command_latency_runs_from_the_deadline_to_the_stimulator_update_returning() -> None:
    subject = load_subject_config("nominal")
    clock = VirtualClock()
    angles: list[FaultyAngle] = []
    stimulators: list[SpyStimulator] = []

    def wrap(devices: StationDevices) -> StationDevices:
        angles.append(FaultyAngle(devices.angle))
        stimulators.append(SpyStimulator(devices.stimulator))
        return StationDevices(stimulators[0], devices.emg, angles[0])

    station = simulated_station(
        subject, seed=SEED, eemg_mode="feature", clock=clock, wrap_devices=wrap
    )
    runtime = station.runtime
    runtime.arm("Dr. Test")
    angles[0].on_read = lambda: clock.advance(3_000_000)  # the reads take 3 ms
    runtime.run_ticks(3)
    stimulators[0].fail_update = DeviceTimeout("no acknowledgement")
    runtime.run_ticks(1)
    rows = runtime.ring.read(0).rows
    latency = rows[:, runtime.ring.column("command_latency_s")]
    assert rows[:3, runtime.ring.column("armed")].tolist() == [1.0, 1.0, 1.0]
    np.testing.assert_allclose(latency[:3], 0.003)  # on time: 3 ms of reads, then the update
    assert np.isnan(latency[3])  # the update failed: no command reached the stimulator


def test_run_until_done_without_a_protocol_runs_nothing() -> None:
    station = simulated_station(load_subject_config("nominal"), seed=SEED, eemg_mode="feature")
    runtime = station.runtime
    runtime.set_setpoints(Setpoints())  # replaces the loaded protocol
    assert runtime.run_until_done() == 0


def test_wall_clock_ticks_have_no_drift_and_an_emergency_stop_reaches_the_device_at_once() -> None:
    subject = load_subject_config("nominal")
    holder: dict[str, SpyStimulator] = {}
    tick_threads: set[int] = set()

    def wrap(devices: StationDevices) -> StationDevices:
        holder["stimulator"] = SpyStimulator(devices.stimulator)
        angle = FaultyAngle(devices.angle)
        angle.on_read = lambda: tick_threads.add(threading.get_native_id())
        return StationDevices(holder["stimulator"], devices.emg, angle)

    station = simulated_station(
        subject,
        seed=SEED,
        eemg_mode="feature",
        clock=MonotonicClock(),
        options=RuntimeOptions(freeze_gc=False),  # keep the test process's GC as it is
        wrap_devices=wrap,
    )
    runtime = station.runtime
    runtime.arm("Dr. Test")
    runtime.start()
    try:
        assert runtime.running
        deadline = time.monotonic() + WALL_DEADLINE_S
        while runtime.ring.written < WALL_TICKS and time.monotonic() < deadline:
            time.sleep(PERIOD_S)
        assert runtime.ring.written >= WALL_TICKS
        # SCHED_FIFO is granted wherever a thread may ask for it, and what the runtime reports
        # is what the kernel says of the thread that runs the ticks.
        [control] = tick_threads
        policy = os.sched_getscheduler(control)
        assert runtime.sched_fifo is policy_permitted(os.SCHED_FIFO, FIFO_PRIORITY)
        assert runtime.sched_fifo is (policy == os.SCHED_FIFO)
        if runtime.sched_fifo:
            assert os.sched_getparam(control).sched_priority == FIFO_PRIORITY
        rows = runtime.ring.read(0, limit=WALL_TICKS).rows
        wake = rows[:, runtime.ring.column("wake_s")]
        lateness = rows[:, runtime.ring.column("lateness_s")]
        missed = rows[:, runtime.ring.column("overrun")]
        # Absolute deadlines: each is the first plus a whole number of periods, exactly the
        # ticks elapsed plus the slots skipped (none expected, but counted if any).
        deadlines = wake - lateness
        slots = (deadlines - deadlines[0]) / PERIOD_S
        expected = np.arange(WALL_TICKS) + np.concatenate(([0.0], np.cumsum(missed[:-1])))
        np.testing.assert_allclose(slots, expected, atol=1e-6)
        if missed.sum() == 0:
            assert np.mean(np.diff(wake)) == pytest.approx(PERIOD_S, abs=2e-4)
            drift = (wake[-1] - wake[0]) - (WALL_TICKS - 1) * PERIOD_S
            assert abs(drift) <= lateness.max() + 1e-6
        assert (lateness >= 0.0).all()
        # The emergency stop goes out on this thread, not through the control thread.
        runtime.emergency_stop("test: keyboard shortcut")
        stimulator = holder["stimulator"]
        assert stimulator.emergency_threads == [threading.get_ident()]
        after = runtime.ring.written
        while runtime.ring.written < after + 2 and time.monotonic() < deadline:
            time.sleep(PERIOD_S / 4)
        latest = runtime.ring.latest()
        assert latest is not None
        assert latest["stim_current_mA1"] == 0.0
        assert latest["armed"] == 0.0
        assert station.supervisor.faults[0].kind is FaultKind.EMERGENCY_STOP
    finally:
        runtime.stop("test over")
    assert not runtime.running
    assert runtime.error is None
    stats = runtime.timing_statistics()
    assert stats["ticks"] >= WALL_TICKS
    assert stats["lateness_p99_s"] <= stats["lateness_max_s"]


def test_device_status_reports_states_and_errors() -> None:
    station = simulated_station(load_subject_config("nominal"), seed=SEED, eemg_mode="feature")
    runtime = station.runtime
    runtime.arm("Dr. Test")
    runtime.run_ticks(2)
    status = runtime.device_status()
    assert status["stimulator"]["state"] == "stimulating"
    assert status["supervisor"] == {"state": "armed", "faults": [], "conditions": []}
    assert status["runtime"] == {"running": False, "error": None}


def test_a_stalled_recording_pauses_and_disarms_at_the_grace_and_at_a_fresh_arming() -> None:
    station = simulated_station(load_subject_config("nominal"), seed=SEED, eemg_mode="feature")
    runtime = station.runtime
    last_commit_s: list[float | None] = [None]  # None: the recording works
    runtime.watch_recording(lambda: last_commit_s[0], 1.0)
    runtime.arm("therapist")
    runtime.run_ticks(10)
    assert runtime.supervisor.armed
    last_commit_s[0] = runtime.clock.now_ns() / 1e9  # nothing committed from now on
    grace_ticks = 28  # the 28th tick wakes 28 × 36 ms = 1.008 s later: the first >= 1 s
    runtime.run_ticks(grace_ticks - 1)
    assert runtime.supervisor.armed
    runtime.events.drain()
    before = runtime.ring.latest()
    assert before is not None
    assert before["stim_pulse_width_us1"] > 0.0  # stimulating when the grace runs out
    runtime.run_ticks(1)
    record = runtime.ring.latest()
    assert record is not None
    assert (record["armed"], record["paused"]) == (1.0, 1.0)  # paused, ramping down
    assert record["wake_s"] - last_commit_s[0] == pytest.approx(grace_ticks * PERIOD_S)
    kinds = [event.kind for event in runtime.events.drain()]
    assert kinds[:2] == [EventKind.RECORDING_STALLED, EventKind.PAUSED]
    # The pause ramps the pulses down, never up, and disarms once they are zero, within the
    # ramp's bound.
    widths = [before["stim_pulse_width_us1"], record["stim_pulse_width_us1"]]
    ramp_ticks = 1
    while runtime.supervisor.armed:
        runtime.run_ticks(1)
        widths.append(runtime.ring.latest()["stim_pulse_width_us1"])
        ramp_ticks += 1
    assert all(later <= earlier for earlier, later in pairwise(widths))
    assert widths[-2] == 0.0  # the last armed tick already sent nothing
    assert ramp_ticks * PERIOD_S <= RECORDING_RAMP_DOWN_S + PERIOD_S
    kinds = [event.kind for event in runtime.events.drain()]
    assert EventKind.DISARMED in kinds
    assert runtime.supervisor.state is SupervisorState.DISARMED  # a pause, no fault latched

    # Arming again while nothing records: disarmed within the very tick that arms.
    runtime.arm("therapist")
    runtime.run_ticks(1)
    assert runtime.ring.latest()["armed"] == 0.0
    last_commit_s[0] = None
    runtime.resume()
    runtime.arm("therapist")
    runtime.run_ticks(5)
    assert runtime.supervisor.armed
