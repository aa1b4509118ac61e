"""Start-up time of the ``fes-station`` command line, beside ``python -c pass`` in the same run.

Prints the median wall time of a few runs of ``fes-station --help``, of every sub-command's
``--help``, and of ``fes-station serve`` (simulated devices, a temporary data directory, free
loopback ports) until ``GET /api/v1/health`` first answers (503 ``starting`` while the API and
then the devices start) and until it answers 200 (``ok``: the station is ready); each also as a
ratio to the median of ``python -c pass``. Goals (tests/budgets.py): every ``--help`` <= 0.3 s,
``serve`` answering <= 2 s.

    .venv/bin/python bench/cli_startup.py [--repeats 5] [--serve-repeats 3]
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Sequence
from pathlib import Path

from fes_station.cli import build_parser, command_paths

FES_STATION = Path(sys.executable).with_name("fes-station")
SERVE_DEADLINE_S = 60.0
STOP_DEADLINE_S = 15.0
POLL_INTERVAL_S = 0.01


def run_time_s(command: Sequence[str]) -> float:
    """Wall seconds of one run of ``command`` to its exit (output discarded)."""
    start = time.perf_counter()
    subprocess.run(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
    return time.perf_counter() - start


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _health_status(url: str) -> int | None:
    """The health check's HTTP status, None while nothing listens (or nothing answered within
    the timeout: on a loaded machine a start-up thread may hold the interpreter that long)."""
    try:
        with urllib.request.urlopen(url, timeout=1.0) as response:
            return response.status
    except urllib.error.HTTPError as error:
        return error.code
    except (urllib.error.URLError, ConnectionError, TimeoutError):
        return None


def serve_times_s() -> tuple[float, float]:
    """Wall seconds from starting ``fes-station serve`` until /health first answers, and until
    it answers 200."""
    api_port, ui_port = _free_port(), _free_port()
    health = f"http://127.0.0.1:{api_port}/api/v1/health"
    with tempfile.TemporaryDirectory() as data_dir:
        command = [
            str(FES_STATION), "serve", "--port", str(api_port), "--ui-port", str(ui_port),
            "--data-dir", data_dir,
        ]  # fmt: skip
        start = time.perf_counter()
        answered: float | None = None
        process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            while (status := _health_status(health)) != 200:
                if status is not None and answered is None:
                    answered = time.perf_counter() - start
                if process.poll() is not None:
                    raise RuntimeError(f"serve exited with status {process.returncode}")
                if time.perf_counter() - start > SERVE_DEADLINE_S:
                    raise RuntimeError(f"serve did not answer within {SERVE_DEADLINE_S} s")
                time.sleep(POLL_INTERVAL_S)
            ready = time.perf_counter() - start
            process.send_signal(signal.SIGTERM)
            process.wait(STOP_DEADLINE_S)
        finally:
            if process.poll() is None:
                process.kill()
                process.wait()
    return (ready if answered is None else answered), ready


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="runs per --help (default 5)")
    parser.add_argument("--serve-repeats", type=int, default=3, help="serve starts (default 3)")
    args = parser.parse_args()
    print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}; median of runs")
    baseline = statistics.median(
        run_time_s([sys.executable, "-c", "pass"]) for _ in range(args.repeats)
    )
    print(f"{'python -c pass':<44} {baseline:7.3f} s   1.0x")
    for path in command_paths(build_parser()):
        median = statistics.median(
            run_time_s([str(FES_STATION), *path, "--help"]) for _ in range(args.repeats)
        )
        label = " ".join(("fes-station", *path, "--help"))
        print(f"{label:<44} {median:7.3f} s {median / baseline:5.1f}x")
    answered, ready = zip(*(serve_times_s() for _ in range(args.serve_repeats)), strict=True)
    for label, times in (
        ("fes-station serve until /health answers", answered),
        ("fes-station serve until /health is ok", ready),
    ):
        median = statistics.median(times)
        print(f"{label:<44} {median:7.3f} s {median / baseline:5.1f}x")


if __name__ == "__main__":
    main()
