"""The ring buffer: every row once and in order, losses counted, never a torn row."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from server.runtime.ring_buffer import RingBuffer

FIELDS = ("tick", "a", "b")


def _record(k: int) -> dict[str, float]:
    return {"tick": float(k), "a": 2.0 * k, "b": -float(k)}


def test_reader_sees_every_row_once_in_order() -> None:
    buffer = RingBuffer(FIELDS, capacity=8)
    cursor, seen = 0, []
    for k in range(50):
        buffer.append(_record(k))
        if k % 3 == 0:
            batch = buffer.read(cursor)
            assert batch.dropped == 0
            seen += list(batch.rows[:, 0])
            cursor = batch.next
    seen += list(buffer.read(cursor).rows[:, 0])
    assert seen == [float(k) for k in range(50)]


def test_a_slow_reader_loses_the_oldest_rows_and_is_told() -> None:
    buffer = RingBuffer(FIELDS, capacity=8)
    for k in range(20):
        buffer.append(_record(k))
    batch = buffer.read(0)
    assert batch.dropped == 12
    assert batch.first == 12
    np.testing.assert_array_equal(batch.rows[:, 0], np.arange(12, 20))
    assert buffer.read(batch.next).rows.shape == (0, 3)
    assert buffer.read(15, limit=2).rows[:, 0].tolist() == [15.0, 16.0]


def test_latest_and_schema() -> None:
    buffer = RingBuffer(FIELDS, capacity=4)
    assert buffer.latest() is None
    buffer.append(_record(3))
    assert buffer.latest() == {"tick": 3.0, "a": 6.0, "b": -3.0}
    assert buffer.column("b") == 2
    with pytest.raises(KeyError):
        buffer.append({"tick": 1.0, "a": 1.0})
    with pytest.raises(ValueError, match="unique"):
        RingBuffer(("a", "a"), capacity=4)


def test_concurrent_reader_never_gets_a_torn_row() -> None:
    """Each row's fields belong to one tick, whatever the writer does meanwhile."""
    buffer = RingBuffer(FIELDS, capacity=16)
    total = 20_000
    done = threading.Event()
    rows: list[np.ndarray] = []
    dropped = 0

    def read() -> None:
        nonlocal dropped
        cursor = 0
        while not done.is_set() or cursor < buffer.written:
            batch = buffer.read(cursor)
            rows.append(batch.rows)
            dropped += batch.dropped
            cursor = batch.next

    reader = threading.Thread(target=read)
    reader.start()
    for k in range(total):
        buffer.append(_record(k))
    done.set()
    reader.join(timeout=30)
    assert not reader.is_alive()
    got = np.concatenate(rows)
    np.testing.assert_array_equal(got[:, 1], 2.0 * got[:, 0])
    np.testing.assert_array_equal(got[:, 2], -got[:, 0])
    assert np.all(np.diff(got[:, 0]) > 0)  # in order, no row twice
    assert len(got) + dropped == total
