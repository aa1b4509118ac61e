"""Every incremental decoder is linear in what one ``feed`` call hands it.

No wall clock: each decoder's buffer is replaced by a :class:`CountingBuffer`, which adds up the
bytes its scans examine, its slices copy and its deletions move. For linear decoding that work
grows like the input; a decoder that deletes or rescans per record grows with its square.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, SupportsIndex

import numpy as np
import pytest

from devices.framed.codec import FrameDecoder
from devices.framed.spec import EMG_INT24_2CH_4KHZ
from devices.razor.codec import RazorOutput, RazorParser
from devices.rehastim2.codec import PacketDecoder
from devices.stream_decoding import MAX_DISCARD_RECORD_BYTES, DiscardedBytes

SIZE = 256 << 10
"""The smaller input; the larger one is four times as long."""


class CountingBuffer(bytearray):
    """A bytearray that counts the bytes its find, slicing and deletion touch."""

    work = 0

    def find(
        self, sub: Any, start: SupportsIndex | None = None, end: SupportsIndex | None = None
    ) -> int:
        first = 0 if start is None else int(start)
        last = len(self) if end is None else min(int(end), len(self))
        found = super().find(sub, first, last)
        self.work += (found + 1 if found >= 0 else last) - first
        return found

    def __getitem__(self, key: Any) -> Any:
        item = super().__getitem__(key)
        if isinstance(key, slice):
            self.work += len(item)
        return item

    def __delitem__(self, key: Any) -> None:
        if isinstance(key, slice):
            self.work += len(self) - len(range(*key.indices(len(self))))
        super().__delitem__(key)


def _noise(size: int, seed: int) -> bytes:
    return np.random.default_rng(seed).integers(0, 256, size, dtype=np.uint8).tobytes()


def _sm2_noise(size: int) -> bytes:
    return _noise(size, 1)  # a start byte 0xF0 every 256 bytes on average


def _emg_false_syncs(size: int) -> bytes:
    """Noise with a sync header every half frame: each header starts a candidate failing its CRC."""
    noise = bytearray(_noise(size, 2))
    for at in range(0, size - 1, EMG_INT24_2CH_4KHZ.frame_bytes // 2):
        noise[at : at + 2] = EMG_INT24_2CH_4KHZ.sync
    return bytes(noise)


def _razor_text_without_newlines(size: int) -> bytes:
    return _noise(size, 3).replace(b"\n", b"x")


def _razor_binary_unsynced(size: int) -> bytes:
    return _noise(size, 4)


DECODERS: dict[str, tuple[Callable[[], Any], Callable[[int], bytes]]] = {
    "sm2 noise": (PacketDecoder, _sm2_noise),
    "sm2 zeros": (PacketDecoder, bytes),
    "framed emg zeros": (lambda: FrameDecoder(EMG_INT24_2CH_4KHZ), bytes),
    "framed emg false syncs": (lambda: FrameDecoder(EMG_INT24_2CH_4KHZ), _emg_false_syncs),
    "razor text without newlines": (RazorParser, _razor_text_without_newlines),
    "razor binary before synch": (
        lambda: RazorParser(RazorOutput.BINARY_SENSORS_CALIBRATED),
        _razor_binary_unsynced,
    ),
}


def _work(make: Callable[[], Any], stream: bytes) -> tuple[int, int]:
    """(buffer work, records) for one decoder fed ``stream`` in one call."""
    decoder = make()
    decoder._buffer = CountingBuffer()  # the decoders' buffer attribute, instrumented
    records = decoder.feed(stream)
    return decoder._buffer.work, len(records)


@pytest.mark.parametrize("name", DECODERS)
def test_one_call_of_four_times_the_bytes_costs_four_times_the_work(name: str) -> None:
    make, workload = DECODERS[name]
    small, _ = _work(make, workload(SIZE))
    large, large_records = _work(make, workload(4 * SIZE))
    assert large_records >= 4 * SIZE // MAX_DISCARD_RECORD_BYTES - 1  # the garbage is reported
    # Linear: 4× the input, about 4× the work (quadratic decoding gives 16×), and a few buffer
    # passes per input byte at most.
    assert large <= 4.5 * small
    assert large <= 8 * 4 * SIZE


def test_one_long_run_of_garbage_is_copied_once_into_its_records() -> None:
    source = CountingBuffer(bytes(4 * SIZE))  # zeros: no start byte, no sync, one long run
    records: list = []
    discards = DiscardedBytes(lambda reason, data: (reason, data))
    discards.add(source, 0, len(source), "garbage", records)
    assert source.work == len(source)  # each byte sliced once, never the remainder per record
    assert len(records) == 4 * SIZE // MAX_DISCARD_RECORD_BYTES
    assert {len(data) for _, data in records} == {MAX_DISCARD_RECORD_BYTES}
