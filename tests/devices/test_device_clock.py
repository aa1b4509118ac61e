"""The emulators' clock-rate knob: a device crystal ``clock_ppm`` off the host's, on an injected
host clock (no sleeps: ten host minutes of a stimulator's raster run in a second)."""

from __future__ import annotations

import math

import pytest

from devices.device_clock import MAX_CLOCK_PPM, DriftingClock
from devices.framed.emg_emulator import EmgEmulator
from devices.rehastim1 import codec as sm1
from devices.rehastim1.emulator import TICK_PERIOD_S, RehaStim1Emulator, StimulusPeriod

MAIN_TIME_S = 0.036


class HostClock:
    """The host's monotonic seconds, advanced by the test."""

    def __init__(self, start_s: float = 100.0) -> None:
        self.now_s = start_s

    def __call__(self) -> float:
        return self.now_s


def test_a_drifting_clock_runs_its_ppm_fast_from_the_hosts_time_at_start() -> None:
    host = HostClock()
    fast, slow = DriftingClock(200.0, host), DriftingClock(-200.0, host)
    assert fast() == slow() == host.now_s
    host.now_s += 600.0
    assert fast() - 100.0 == pytest.approx(600.12, abs=1e-9)
    assert slow() - 100.0 == pytest.approx(599.88, abs=1e-9)


@pytest.mark.parametrize("ppm", [math.nan, math.inf, MAX_CLOCK_PPM + 1, -MAX_CLOCK_PPM - 1])
def test_an_impossible_crystal_is_refused_naming_the_option(ppm: float) -> None:
    with pytest.raises(ValueError, match="clock_ppm"):
        DriftingClock(ppm)
    with pytest.raises(ValueError, match="clock_ppm"):
        EmgEmulator(clock_ppm=ppm)


def stimulator_periods(ppm: float, host_s: float) -> list[StimulusPeriod]:
    """The periods a RehaStim 1 emulator ``ppm`` fast delivers in ``host_s`` of host time."""
    host = HostClock()
    periods: list[StimulusPeriod] = []
    emulator = RehaStim1Emulator(on_period=periods.append, clock=host, clock_ppm=ppm)
    emulator.on_bytes(sm1.encode_init([1, 2], group_time_ms=3.0, main_time_ms=1e3 * MAIN_TIME_S))
    emulator.on_bytes(sm1.encode_update([(1, 0, 200, 10), (2, 0, 200, 10)]))
    start_s = host.now_s
    for step in range(round(host_s / TICK_PERIOD_S)):
        host.now_s = start_s + (step + 1) * TICK_PERIOD_S
        emulator.tick()
    return periods


@pytest.mark.parametrize("ppm", [200.0, 0.0, -200.0])
def test_the_stimulators_raster_runs_on_its_own_crystal(ppm: float) -> None:
    host_s = 600.0
    periods = stimulator_periods(ppm, host_s)
    # Ten host minutes are 600·(1 + ppm·1e-6) s of the device's: 16 670 / 16 667 / 16 663
    # periods, each exactly one main time apart on its clock.
    assert len(periods) == math.floor(host_s * (1 + ppm * 1e-6) / MAIN_TIME_S) + 1
    t = [period.t_s for period in periods]
    assert t[-1] - t[0] == pytest.approx((len(t) - 1) * MAIN_TIME_S, abs=1e-6)


def test_the_emg_amplifiers_samples_run_on_its_own_crystal() -> None:
    sent = {}
    for ppm in (200.0, -200.0):
        host = HostClock()
        emulator = EmgEmulator(clock=host, clock_ppm=ppm)
        start_s = host.now_s
        for step in range(30_000):  # 60 host seconds, one emulator tick (2 ms) at a time
            host.now_s = start_s + (step + 1) * 0.002
            emulator.tick()
        # Not started: every frame it sends is counted as suppressed.
        sent[ppm] = emulator.counters.messages_suppressed
        assert emulator.stimuli == pytest.approx(60.0 * (1 + ppm * 1e-6) / MAIN_TIME_S, abs=1)
    # 4 kHz on its crystal: 8-sample frames 30 000 · (1 ± 200e-6), 6 more and 6 fewer.
    assert sent[200.0] == pytest.approx(30_006, abs=1)
    assert sent[-200.0] == pytest.approx(29_994, abs=1)
