"""Frame → command latency of the real ``fes-station serve`` on an emulated station under load.

What a clinic does to the station, for ``--duration-s`` seconds of one session:

* the devices: by default ``fes-station devices emulate --all --subject nominal`` in a process of
  its own (every device a byte-level emulator on a pty, one virtual subject behind them) and a
  station file written from the ports it prints; or ``--station FILE`` (e.g.
  ``tests/data/stations/emulated_subject.toml``, whose emulators run inside ``serve``); or
  ``--station simulated``, serve's in-process simulated devices (no serial I/O: the server's
  own share of the latency);
* ``fes-station serve --devices`` that station, with its data (SQLite) in a temporary folder;
* a session over REST (subject, set-up and model of ``examples/scripted_session.py``, the
  model of ``examples/simulated-subject-model.json``): armed, started, angle control around
  0 rad with small steps, recorded; ``--rest-clients`` clients polling its live statistics,
  the session and the health check, and ``--live-clients`` clients on ``/api/v1/live``,
  all in this process, as browsers and dashboards would be, on 127.0.0.1;
* the first three quarters of the time stimulating (armed), the last quarter paused (a pause
  disarms): the ticks while stimulating are the frame-locked loop (a tick starts when the
  stimulus-locked eEMG frame arrives, where the runtime ticks on the stimulus clock), those
  while paused the timer-driven loop, both in the same run.

The figures come from the session's recording (its CSV export), one row per tick:

* **frame → command latency**: ``command_latency_s``, from the tick's start (its deadline on
  the timer; the frame's arrival when frame-locked) to the return of its stimulator update;
* **missed updates**: periods without a tick, from the gaps of the ticks' wake-up times
  (``wake_s``; a gap of n periods misses n − 1), beside the runtime's own overrun count;
* lateness (wake-up − deadline) and compute time, for reference, and what the latency's p99
  is limited by: waking late, or the tick's work up to the update's acknowledgement (its reads
  and the stimulator's round trip through the ptys);
* the host's share: meanwhile a probe process, a thread alone in its process waking every Ta
  as the control thread does (SCHED_FIFO where permitted), measures its own lateness: what the
  machine's scheduler costs without the server's other threads and their hold on Python's
  interpreter lock. Run with ``--rest-clients 0 --live-clients 0`` to see what the clients add.

Goals: latency p99 ≤ 2 ms, max ≤ 10 ms, no missed update; each printed beside its figure. An
arming the station refuses ends the bench with one line naming the refusal (exit status 1).

    .venv/bin/python bench/station_timing.py [--duration-s 60] [--station emulate|FILE]
        [--rest-clients 2] [--live-clients 3]
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import multiprocessing
import os
import secrets
import socket
import subprocess
import sys
import tempfile
import threading
import time
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from tqdm import tqdm
from websockets.sync.client import connect as ws_connect

from examples.scripted_session import Refused, Station, identification, setup, subject
from server.runtime.runtime import FIFO_PRIORITY
from server.safety.supervisor import FAULT_CODES

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "examples" / "simulated-subject-model.json"
FES_STATION = [
    sys.executable,
    "-c",
    "import sys; from fes_station.cli import main; sys.exit(main())",
]
"""The ``fes-station`` command, run by this interpreter."""
USERNAME = "bench-clinician"
SUBJECT = "BENCH-0001"
PERIOD_S = 0.036
LATENCY_P99_GOAL_S = 0.002
LATENCY_MAX_GOAL_S = 0.010
START_TIMEOUT_S = 90.0
"""Bound on the emulators printing their ports and on serve answering its health check."""
STIMULATING_SHARE = 0.75
"""Of the duration, the part spent stimulating; the rest is paused (timer-driven ticks)."""
REST_INTERVAL_S = 0.1
"""Pause between two requests of one REST client (10 requests a second each)."""
EMULATOR_ROLES = ("stimulator", "imu", "emg", "angle_encoder")
FRAME_COUNTS = ("frame_ticks", "missing_frames", "late_frames")
"""The tick clock's counts of stimulus-locked frames, printed where the timing statistics
have them: a missing frame's tick runs on the watchdog, without the frame."""


# -- the devices and the server -----------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def station_file(ports: dict[str, str]) -> str:
    """The station TOML of the emulators' printed ports (real drivers on their ptys)."""
    return (
        f'[stimulator]\ndriver = "sciencemode2"\nport = "{ports["stimulator"]}"\n\n'
        f'[emg]\ndriver = "framed-emg:generic-emg-int24-2ch-4k"\nport = "{ports["emg"]}"\n\n'
        f'[imu]\ndriver = "razor"\nport = "{ports["imu"]}"\n\n'
        "[angle_encoder]\n"
        f'driver = "framed-angle:generic-angle-encoder-int16-200hz"\n'
        f'port = "{ports["angle_encoder"]}"\n'
    )


@contextlib.contextmanager
def emulators(folder: Path) -> Iterator[Path]:
    """``devices emulate --all --subject nominal`` in its own process; yields the station file
    written from its ports."""
    command = [*FES_STATION, "devices", "emulate", "--all", "--subject", "nominal"]
    process = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
    )
    try:
        ports: dict[str, str] = {}
        deadline = time.monotonic() + START_TIMEOUT_S
        assert process.stdout is not None
        while set(ports) != set(EMULATOR_ROLES):
            line = process.stdout.readline()
            if not line or time.monotonic() > deadline:
                raise SystemExit(
                    f"the emulators printed {ports} and stopped (exit {process.poll()})"
                )
            role, _name, port = line.split()
            ports[role] = port
        path = folder / "emulated-station.toml"
        path.write_text(station_file(ports), encoding="utf-8")
        yield path
    finally:
        process.terminate()
        process.wait(10.0)


def create_user(data_dir: Path, password: str) -> None:
    subprocess.run(
        [*FES_STATION, "users", "create", "--username", USERNAME, "--role", "clinician",
         "--password-stdin", "--data-dir", str(data_dir)],
        input=password, text=True, check=True, stdout=subprocess.DEVNULL,
    )  # fmt: skip


@contextlib.contextmanager
def serving(station: Path | None, data_dir: Path, log: Path) -> Iterator[str]:
    """``fes-station serve --devices station`` (None: simulated devices) on free ports; yields
    its API's address."""
    api_port, ui_port = _free_port(), _free_port()
    command = [
        *FES_STATION, "serve", "--port", str(api_port), "--ui-port", str(ui_port),
        "--data-dir", str(data_dir),
    ]  # fmt: skip
    if station is not None:
        command += ["--devices", str(station)]
    with log.open("w") as output:
        process = subprocess.Popen(command, stdout=output, stderr=subprocess.STDOUT)
        url = f"http://127.0.0.1:{api_port}"
        try:
            deadline = time.monotonic() + START_TIMEOUT_S
            while not _healthy(url):
                if process.poll() is not None or time.monotonic() > deadline:
                    last = (log.read_text().strip().splitlines() or ["(nothing printed)"])[-1]
                    raise SystemExit(f"serve did not answer (exit {process.poll()}): {last}")
                time.sleep(0.2)
            yield url
        finally:
            process.terminate()
            try:
                process.wait(15.0)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def _healthy(url: str) -> bool:
    try:
        return httpx.get(f"{url}/api/v1/health", timeout=2.0).status_code == 200
    except httpx.TransportError:
        return False


# -- the load -----------------------------------------------------------------------------------


@dataclass
class Load:
    """The clients' threads and what they got."""

    stop: threading.Event = field(default_factory=threading.Event)
    requests: int = 0
    failed_requests: int = 0
    live_messages: int = 0
    threads: list[threading.Thread] = field(default_factory=list)

    def rest_client(self, url: str, token: str, session_id: int) -> None:
        paths = (f"/sessions/{session_id}/live-statistics", f"/sessions/{session_id}", "/health")
        headers = {"Authorization": f"Bearer {token}"}
        with httpx.Client(base_url=f"{url}/api/v1", headers=headers, timeout=10.0) as http:
            k = 0
            while not self.stop.wait(REST_INTERVAL_S):
                try:
                    ok = http.get(paths[k % len(paths)]).status_code == 200
                except httpx.TransportError:
                    ok = False
                self.requests += 1
                self.failed_requests += not ok
                k += 1

    def live_client(self, url: str, token: str) -> None:
        address = "ws" + url.removeprefix("http") + "/api/v1/live"
        headers = {"Authorization": f"Bearer {token}"}
        with ws_connect(address, additional_headers=headers) as live:
            while not self.stop.is_set():
                with contextlib.suppress(TimeoutError):
                    live.recv(timeout=0.5)
                    self.live_messages += 1

    def start(self, args: argparse.Namespace, url: str, token: str, session_id: int) -> None:
        threads = [
            threading.Thread(target=self.rest_client, args=(url, token, session_id), daemon=True)
            for _ in range(args.rest_clients)
        ] + [
            threading.Thread(target=self.live_client, args=(url, token), daemon=True)
            for _ in range(args.live_clients)
        ]
        for thread in threads:
            thread.start()
        self.threads += threads

    def end(self) -> None:
        self.stop.set()
        for thread in self.threads:
            thread.join(5.0)


# -- the host's share ---------------------------------------------------------------------------


def probe(duration_s: float, results: Any) -> None:
    """A thread alone in its process waking at absolute deadlines every Ta, SCHED_FIFO where
    permitted, as the control thread does: its lateness is what the host's scheduler costs,
    without the server's other threads (and their hold on the interpreter lock)."""
    fifo = True
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))
    except OSError:
        fifo = False
    period_ns = round(PERIOD_S * 1e9)
    deadline = time.monotonic_ns() + period_ns
    lateness = []
    for _ in range(round(duration_s / PERIOD_S)):
        time.sleep(max(deadline - time.monotonic_ns(), 0) / 1e9)
        lateness.append((time.monotonic_ns() - deadline) / 1e9)
        deadline += period_ns
    results.put((fifo, lateness))


@contextlib.contextmanager
def host_probe(duration_s: float) -> Iterator[list[Any]]:
    """:func:`probe` in a process of its own for the block; yields a list that then holds
    (SCHED_FIFO granted, lateness per wake-up)."""
    context = multiprocessing.get_context("spawn")
    results = context.Queue()
    process = context.Process(target=probe, args=(duration_s, results), daemon=True)
    process.start()
    outcome: list[Any] = []
    try:
        yield outcome
    finally:
        outcome.extend(results.get(timeout=duration_s + 30.0))
        process.join(5.0)


# -- the session --------------------------------------------------------------------------------


def protocol(duration_s: float) -> dict[str, Any]:
    """Angle control around 0 rad in small steps, outlasting the measurement."""
    reference = {"shape": "steps", "levels_rad": [0.0, 0.05, 0.0, -0.05], "step_duration_s": 3.0}
    return {"phases": [{"kind": "angle_control", "duration_s": duration_s + 30.0,
                        "Tcc_d": 0.05, "reference": reference}]}  # fmt: skip


def wait(seconds: float, label: str, station: Station, session_id: int) -> bool:
    """``seconds`` with a progress bar; False (at once) if the session ended."""
    for _ in tqdm(range(round(seconds)), desc=label, unit="s", leave=False):
        time.sleep(1.0)
        if station.call("GET", f"/sessions/{session_id}")["ended_at"] is not None:
            return False
    return True


def run_session(
    args: argparse.Namespace, url: str, password: str
) -> tuple[dict[str, np.ndarray], dict[str, Any], Load]:
    """The measured session: its recorded columns, its last live statistics and the load."""
    station = Station(url, USERNAME, password)
    load = Load()
    try:
        subject(station, SUBJECT)
        setup(station, SUBJECT)
        identification(station, SUBJECT, MODEL)
        body = {"subject_code": SUBJECT, "protocol": protocol(args.duration_s)}
        session_id = station.call("POST", "/sessions", json=body)["id"]
        try:
            station.call("POST", f"/sessions/{session_id}/arm")
        except Refused as refusal:
            raise SystemExit(f"arming refused: {refusal}") from None
        try:
            station.call("POST", f"/sessions/{session_id}/start")
        except Refused as refusal:  # e.g. a fault ended it between the arming and the start
            session = station.call("GET", f"/sessions/{session_id}")
            raise SystemExit(
                f"start refused: {refusal} (the session ended {session['state']}: "
                f"{session['end_reason']})"
            ) from None
        load.start(args, url, station.token, session_id)
        stimulating_s = args.duration_s * STIMULATING_SHARE
        with host_probe(args.duration_s) as host:
            if wait(stimulating_s, "stimulating", station, session_id):
                station.call("POST", f"/sessions/{session_id}/pause")
                wait(args.duration_s - stimulating_s, "paused (timer)", station, session_id)
        statistics = station.call("GET", f"/sessions/{session_id}/live-statistics")
        statistics["host_probe"] = host
        with contextlib.suppress(Refused):  # it may have ended on its own
            station.call("POST", f"/sessions/{session_id}/stop")
        load.end()
        columns = recorded_columns(station, session_id)
        ended = station.call("GET", f"/sessions/{session_id}")
        statistics["ended"] = f"{ended['state']} ({ended['end_reason']})"
        return columns, statistics, load
    finally:
        load.end()
        station.close()


def recorded_columns(station: Station, session_id: int) -> dict[str, np.ndarray]:
    """The session's ticks from its CSV export, once its end is stored."""
    deadline = time.monotonic() + 30.0
    while station.call("GET", f"/sessions/{session_id}")["ended_at"] is None:
        if time.monotonic() > deadline:
            raise SystemExit(f"session {session_id} did not end within 30 s of its stop")
        time.sleep(0.2)
    archive = station.send("GET", f"/sessions/{session_id}/export", params={"format": "csv"})
    with zipfile.ZipFile(io.BytesIO(archive.content)) as bundle:
        name = next(n for n in bundle.namelist() if n.endswith(".csv"))
        rows = list(csv.reader(io.TextIOWrapper(bundle.open(name), encoding="utf-8")))
    table = np.array(rows[1:], dtype=float).reshape(-1, len(rows[0]))
    return {column: table[:, i] for i, column in enumerate(rows[0])}


# -- the figures --------------------------------------------------------------------------------


def missed_updates(wake_s: np.ndarray) -> np.ndarray:
    """Per tick, the periods without a tick just before it: a gap of n periods between two
    wake-ups misses n − 1 (0 for the first tick)."""
    periods = np.rint(np.diff(wake_s) / PERIOD_S)
    return np.concatenate(([0], np.maximum(periods - 1, 0))).astype(int)


def _ms(values: np.ndarray, q: float | None) -> float:
    if not len(values):
        return float("nan")
    return 1e3 * float(np.max(values) if q is None else np.percentile(values, q))


def _goal(value: float, goal: float) -> str:
    return f"(goal ≤ {goal:g}: {'met' if value <= goal else 'NOT met'})"


def limit(latency_p99_s: float, lateness_p99_s: float) -> str:
    """What the latency's p99 is made of: waking late (the host's scheduler and the interpreter
    lock), or the tick's own work up to the update's return (the measurement, the pipeline and
    the devices' round trips)."""
    woken = lateness_p99_s >= latency_p99_s / 2
    cause = (
        "waking late (the host's scheduler, the interpreter lock)"
        if woken
        else "the tick's work up to the update's acknowledgement (its reads and the "
        "stimulator's round trip: serial bytes through the kernel and the device)"
    )
    share = f"lateness p99 {1e3 * lateness_p99_s:.3f} ms of {1e3 * latency_p99_s:.3f} ms"
    return f"limited by {cause}: {share}"


def report(columns: dict[str, np.ndarray], statistics: dict[str, Any], load: Load) -> None:
    armed = columns["armed"] == 1.0
    missed_before = missed_updates(columns["wake_s"])
    print(f"{'loop':28} {'ticks':>6} {'latency p50':>11} {'p99':>7} {'max':>7} "
          f"{'missed':>6} {'late p99':>8} {'comp p99':>8}  (ms)")  # fmt: skip
    for label, chosen in (("stimulating (frame-locked)", armed), ("paused (timer)", ~armed)):
        latency = columns["command_latency_s"][chosen]
        latency = latency[np.isfinite(latency)]
        missed = int(missed_before[chosen].sum())
        print(
            f"{label:28} {int(chosen.sum()):6d} {_ms(latency, 50):11.3f} {_ms(latency, 99):7.3f} "
            f"{_ms(latency, None):7.3f} {missed:6d} {_ms(columns['lateness_s'][chosen], 99):8.3f} "
            f"{_ms(columns['compute_s'][chosen], 99):8.3f}"
        )
        if len(latency):
            p99, top = np.percentile(latency, 99), np.max(latency)
            print(
                f"{'':28} p99 {_goal(1e3 * p99, 1e3 * LATENCY_P99_GOAL_S)}, "
                f"max {_goal(1e3 * top, 1e3 * LATENCY_MAX_GOAL_S)}, "
                f"missed {'(goal 0: met)' if missed == 0 else '(goal 0: NOT met)'}"
            )
            lateness = columns["lateness_s"][chosen]
            print(f"{'':28} {limit(p99, float(np.percentile(lateness, 99)))}")
    fifo, lateness = statistics["host_probe"]
    lateness = np.asarray(lateness)
    print(
        f"{'host alone (probe process)':28} {len(lateness):6d} lateness p50 "
        f"{_ms(lateness, 50):.3f} p99 {_ms(lateness, 99):.3f} max {_ms(lateness, None):.3f} ms, "
        f"SCHED_FIFO {'granted' if fifo else 'not granted'}"
    )
    print(f"session: {statistics['ended']}")
    timing = statistics["timing"]
    names = {code: kind.value for kind, code in FAULT_CODES.items()}
    codes = np.unique(columns["fault"][np.isfinite(columns["fault"])])
    faults = ", ".join(names.get(int(code), str(code)) for code in codes if code) or "none"
    frame_counts = [f"{key} {int(timing[key])}" for key in FRAME_COUNTS if key in timing]
    if frame_counts:
        print("stimulus-locked frames: " + ", ".join(frame_counts))
    print(
        f"runtime: {int(timing['overruns'])} overruns ({int(timing['missed_slots'])} slots "
        f"skipped), SCHED_FIFO {'granted' if timing['sched_fifo'] else 'not granted'}, "
        f"switch interval {timing['switch_interval_s'] * 1e3:g} ms; fault codes recorded: "
        f"{faults}; load: {load.requests} REST requests ({load.failed_requests} failed), "
        f"{load.live_messages} live messages; {os.cpu_count()} CPUs, load average "
        f"{os.getloadavg()[0]:.1f}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration-s", type=float, default=60.0, help="seconds measured (60)")
    parser.add_argument(
        "--station",
        default="emulate",
        help="'emulate' (emulators in their own process, the default), 'simulated' (serve's "
        "in-process simulated devices: no serial I/O) or a station TOML file",
    )
    parser.add_argument("--rest-clients", type=int, default=2, help="polling REST clients (2)")
    parser.add_argument("--live-clients", type=int, default=3, help="/api/v1/live clients (3)")
    args = parser.parse_args()
    if not args.duration_s >= 4:
        parser.error("--duration-s must be ≥ 4 s")
    password = secrets.token_urlsafe(16)
    with tempfile.TemporaryDirectory(prefix="fes-station-timing-") as directory:
        folder = Path(directory)
        data_dir = folder / "var"
        create_user(data_dir, password)
        with contextlib.ExitStack() as stack:
            station: Path | None = None
            if args.station == "emulate":
                station = stack.enter_context(emulators(folder))
            elif args.station != "simulated":
                station = Path(args.station).resolve()
            url = stack.enter_context(serving(station, data_dir, folder / "serve.log"))
            try:
                columns, statistics, load = run_session(args, url, password)
            except Refused as refusal:  # any other request the station refused: its one line
                raise SystemExit(str(refusal)) from None
    report(columns, statistics, load)


if __name__ == "__main__":
    main()
