"""What every incremental decoder of a byte stream does with bytes that form no record.

The ScienceMode 2, framed-serial and Razor decoders never raise on line noise: bytes they
skip while resynchronising are gathered and reported as one error record per run of garbage
(docs/safety.md: bad input gets a clear report), at most :data:`MAX_DISCARD_RECORD_BYTES` each, so
a stream of noise cannot grow one record without bound.

Decoding stays linear in its input however much arrives in one call: a decoder scans its buffer
by offset, copies each skipped byte once (into its record, here) and deletes the consumed prefix
once per ``feed``, never once per record.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Generic, TypeVar

MAX_DISCARD_RECORD_BYTES = 4096
"""Largest run of skipped bytes reported in one error record."""

R = TypeVar("R")


class DiscardedBytes(Generic[R]):
    """Collects skipped bytes; ``make_record(reason, data)`` builds the decoder's error record."""

    def __init__(self, make_record: Callable[[str, bytes], R]) -> None:
        self._make_record = make_record
        self._data = bytearray()
        self._reason = ""

    def add(self, source: bytes | bytearray, start: int, end: int, reason: str, out: list) -> None:
        """Skip ``source[start:end]``; a run's first reason names it. Full runs go into ``out``."""
        if not self._data:
            self._reason = reason
        if end - start < MAX_DISCARD_RECORD_BYTES - len(self._data):
            self._data += source[start:end]  # the common case: the run's record is not full
            return
        while start < end:
            if not self._data:
                self._reason = reason
            take = min(end - start, MAX_DISCARD_RECORD_BYTES - len(self._data))
            self._data += source[start : start + take]
            start += take
            if len(self._data) >= MAX_DISCARD_RECORD_BYTES:
                self.flush(out)

    def flush(self, out: list) -> None:
        """Report the run gathered so far (a valid record or the stream's end follows it)."""
        if self._data:
            out.append(self._make_record(self._reason, bytes(self._data)))
            self._data.clear()
