"""The frame checksums of the framed serial streams (:mod:`devices.framed.codec`).

Each is a pure function of the bytes it covers; :data:`CRC8_TABLE` and :data:`CRC16_TABLE`
are the byte-at-a-time tables of the two CRCs, shared by the per-frame functions here and the
decoder's check of all candidate frames at once (:mod:`devices.framed.candidates`).
"""

from __future__ import annotations

import binascii
from enum import Enum


def _crc_table(polynomial: int, width: int) -> tuple[int, ...]:
    top, mask = 1 << (width - 1), (1 << width) - 1
    table = []
    for value in range(256):
        crc = value << (width - 8)
        for _ in range(8):
            crc = ((crc << 1) ^ polynomial) & mask if crc & top else (crc << 1) & mask
        table.append(crc)
    return tuple(table)


CRC8_TABLE = _crc_table(0x07, 8)
"""CRC-8 (polynomial 0x07): the CRC of one byte ``b`` after a CRC ``c`` is ``CRC8_TABLE[c ^ b]``."""
CRC16_TABLE = _crc_table(0x1021, 16)
"""CRC-16/XMODEM: after a CRC ``c``, one byte ``b`` gives
``((c << 8) & 0xFFFF) ^ CRC16_TABLE[(c >> 8) ^ b]``."""


def crc8_07(data: bytes) -> int:
    """CRC-8, polynomial 0x07, init 0, no reflection, no final XOR ("123456789" → 0xF4)."""
    crc = 0
    for byte in data:
        crc = CRC8_TABLE[crc ^ byte]
    return crc


def crc16_xmodem(data: bytes) -> int:
    """CRC-16/XMODEM: polynomial 0x1021, init 0, no reflection ("123456789" → 0x31C3); the
    standard library's CRC-CCITT with initial value 0 is exactly this one, in C."""
    return binascii.crc_hqx(data, 0)


def xor8(data: bytes) -> int:
    """XOR of all bytes (detects every single-bit error, but not two flips in one bit column)."""
    value = 0
    for byte in data:
        value ^= byte
    return value


class Checksum(Enum):
    """Frame checksum; ``value`` is (name, size in bytes)."""

    NONE = ("none", 0)
    XOR8 = ("xor8", 1)
    CRC8 = ("crc8-07", 1)
    CRC16 = ("crc16-xmodem", 2)

    @property
    def size(self) -> int:
        return self.value[1]

    def compute(self, data: bytes) -> bytes:
        """The checksum bytes for ``data`` (empty for NONE)."""
        if self is Checksum.XOR8:
            return bytes((xor8(data),))
        if self is Checksum.CRC8:
            return bytes((crc8_07(data),))
        if self is Checksum.CRC16:
            return crc16_xmodem(data).to_bytes(2, "big")
        return b""
