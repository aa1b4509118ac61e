"""Gaps in the emulated sensor streams, where the emulator sends them and where a reader gets them.

``fes-station devices emulate razor angle --subject nominal`` runs in a process of its own, with
the time of every message it sends recorded (the emulators' ``send``). This process reads the
Razor's and the angle encoder's ports on two threads under SCHED_FIFO, as the station's serial
readers do (``devices.realtime.DEVICE_IO_FIFO_PRIORITY``), and timestamps every read; beside them
``--busy-threads`` threads of this process do what a web server's threads do between the ticks
(2 ms of Python, then 3 ms asleep). ``--background realtime`` puts those threads under the
station's background priority (``devices.realtime.BACKGROUND_RR_PRIORITY``, as ``fes-station
serve`` does), ``default`` leaves them under the host's default policy. ``--load N`` runs N busy
processes (nice 0) meanwhile, the other work of a loaded host.

For each stream it prints the gaps between consecutive messages, sent and read: p50, p99, max
and how many exceed 25, 40 and 60 ms (the station's angle staleness limit), with the host's
load average. A gap that the reads show and the sends do not is the reader's process.

    .venv/bin/python bench/sensor_gaps.py [--duration-s 20] [--busy-threads 2]
        [--background default|realtime] [--load 4] [--stimulate]
"""

from __future__ import annotations

import argparse
import json
import os
import select
import subprocess
import sys
import tempfile
import threading
import time
import tty
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from control_core.signals import SAMPLE_PERIOD_S, PulseCommand
from devices.pty_emulator import PtyEmulator
from devices.realtime import DEVICE_IO_FIFO_PRIORITY, request_background_realtime, request_fifo
from devices.rehastim2.session import RehaStim2Session
from fes_station.cli import main as fes_station

#: Emulator class → its name for ``devices emulate``: the streams measured.
STREAMS = {"RazorEmulator": "razor", "AngleEncoderEmulator": "angle"}
#: With ``--stimulate``: the stimulator (driven as the station drives it) and the EMG (drained).
STIMULATING = ("rehastim2", "emg")
CHANNELS = (1, 2)
DEVICE_TIMEOUT_S = 2.0
ZERO = PulseCommand(current_mA=0.0, pulse_width_us=0.0)
#: Gap thresholds counted, ms; the last is the station's angle staleness limit.
THRESHOLDS_MS = (25.0, 40.0, 60.0)
SETTLE_S = 1.0
"""Reading starts before the measured window: the emulators' and the readers' start-up."""
BUSY_S = 0.002
IDLE_S = 0.003
_SELECT_S = 0.05


def emulate(out: Path, names: list[str]) -> int:
    """The emulator process: ``devices emulate names`` with each message's send time kept for
    ``out``."""
    sent: dict[str, list[float]] = {}
    send = PtyEmulator.send

    def timed_send(emulator: PtyEmulator, data: bytes) -> None:
        sent.setdefault(type(emulator).__name__, []).append(time.monotonic())
        send(emulator, data)

    PtyEmulator.send = timed_send  # type: ignore[method-assign,assignment]
    argv = ["devices", "emulate", *names, "--subject", "nominal", "--seed", "3"]
    try:
        return fes_station(argv)
    finally:
        out.write_text(json.dumps(sent))


def read_port(port: str, arrivals: list[float], stop: threading.Event) -> None:
    """A serial reader's loop: wait for bytes, read them, note the time."""
    request_fifo(DEVICE_IO_FIFO_PRIORITY)
    fd = os.open(port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        tty.setraw(fd)
        while not stop.is_set():
            if select.select([fd], [], [], _SELECT_S)[0] and os.read(fd, 4096):
                arrivals.append(time.monotonic())
    finally:
        os.close(fd)


def stimulate(port: str, stop: threading.Event) -> None:
    """The station's stimulator traffic: a channel list at zero current, updated every period
    (the emulated stimulus steps the subject and triggers the EMG, as in a session)."""
    session = RehaStim2Session(port)
    session.connect(DEVICE_TIMEOUT_S)
    try:
        session.init(list(CHANNELS), SAMPLE_PERIOD_S, DEVICE_TIMEOUT_S)
        next_update = time.monotonic()
        while not stop.is_set():
            session.update(dict.fromkeys(CHANNELS, ZERO), DEVICE_TIMEOUT_S)
            next_update += SAMPLE_PERIOD_S
            stop.wait(max(0.0, next_update - time.monotonic()))
        session.stop(DEVICE_TIMEOUT_S)
    finally:
        session.close()


def keep_busy(stop: threading.Event) -> None:
    """Python work between sleeps, as a request handler's or a publisher's."""
    while not stop.is_set():
        end = time.monotonic() + BUSY_S
        while time.monotonic() < end:
            sum(range(100))
        time.sleep(IDLE_S)


@contextmanager
def busy_processes(count: int) -> Iterator[None]:
    """``count`` processes spinning at nice 0 until the block ends."""
    spin = [sys.executable, "-c", "while True: pass"]
    processes = [subprocess.Popen(spin) for _ in range(count)]
    try:
        yield
    finally:
        for process in processes:
            process.kill()
            process.wait()


def gaps_line(label: str, times: list[float], since: float) -> str:
    gaps = np.diff([t for t in times if t >= since]) * 1e3
    if gaps.size == 0:
        return f"{label:>20}: no messages"
    over = ", ".join(f">{limit:.0f} ms {int((gaps > limit).sum())}" for limit in THRESHOLDS_MS)
    return (
        f"{label:>20}: {gaps.size + 1} messages, gap p50 {np.percentile(gaps, 50):.1f} ms, "
        f"p99 {np.percentile(gaps, 99):.1f} ms, max {gaps.max():.1f} ms; {over}"
    )


def measure(args: argparse.Namespace) -> None:
    names = [*STREAMS.values(), *(STIMULATING if args.stimulate else ())]
    with tempfile.TemporaryDirectory() as folder:
        sends_file = Path(folder) / "sent.json"
        command = [sys.executable, __file__, "--emulator-out", str(sends_file), *names]
        emulator = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
        try:
            assert emulator.stdout is not None
            ports = dict(emulator.stdout.readline().split()[1:] for _ in names)
            arrivals, since, load = read_streams(args, ports)
        finally:
            emulator.terminate()
            emulator.wait()
        sent: dict[str, list[float]] = json.loads(sends_file.read_text())
    print(
        f"{args.duration_s:g} s, {args.busy} busy threads ({args.background} policy), "
        f"{args.load} busy processes, {'stimulating' if args.stimulate else 'not stimulating'}; "
        f"load average {load[0]:.1f} (1 min), {load[1]:.1f} (5 min)"
    )
    for name in STREAMS:
        print(gaps_line(f"{name} sent", sent.get(name, []), since))
        print(gaps_line(f"{name} read", arrivals[name], since))


def read_streams(
    args: argparse.Namespace, ports: dict[str, str]
) -> tuple[dict[str, list[float]], float, tuple[float, float, float]]:
    """The streams' read times, the start of the measured window and the load average."""
    arrivals: dict[str, list[float]] = {name: [] for name in STREAMS}
    stop = threading.Event()
    if args.background == "realtime" and not request_background_realtime():
        print("note: the background priority was refused (needs CAP_SYS_NICE)")
    threads = [
        threading.Thread(target=read_port, args=(ports[cli], arrivals[name], stop))
        for name, cli in STREAMS.items()
    ]
    threads += [threading.Thread(target=keep_busy, args=(stop,)) for _ in range(args.busy)]
    if args.stimulate:
        threads += [
            threading.Thread(target=stimulate, args=(ports["rehastim2"], stop), daemon=True),
            threading.Thread(target=read_port, args=(ports["emg"], [], stop)),
        ]
    with busy_processes(args.load):
        for thread in threads:
            thread.start()
        time.sleep(SETTLE_S)
        since = time.monotonic()
        time.sleep(args.duration_s)
        load = os.getloadavg()
        stop.set()
        for thread in threads:
            thread.join()
    return arrivals, since, load


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration-s", type=float, default=20.0, help="seconds measured (20)")
    parser.add_argument(
        "--busy-threads", dest="busy", type=int, default=2, help="busy threads beside the readers"
    )
    parser.add_argument(
        "--background",
        choices=("default", "realtime"),
        default="realtime",
        help="policy of this process's other threads: the host's default, or the station's "
        "background priority as fes-station serve runs them (default)",
    )
    parser.add_argument("--load", type=int, default=0, help="busy processes meanwhile (0)")
    parser.add_argument(
        "--stimulate",
        action="store_true",
        help="also the RehaStim 2 running its channel list (zero current) and the EMG",
    )
    parser.add_argument("--emulator-out", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("emulators", nargs="*", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.emulator_out is not None:
        sys.exit(emulate(args.emulator_out, args.emulators))
    measure(args)


if __name__ == "__main__":
    main()
