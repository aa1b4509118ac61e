"""The RehaStim 2 emulator acknowledges the exact bytes a third-party client sends.

pyScienceMode 1.1.5 (``pysciencemode/utils.py``, ``packet_construction``) escapes 0x0A in the
data as ``81 5F`` besides the four special bytes; so a 10 mA current is ``81 5F`` on the wire.
The frames below are what it builds for InitChannelListMode (packet 1: channel 1, t2 code 1,
t1 code 70 = 36 ms), StartChannelListMode (packet 2: mode 0, 200 µs, 10 mA) and
StopChannelListMode (packet 3), written out byte by byte.
"""

from __future__ import annotations

import time

import serial

from control_core.signals import PulseCommand, PulseMode
from devices.rehastim2 import codec as sm2
from devices.rehastim2.emulator import RehaStim2Emulator

TIMEOUT_S = 2.0
PYSCIENCEMODE_INIT = bytes.fromhex("f0 81 f3 81 5c 01 1e 00 01 00 01 00 46 00 0f")
PYSCIENCEMODE_START_10_MA = bytes.fromhex("f0 81 32 81 52 02 20 00 00 c8 81 5f 0f")
PYSCIENCEMODE_STOP = bytes.fromhex("f0 81 84 81 57 03 22 0f")


def _next_packet(port: serial.SerialBase, decoder: sm2.PacketDecoder, command: int) -> sm2.Packet:
    """The next packet with ``command`` the emulator sends, within TIMEOUT_S."""
    deadline = time.monotonic() + TIMEOUT_S
    while time.monotonic() < deadline:
        for item in decoder.feed(port.read(64)):
            if isinstance(item, sm2.Packet) and item.command == command:
                return item
    raise AssertionError(f"no packet with command {command} within {TIMEOUT_S} s")


def test_pysciencemodes_escaped_10_ma_update_is_acknowledged_and_delivered() -> None:
    emu = RehaStim2Emulator(seed=1)
    port = serial.serial_for_url(emu.start(), timeout=0.05)
    decoder = sm2.PacketDecoder()
    try:
        init = _next_packet(port, decoder, sm2.Command.INIT)
        # Its InitAck (data [0]) has no byte to escape: the same bytes as ours.
        port.write(sm2.encode_init_ack(init.packet_number))
        results = []
        for frame, ack in (
            (PYSCIENCEMODE_INIT, sm2.Command.INIT_CHANNEL_LIST_MODE_ACK),
            (PYSCIENCEMODE_START_10_MA, sm2.Command.START_CHANNEL_LIST_MODE_ACK),
            (PYSCIENCEMODE_STOP, sm2.Command.STOP_CHANNEL_LIST_MODE_ACK),
        ):
            port.write(frame)
            packet = _next_packet(port, decoder, ack)
            results.append((packet.packet_number, sm2.parse_result(packet.data)))
    finally:
        port.close()
        emu.stop()
    assert results == [(1, sm2.Result.OK), (2, sm2.Result.OK), (3, sm2.Result.OK)]
    assert emu.decode_errors == 0
    updates = [c for c in emu.commands if c.name == "update" and c.accepted]
    ten_mA = PulseCommand(current_mA=10, pulse_width_us=200, mode=PulseMode.SINGLE)
    assert updates[0].detail == (ten_mA,)
