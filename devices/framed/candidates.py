"""Every candidate frame of a buffer at once: where the sync header occurs, and which pass.

:class:`~devices.framed.codec.FrameDecoder` walks its buffer from candidate to candidate (a
position where the sync header matches). Checking each candidate's checksum in Python costs
per byte of the frame, so a stream with a false header every few bytes (noise, a wrong baud
rate) decoded at about 3 MB/s. Here both steps run over all candidates in numpy: the header
search compares shifted views of the buffer, and a checksum runs one byte column at a time
across every candidate (a CRC through its 256-entry table), which is linear in the buffer and
gives the same verdict as :meth:`~devices.framed.codec.Checksum.compute` for each frame.
"""

from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray

from devices.framed.checksums import CRC8_TABLE, CRC16_TABLE, Checksum

_CRC8 = np.array(CRC8_TABLE, dtype=np.uint8)
_CRC16 = np.array(CRC16_TABLE, dtype=np.uint16)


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
    frames = sliding_window_view(data, frame_bytes)[starts]  # one row per candidate
    end = frame_bytes - checksum.size
    if checksum is Checksum.XOR8:
        return np.bitwise_xor.reduce(frames[:, body_offset:end], axis=1) == frames[:, end]
    if checksum is Checksum.CRC8:
        crc8 = np.zeros(len(starts), dtype=np.uint8)
        for column in range(body_offset, end):
            crc8 = _CRC8[crc8 ^ frames[:, column]]
        return crc8 == frames[:, end]
    crc16 = np.zeros(len(starts), dtype=np.uint16)
    for column in range(body_offset, end):
        crc16 = (crc16 << 8) ^ _CRC16[(crc16 >> 8) ^ frames[:, column]]
    stored = (frames[:, end].astype(np.uint16) << 8) | frames[:, end + 1]
    return crc16 == stored
