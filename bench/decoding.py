"""Throughput of the incremental decoders on garbage handed over in one call, before and after.

Each decoder gets one ``feed`` of ``--mb`` megabytes of the noise that makes it work hardest
(ScienceMode 2: random bytes, a start byte every 256 on average, and zeros, one run of garbage;
framed EMG: random bytes, zeros, and a false sync header every half frame, each one a candidate
frame that fails its CRC and an error record; Razor text: random bytes without a newline; Razor
binary: random bytes before any synch reply). The same measurement runs on the decoders of
``--baseline``, a git revision whose ``devices/`` package is extracted to a temporary folder
that a subprocess imports first. The table prints both in MB/s of this process's CPU time, the
best of three calls (other processes on a shared machine do not count, and a garbage
collection owed by earlier work is done first), their ratio, and each goal beside them: one
call decodes ScienceMode 2 and the framed sensors at ≥ 20 MB/s, Razor text at ≥ 10 MB/s.

    .venv/bin/python bench/decoding.py [--mb 4] [--baseline REV | --baseline none]

The default baseline is the revision before the decoders scanned by offset.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from devices.framed.codec import EMG_INT24_2CH_4KHZ, FrameDecoder
from devices.razor.codec import RazorOutput, RazorParser
from devices.rehastim2.codec import PacketDecoder

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BASELINE = "3db6eda"
MB = 1 << 20


def _noise(size: int, seed: int) -> bytes:
    return np.random.default_rng(seed).integers(0, 256, size, dtype=np.uint8).tobytes()


def _false_syncs(size: int) -> bytes:
    noise = bytearray(_noise(size, 2))
    for at in range(0, size - 1, EMG_INT24_2CH_4KHZ.frame_bytes // 2):
        noise[at : at + 2] = EMG_INT24_2CH_4KHZ.sync
    return bytes(noise)


def _emg() -> FrameDecoder:
    return FrameDecoder(EMG_INT24_2CH_4KHZ)


def _razor_binary() -> RazorParser:
    return RazorParser(RazorOutput.BINARY_SENSORS_CALIBRATED)


WORKLOADS: dict[str, tuple[Callable[[], Any], Callable[[int], bytes]]] = {
    "ScienceMode 2, noise": (PacketDecoder, lambda size: _noise(size, 1)),
    "ScienceMode 2, no start byte": (PacketDecoder, bytes),
    "framed EMG, noise": (_emg, lambda size: _noise(size, 2)),
    "framed EMG, no sync": (_emg, bytes),
    "framed EMG, false syncs": (_emg, _false_syncs),
    "Razor text, no newline": (RazorParser, lambda size: _noise(size, 3).replace(b"\n", b"x")),
    "Razor binary, before synch": (_razor_binary, lambda size: _noise(size, 4)),
}


GOALS_MB_S = {
    "ScienceMode 2, noise": 20.0,
    "ScienceMode 2, no start byte": 20.0,
    "framed EMG, noise": 20.0,
    "framed EMG, no sync": 20.0,
    "framed EMG, false syncs": 20.0,
    "Razor text, no newline": 10.0,
}
"""The throughput each workload should reach in one call (MB/s)."""


REPEATS = 3
"""Calls per workload, each on a new decoder; the fastest counts."""


def measure(size: int) -> dict[str, float]:
    """MB/s of one feed call of ``size`` bytes, per workload: this process's CPU time, the best
    of :data:`REPEATS` calls, so that other processes on a shared machine do not count."""
    rates = {}
    for name, (make, workload) in WORKLOADS.items():
        stream = workload(size)
        fastest = math.inf
        for _ in range(REPEATS):
            decoder = make()
            gc.collect()  # a collection the previous call left due is not this call's
            start = time.process_time()
            decoder.feed(stream)
            fastest = min(fastest, time.process_time() - start)
        rates[name] = size / MB / fastest
    return rates


def measure_revision(revision: str, size: int) -> dict[str, float]:
    """:func:`measure` on the ``devices`` package of a git revision, in a subprocess."""
    with tempfile.TemporaryDirectory() as folder:
        archive = subprocess.run(
            ["git", "-C", str(ROOT), "archive", revision, "devices"],
            check=True,
            capture_output=True,
        ).stdout
        subprocess.run(["tar", "-x", "-C", folder], input=archive, check=True)
        env = {**os.environ, "PYTHONPATH": os.pathsep.join((folder, str(ROOT)))}
        output = subprocess.run(
            [sys.executable, __file__, "--measure-only", "--mb", str(size / MB)],
            check=True,
            capture_output=True,
            text=True,
            env=env,
            cwd=folder,
        ).stdout
    return dict(json.loads(output))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mb", type=float, default=4.0, help="megabytes per feed call")
    parser.add_argument("--baseline", default=DEFAULT_BASELINE, help="git revision, or 'none'")
    parser.add_argument("--measure-only", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    size = int(args.mb * MB)
    if args.measure_only:
        print(json.dumps(measure(size)))
        return
    after = measure(size)
    before = None if args.baseline == "none" else measure_revision(args.baseline, size)
    print(f"one feed call of {args.mb:g} MB of garbage, MB/s of CPU time (best of {REPEATS})")
    header = f"{'decoder':<28} {'now':>9} {'goal':>11}"
    if before is not None:
        header += f" {args.baseline:>9} {'ratio':>7}"
    print(header)
    for name, rate in after.items():
        goal = GOALS_MB_S.get(name)
        verdict = "" if goal is None else f"≥ {goal:g} {'met' if rate >= goal else 'NOT'}"
        line = f"{name:<28} {rate:9.1f} {verdict:>11}"
        if before is not None:
            line += f" {before[name]:9.2f} {rate / before[name]:6.1f}×"
        print(line)


if __name__ == "__main__":
    main()
