"""Nothing blocks the tick: arming initialises the stimulator on the caller's thread, a fault's
stop I/O runs on the stopper thread, the tick's device calls share one budget, and fits run off
the control thread and apply at a later tick boundary (deterministically on a virtual clock)."""

from __future__ import annotations

import math
import threading
from collections.abc import Mapping, Sequence
from concurrent.futures import Future
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from control_core.calibration import Phase
from control_core.fitting import FitRequest
from control_core.pipeline import CALIBRATION_STEP_CODES
from control_core.signals import PulseCommand
from devices.interfaces import (
    AngleSample,
    DeviceError,
    EmgFrames,
    Stimulator,
)
from devices.simulated import load_subject_config
from server.runtime.clock import MonotonicClock, VirtualClock
from server.runtime.fits import VIRTUAL_FIT_DELAY_TICKS, FitWorker
from server.runtime.headless import simulated_station
from server.runtime.runtime import RuntimeOptions
from server.runtime.tick import (
    DEVICE_BUDGET_NS,
    UPDATE_ACK_MIN_S,
    UPDATE_RESERVE_NS,
    StationDevices,
)
from server.safety.events import EventKind
from server.safety.supervisor import ArmRefused, FaultKind, SupervisorState
from server.simulation import run_session
from tests.server.device_wrappers import FaultyAngle, FaultyEmg, SpyStimulator
from tests.waiting import gathered, wait_until

SEED = 7
FITTING = CALIBRATION_STEP_CODES[Phase.FITTING.value]
DONE = CALIBRATION_STEP_CODES[Phase.DONE.value]


class BlockingStopStimulator(SpyStimulator):
    """``stop`` blocks until ``release`` is set (a device that takes its full timeout and more);
    ``init`` records the thread it ran on and may fail."""

    def __init__(self, inner: Stimulator) -> None:
        super().__init__(inner)
        self.block_stops = False
        self.stopping = threading.Event()
        self.release = threading.Event()
        self.init_threads: list[str] = []
        self.fail_init: DeviceError | None = None
        self.update_timeouts: list[float] = []

    def init(self, channels: Sequence[int], period_s: float, timeout_s: float) -> float:
        self.init_threads.append(threading.current_thread().name)
        if self.fail_init is not None:
            raise self.fail_init
        return super().init(channels, period_s, timeout_s)

    def update(self, pulses: Mapping[int, PulseCommand], timeout_s: float) -> None:
        self.update_timeouts.append(timeout_s)
        super().update(pulses, timeout_s)

    def stop(self, timeout_s: float) -> None:
        if self.block_stops:
            self.stopping.set()
            self.release.wait()
        super().stop(timeout_s)


def _station(clock: VirtualClock | MonotonicClock | None = None):
    spies: dict[str, object] = {}

    def wrap(devices: StationDevices) -> StationDevices:
        stimulator = BlockingStopStimulator(devices.stimulator)
        angle = FaultyAngle(devices.angle)
        emg = FaultyEmg(devices.emg)
        spies.update(stimulator=stimulator, angle=angle, emg=emg)
        return StationDevices(stimulator, emg, angle, devices.channels)

    options = RuntimeOptions(fifo_priority=None, freeze_gc=False)
    station = simulated_station(
        load_subject_config("nominal"),
        seed=SEED,
        eemg_mode="feature",
        clock=clock,
        options=options,
        wrap_devices=wrap,
    )
    return station, spies


def _invalid_angle(sample: AngleSample, _last: AngleSample | None) -> AngleSample:
    return replace(sample, valid=False)


# -- arming: the stimulator is initialised before Arm is submitted ------------------------------


def test_arming_initialises_the_stimulator_before_the_tick_applies_it() -> None:
    station, spies = _station()
    stimulator: BlockingStopStimulator = spies["stimulator"]
    runtime = station.runtime
    future = runtime.arm("Dr. Test")
    # The initialisation is done and no tick has run: the Arm only waits for a boundary.
    assert stimulator.calls.count("init") == 1
    assert runtime.ticks == 0
    assert not future.done()
    assert station.supervisor.state is SupervisorState.DISARMED
    runtime.run_ticks(1)
    future.result(timeout=0)
    assert station.supervisor.armed
    runtime.run_ticks(5)
    assert stimulator.calls.count("init") == 1  # never on a tick


def test_arming_initialises_on_the_callers_thread_not_the_control_thread() -> None:
    station, spies = _station(MonotonicClock())
    stimulator: BlockingStopStimulator = spies["stimulator"]
    runtime = station.runtime
    runtime.start()
    try:
        runtime.arm("Dr. Test").result(timeout=5.0)
        assert stimulator.init_threads == [threading.current_thread().name]
        assert station.supervisor.armed
    finally:
        runtime.stop("test end")


def test_a_failed_initialisation_refuses_the_arming_without_a_tick() -> None:
    station, spies = _station()
    stimulator: BlockingStopStimulator = spies["stimulator"]
    stimulator.fail_init = DeviceError("no answer to InitChannelListMode")
    future = station.runtime.arm("Dr. Test")
    with pytest.raises(ArmRefused, match="could not be initialised"):
        future.result(timeout=0)
    assert station.runtime.ticks == 0
    kinds = [event.kind for event in station.runtime.events.drain()]
    assert EventKind.ARM_REFUSED in kinds


def test_a_stop_after_the_initialisation_makes_the_arming_initialise_again() -> None:
    station, spies = _station()
    stimulator: BlockingStopStimulator = spies["stimulator"]
    runtime = station.runtime
    runtime.arm("Dr. Test")
    runtime.run_ticks(3)
    runtime.disarm("pause")
    runtime.run_ticks(1)
    assert stimulator.calls.count("stop") == 1
    runtime.arm("Dr. Test")
    runtime.run_ticks(1)
    assert stimulator.calls.count("init") == 2  # a stopped stimulator needs its init again
    assert station.supervisor.armed


# -- a fault's stop I/O does not hold the tick ---------------------------------------------------


def test_a_blocking_stop_does_not_delay_the_next_ticks() -> None:
    """The stimulator's stop blocks (as long as the test wants); the latch is immediate and
    the control thread goes on ticking, sending nothing."""
    station, spies = _station(MonotonicClock())
    stimulator: BlockingStopStimulator = spies["stimulator"]
    angle: FaultyAngle = spies["angle"]
    runtime = station.runtime
    runtime.start()
    try:
        runtime.arm("Dr. Test").result(timeout=5.0)
        wait_until(lambda: runtime.ticks > 5, what="armed ticks")
        stimulator.block_stops = True
        angle.fault = _invalid_angle
        wait_until(stimulator.stopping.is_set, what="the stopper entering stop()")
        assert station.supervisor.state is SupervisorState.FAULTED
        updates = stimulator.calls.count("update")
        at_stop = runtime.ticks
        wait_until(lambda: runtime.ticks >= at_stop + 10, what="ticks during the blocked stop")
        assert not stimulator.release.is_set()  # still inside stop(): it blocked no tick
        assert stimulator.calls.count("update") == updates  # latched: nothing sent meanwhile
        latest = station.runtime.ring.latest()
        assert latest is not None
        assert latest["armed"] == 0.0
        assert latest["fault"] > 0.0
        assert station.supervisor.faults[0].kind is FaultKind.ANGLE_INVALID
    finally:
        stimulator.release.set()
        runtime.stop("test end")
    events = station.runtime.events.drain()
    assert any(event.kind is EventKind.STIMULATOR_STOPPED for event in events)


# -- one device budget per tick --------------------------------------------------------------------


def test_reads_and_update_share_one_budget_from_the_deadline() -> None:
    clock = VirtualClock()
    station, spies = _station(clock)
    stimulator: BlockingStopStimulator = spies["stimulator"]
    angle: FaultyAngle = spies["angle"]
    emg: FaultyEmg = spies["emg"]
    read_timeouts: list[float] = []
    cost_ns = 12_000_000
    inner_emg_read, inner_angle_read = emg.read_frames, angle.read

    def emg_read(timeout_s: float) -> EmgFrames:
        read_timeouts.append(timeout_s)
        clock.advance(cost_ns)
        return inner_emg_read(timeout_s)

    def angle_read(timeout_s: float) -> AngleSample:
        read_timeouts.append(timeout_s)
        clock.advance(cost_ns)
        return inner_angle_read(timeout_s)

    emg.read_frames = emg_read  # type: ignore[method-assign]
    angle.read = angle_read  # type: ignore[method-assign]
    runtime = station.runtime
    runtime.arm("Dr. Test")
    runtime.run_ticks(3)
    reads = (DEVICE_BUDGET_NS - UPDATE_RESERVE_NS) / 1e9
    # Each tick: the reads share the budget less the update's reserve (30 - 8 = 22 ms): the
    # EMG read first, the angle read what is left (22 - 12 = 10 ms), never two full timeouts
    # in series (this station's amplifier answers every read; a stimulus-locked one is not read
    # in the tick but waited for by the tick clock). The update gets what is left (6 ms), but
    # at least the device's response time.
    expected = [reads, reads - 0.012] * 3
    assert read_timeouts == [pytest.approx(timeout, abs=1e-12) for timeout in expected]
    assert stimulator.update_timeouts[-3:] == [UPDATE_ACK_MIN_S] * 3


def test_a_late_tick_has_less_budget_and_a_spent_one_gives_zero() -> None:
    clock = VirtualClock()
    station, _ = _station(clock)
    tick = station.runtime.tick
    deadline = clock.now_ns()
    end = tick.budget_end_ns(deadline)
    assert tick.remaining_s(end) == DEVICE_BUDGET_NS / 1e9
    clock.advance(20_000_000)  # woke 20 ms late
    assert tick.remaining_s(end) == pytest.approx(0.010, abs=1e-12)
    clock.advance(20_000_000)
    assert tick.remaining_s(end) == 0.0


# -- fits off the control thread -------------------------------------------------------------------


def test_the_calibration_fit_applies_at_the_next_tick_boundary_on_the_virtual_clock() -> None:
    station, _ = _station()
    runtime = station.runtime
    pipeline = runtime.tick.pipeline
    runtime.arm("Dr. Test")
    fit_tick = None
    for _ in range(400):
        runtime.run_ticks(1)
        record = runtime.ring.latest()
        assert record is not None
        if record["calibration_step"] == FITTING:
            fit_tick = int(record["tick"])
            break
    assert fit_tick is not None
    assert fit_tick > 100
    # The tick that completed the data did not fit them: the fit waits for a later boundary.
    assert pipeline.results.muscle1.lambda_range is None
    assert runtime.fits.busy
    runtime.run_ticks(VIRTUAL_FIT_DELAY_TICKS)
    record = runtime.ring.latest()
    assert record is not None
    assert record["tick"] == fit_tick + VIRTUAL_FIT_DELAY_TICKS
    assert record["calibration_step"] == DONE
    found = pipeline.results.muscle1.lambda_range
    assert found is not None
    assert 0.0 < found.curve.threshold < found.curve.saturation
    applied = pipeline.config.muscle(1).recruitment_curve
    assert applied is not None
    assert applied.threshold == found.curve.threshold
    assert not runtime.fits.busy
    # While the fit ran the muscle ramped towards the machine's v = 0 instead of jumping.
    rows = runtime.ring.read(0).rows
    v1 = rows[:, runtime.ring.column("v1")]
    assert v1[fit_tick - 1] > 0.02
    assert v1[fit_tick] > 0.0
    assert np.all(np.abs(np.diff(v1[fit_tick - 1 : fit_tick + 3])) <= 0.02 + 1e-12)


def test_the_fit_worker_runs_requests_on_its_own_thread_and_hands_them_back_later() -> None:
    release = threading.Event()
    ran_on: list[str] = []

    def slow_fit(x: float) -> float:
        ran_on.append(threading.current_thread().name)
        release.wait()
        return 2.0 * x

    worker = FitWorker(virtual=False)
    request = FitRequest("test", slow_fit, (21.0,))
    worker.submit(request, tick=10)
    try:
        assert worker.ready(11) == []  # still fitting: the ticks go on without it
        assert worker.busy
        release.set()
        handed: list[tuple[FitRequest, Future[Any]]] = []
        wait_until(lambda: bool(gathered(handed, worker.ready(11))), what="the value")
        ((done, future),) = handed
        assert done is request
        assert future.result() == 42.0
        assert ran_on[0].startswith("fes-fit")
        assert not worker.busy
    finally:
        release.set()
        worker.close()


def test_a_virtual_fit_is_computed_at_once_and_applied_exactly_later() -> None:
    worker = FitWorker(virtual=True)
    request = FitRequest("test", math.sqrt, (16.0,))
    worker.submit(request, tick=5)
    for tick in range(5, 5 + VIRTUAL_FIT_DELAY_TICKS):
        assert worker.ready(tick) == []
    ((done, future),) = worker.ready(5 + VIRTUAL_FIT_DELAY_TICKS)
    assert done is request
    assert future.result() == 4.0


def test_a_stale_fit_changes_nothing() -> None:
    """A fit whose procedure ended meanwhile (another phase) is ignored."""
    station, _ = _station()
    pipeline = station.runtime.tick.pipeline
    stale = FitRequest("lambda_range", math.sqrt, (1.0,))
    assert pipeline.complete_fit(stale, 1.0) is False
    assert pipeline.results.muscle1.lambda_range is None


# -- simulate session under the supervisor, deterministic ----------------------------------------


def test_a_simulated_session_is_bit_for_bit_reproducible_with_its_supervisor_columns() -> None:
    subject = load_subject_config("nominal")
    first = run_session(subject, seed=SEED, eemg_mode="raw", duration_s=25.0)
    again = run_session(subject, seed=SEED, eemg_mode="raw", duration_s=25.0)
    assert first.columns.keys() == again.columns.keys()
    for name, column in first.columns.items():
        np.testing.assert_array_equal(column, again.columns[name], name)
    # Under the supervisor: armed from the first tick, no fault on a healthy subject, and the
    # calibration fits (done off the tick) found both muscles' curves.
    assert first.columns["armed"][0] == 1.0
    assert np.all(first.columns["fault"] == 0.0)
    assert np.count_nonzero(first.columns["calibration_step"] == FITTING) >= 2
    assert first.results.muscle1.lambda_range is not None
    assert first.results.muscle2.lambda_range is not None
