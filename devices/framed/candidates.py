"""Every candidate frame of a buffer at once: where the sync header occurs, and which pass.

:class:`~devices.framed.codec.FrameDecoder` walks its buffer from candidate to candidate (a
position where the sync header matches). Checking each candidate's checksum in Python costs
per byte of the frame, so a stream with a false header every few bytes (noise, a wrong baud
rate) decoded at about 3 MB/s. Here both steps run over all candidates in numpy: the header
search compares shifted views of the buffer, and a checksum runs across every candidate at
once, which is linear in the buffer and gives the same verdict as
:meth:`~devices.framed.checksums.Checksum.compute` for each frame.

Both CRCs start at 0 and have no final XOR, so they are linear: the CRC of a body is the XOR of
what each of its bytes contributes at its position (the CRC of that byte followed by as many
zeros as the body has bytes after it). With one table per pair of positions, indexed by the
two bytes as a 16-bit word, a body's CRC is one lookup and one XOR per two bytes.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray

from devices.framed.checksums import CRC8_TABLE, CRC16_TABLE, Checksum

_CRC8 = np.array(CRC8_TABLE, dtype=np.uint8)
_CRC16 = np.array(CRC16_TABLE, dtype=np.uint16)
FEW_CANDIDATES = 16
"""Up to this many candidates are checked one by one, in Python: fewer than numpy's fixed cost
per call is worth."""


def sync_positions(data: NDArray[np.uint8], sync: bytes) -> NDArray[np.intp]:
    """Every position where ``sync`` starts in ``data``, overlapping matches included, in order
    (what repeated ``bytes.find`` from one past the previous match returns)."""
    n = len(data) - len(sync) + 1
    if n <= 0:
        return np.zeros(0, dtype=np.intp)
    match = data[:n] == sync[0]
    for offset in range(1, len(sync)):
        match &= data[offset : offset + n] == sync[offset]
    return np.flatnonzero(match)


@lru_cache(maxsize=8)
def contributions(checksum: Checksum, length: int) -> tuple[NDArray, NDArray]:
    """What bytes contribute to the CRC of a ``length``-byte body: ``single[j][b]`` for byte
    ``b`` at position ``j``, and ``pairs[k][b0 << 8 | b1]`` for bytes ``b0, b1`` at positions
    ``2k, 2k + 1`` (a few MB at most, built once per frame layout)."""
    values = np.arange(256)
    crc: NDArray
    if checksum is Checksum.CRC8:
        crc = _CRC8[values]  # one byte, nothing after it

        def after_a_zero(crc: NDArray) -> NDArray:
            return _CRC8[crc]

    else:
        crc = _CRC16[values]

        def after_a_zero(crc: NDArray) -> NDArray:
            return (crc << 8) ^ _CRC16[crc >> 8]

    rows = []
    for _ in range(length):  # from the last position back to the first
        rows.append(crc)
        crc = after_a_zero(crc)
    single = np.stack(rows[::-1])
    even, odd = single[0 : length - 1 : 2], single[1:length:2]
    pairs = np.bitwise_xor(even[:, :, None], odd[:, None, :]).reshape(len(odd), 1 << 16)
    return single, pairs


def checksums_match(
    data: NDArray[np.uint8],
    starts: NDArray[np.intp],
    *,
    body_offset: int,
    frame_bytes: int,
    checksum: Checksum,
) -> NDArray[np.bool_]:
    """Per candidate (a complete frame at each of ``starts``): whether the checksum over
    ``body_offset`` … the checksum equals the frame's last ``checksum.size`` bytes."""
    if checksum is Checksum.NONE or not len(starts):
        return np.ones(len(starts), dtype=bool)
    end = frame_bytes - checksum.size
    if len(starts) <= FEW_CANDIDATES:
        held = data.tobytes()
        return np.array(
            [
                checksum.compute(held[s + body_offset : s + end]) == held[s + end : s + frame_bytes]
                for s in starts.tolist()
            ],
            dtype=bool,
        )
    frames = sliding_window_view(data, frame_bytes)[starts]  # one row per candidate
    if checksum is Checksum.XOR8:
        return np.bitwise_xor.reduce(frames[:, body_offset:end], axis=1) == frames[:, end]
    length = end - body_offset
    single, pairs = contributions(checksum, length)
    words = frames[:, body_offset : body_offset + 2 * len(pairs)].view(">u2").astype(np.uint16)
    crc = np.zeros(len(starts), dtype=single.dtype)
    for k in range(len(pairs)):
        crc ^= pairs[k][words[:, k]]
    if length % 2:
        crc ^= single[length - 1][frames[:, end - 1]]
    if checksum is Checksum.CRC8:
        return crc == frames[:, end]
    return crc == (frames[:, end].astype(np.uint16) << 8) | frames[:, end + 1]
