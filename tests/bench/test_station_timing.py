"""The station timing benchmark's missed updates and the station file it writes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bench.station_timing import PERIOD_S, limit, missed_updates, station_file
from devices.station import EMG, IMU, STIMULATOR, load_station_config


def test_a_gap_of_n_periods_misses_n_minus_one_updates_before_the_tick_after_it() -> None:
    slots = np.array([0, 1, 2, 5, 6, 8])  # the ticks of slots 3, 4 and 7 never ran
    wake_s = 100.0 + slots * PERIOD_S + np.array([0, 1, -1, 2, 0, 1]) * 1e-3  # 2 ms jitter
    assert missed_updates(wake_s).tolist() == [0, 0, 0, 2, 0, 1]


def test_the_station_file_of_the_printed_ports_names_the_real_drivers(tmp_path: Path) -> None:
    ports = {"stimulator": "/dev/pts/4", "imu": "/dev/pts/5", "emg": "/dev/pts/6"}
    ports["angle_encoder"] = "/dev/pts/7"
    path = tmp_path / "station.toml"
    path.write_text(station_file(ports))
    config = load_station_config(path)
    assert config.role(STIMULATOR).driver == "sciencemode2"
    assert config.role(STIMULATOR).port == "/dev/pts/4"
    assert config.role(EMG).port == "/dev/pts/6"
    assert config.role(IMU).driver == "razor"
    assert all(role.is_real for role in config.roles)


def test_the_limit_is_the_wake_up_when_lateness_makes_most_of_the_latency() -> None:
    assert limit(0.004, 0.003).startswith("limited by waking late")
    assert limit(0.004, 0.003).endswith("lateness p99 3.000 ms of 4.000 ms")
    assert limit(0.00327, 0.00003).startswith("limited by the tick's work up to the update's")
