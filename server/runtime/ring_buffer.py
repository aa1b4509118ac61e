"""The preallocated ring buffer between the control thread and everything that reads its ticks.

DESIGN.md §3: the control thread only writes tick records here; the recorder (to the
database), the live publisher (WebSocket, viser) and the statistics read them on their own
threads. One schema (the field names, fixed at construction) serves all of them (STYLE.md,
viser's typed messages).

One writer, any number of readers, no locks on the write path (a seqlock): the writer fills a
row, then publishes it by advancing ``written``; a reader copies the rows it has not seen and
checks ``written`` again afterwards: any row the writer may have overwritten meanwhile is
counted as dropped, never returned half-written. A reader that falls behind by more than the
capacity loses the oldest rows (``dropped``), which is what the live view wants; the recorder
reads at least once a second, far within the capacity.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class Batch:
    """Rows ``first`` .. ``first + len(rows) - 1`` of the stream, and how many were lost."""

    first: int
    rows: np.ndarray
    dropped: int

    @property
    def next(self) -> int:
        """The sequence number to read from next."""
        return self.first + len(self.rows)


class RingBuffer:
    """``capacity`` rows of float64 tick records with the columns ``fields``."""

    def __init__(self, fields: Sequence[str], capacity: int) -> None:
        if capacity < 2:
            raise ValueError(f"capacity: need at least 2 rows, got {capacity}")
        if len(set(fields)) != len(fields):
            raise ValueError("fields: every column name must be unique")
        self.fields = tuple(fields)
        self.capacity = capacity
        self._index = {name: i for i, name in enumerate(self.fields)}
        self._rows = np.zeros((capacity, len(self.fields)))
        self.written = 0
        """Rows published so far (the next row's sequence number)."""
        self._claimed = 0

    def column(self, name: str) -> int:
        """The column index of ``name``."""
        return self._index[name]

    def append(self, record: Mapping[str, float]) -> int:
        """Write one record (every field must be present); returns its sequence number."""
        seq = self.written
        self._claimed = seq + 1  # announce the slot before touching it (seqlock)
        row = self._rows[seq % self.capacity]
        for i, name in enumerate(self.fields):
            row[i] = record[name]
        self.written = seq + 1  # publish: readers see the row only from now on
        return seq

    def read(self, since: int, limit: int | None = None) -> Batch:
        """The rows from sequence number ``since`` on (at most ``limit``), oldest first."""
        end = self.written
        if limit is not None:
            end = min(end, since + limit)
        start = max(since, end - self.capacity)
        rows = self._copy(start, end)
        # Rows the writer reached while we copied may be torn: drop them, never return them.
        # ``_claimed``, not ``written``: the row being filled (not yet published) already
        # overwrites the slot of the row ``capacity`` before it.
        overwritten = self._claimed - self.capacity
        if overwritten > start:
            cut = min(overwritten - start, len(rows))
            rows = rows[cut:]
            start += cut
        return Batch(first=start, rows=rows, dropped=start - since)

    def latest(self) -> dict[str, float] | None:
        """The newest record as a mapping, or None before the first tick."""
        batch = self.read(max(self.written - 1, 0))
        if len(batch.rows) == 0:
            return None
        return dict(zip(self.fields, (float(x) for x in batch.rows[-1]), strict=True))

    def _copy(self, start: int, end: int) -> np.ndarray:
        count = end - start
        if count <= 0:
            return np.empty((0, len(self.fields)))
        first = start % self.capacity
        if first + count <= self.capacity:
            return self._rows[first : first + count].copy()
        return np.concatenate((self._rows[first:], self._rows[: first + count - self.capacity]))
