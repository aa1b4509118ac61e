"""The sensor-gaps benchmark's summary of one stream."""

from __future__ import annotations

from bench.sensor_gaps import gaps_line


def test_a_stream_that_stops_for_70_ms_shows_one_gap_over_each_threshold() -> None:
    times = [9.0, 10.0, 10.005, 10.010, 10.080, 10.085]  # the first is before the window
    line = gaps_line("angle read", times, since=10.0)
    assert line.endswith(
        "angle read: 5 messages, gap p50 5.0 ms, p99 68.1 ms, max 70.0 ms; "
        ">25 ms 1, >40 ms 1, >60 ms 1"
    )
    assert gaps_line("razor read", [9.0], since=10.0).endswith("razor read: no messages")
