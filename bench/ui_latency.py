"""The clinician UI's live feed under tabs: update rate and delay of ``θ (rad)``, loop lateness.

In this process: the real app (lifespan, SQLite in a temporary directory) with a simulated station
on the wall clock, the live publisher, and the clinician UI on a free loopback port; a subject
with the simulated subject's model and limits, and one session of angle control following a
sine, armed and started over REST (and stopped at the end). The control loop is measured for
``--duration`` seconds with the UI up and no tab connected (the baseline), then ``--tabs`` tabs
connect and log in as a clinician through the login form, and it is measured again for
``--duration`` seconds.

This process is scheduled as ``fes-station serve`` is: its threads under SCHED_RR at the lowest
real-time priority (the device and control threads above it), where the host permits. The tabs
run in a process of their own under the default policy, as browsers would:

* by default, websocket clients that speak viser's protocol (bench/viser_tab_client.py): each
  records when an update of its ``θ (rad)`` number arrives; cheap, so the figures are the
  server's alone;
* with ``--browser``, pages of Debian's chromium (bench/browser_tabs.py, software WebGL): each
  records, at every frame it draws, when the value shown in its ``θ (rad)`` input changed. Three
  pages drawing viser's 3D view in software cost far more CPU than the server does; on a small
  machine they compete with it for the cores.

Times are on this host's monotonic clock, as the ring's wake-ups are. A value shown (three
decimals) is matched to the latest tick at or before it whose θ rounds to it, and the delay is
shown − that tick's wake-up (while θ holds still to three decimals this is a lower bound; the
sine keeps it moving). The rate is a tab's changes of the shown value per second of the window.
Lateness (wake-up − deadline) p50/p99/max comes from the ring's rows of each window. Also
printed: the CPU used by the server's threads per group in each window, and the garbage
collector's pauses (every thread waits for one), to show what the tabs cost and where.

    .venv/bin/python bench/ui_latency.py [--duration 20] [--tabs 3] [--browser]

Goals: ≥ 10 Hz per tab, delay p95 ≤ 150 ms, lateness p99 with tabs − baseline ≤ 0.2 ms. Loop
lateness is a property of the whole machine: measure on an idle one (``uptime`` is printed).
"""

from __future__ import annotations

import argparse
import gc
import multiprocessing
import os
import secrets
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from fastapi.testclient import TestClient
from playwright.sync_api import sync_playwright
from pydantic import SecretStr
from tqdm import tqdm

from bench.browser_tabs import (
    CHROMIUM,
    CHROMIUM_FLAGS,
    MAIN_THREAD_METRICS,
    frames_3d,
    logged_in_page,
    main_thread_metrics,
    main_thread_seconds,
    record_changes,
    shown_values,
)
from bench.thread_load import (
    GcPauses,
    cpu_share,
    process_cpu_share,
    process_tree_cpu_s,
    thread_cpu_s,
    thread_preemptions,
)
from bench.viser_tab_client import TabClient
from control_core.parameters import parameter_set_to_mapping
from control_core.pipeline import PHASE_CODES, PipelinePhase
from control_core.signals import SAMPLE_PERIOD_S
from devices.realtime import request_background_realtime
from devices.simulated import load_subject_config
from server.api import create_app
from server.runtime.ring_buffer import RingBuffer
from server.security import Role
from server.services import users as user_service
from server.services.live import DECIMATION, POLL_INTERVAL_S, POLL_TICKS
from server.settings import Settings
from server.simulation import true_parameters
from server.station_service import Station
from web.clinician_ui import ClinicianUi
from web.panel_context import UiServices
from web.panels.session_control import THETA_LABEL

USERNAME = "bench-clinician"
PASSWORD = secrets.token_urlsafe(16)
RATE_GOAL_HZ = 10.0
DELAY_P95_GOAL_S = 0.150
LATENESS_P99_CHANGE_GOAL_S = 0.0002
SETTLE_S = 2.0
"""After the session starts, and after the tabs connect, before measuring."""
CONNECT_TIMEOUT_S = 180.0
"""Default bound on the tabs' start and login (chromium's pages take a while on a busy
machine)."""
ANGLE_CONTROL_S = 600.0
"""The session's angle control: longer than any run (the bench stops it when done)."""
CALIBRATION_TIMEOUT_S = 60.0
"""Bound on each of the session's λ-range calibration and λ-gain tuning (wall clock)."""
SINE = {"shape": "sine", "amplitude_rad": 0.12, "frequency_hz": 0.25, "offset_rad": 0.08}
"""θ_ref of the session, within what the simulated arm reaches at the bench's limits (about
−0.08 to 0.23 rad; a wider sine makes θ rest at the upper end): θ moves by about 0.01 rad per
poll, so the shown value changes at every poll but near the sine's turning points."""
SLOW_WAKE_S = 0.0005
"""A wake-up this late waited for more than the kernel's wake-up: for the GIL (its switch
interval is 0.5 ms) or for a core. The share of such ticks moves less than a p99 does."""
MIN_TICKS_SHARE = 0.9
"""A window in which the loop ran fewer ticks than this share of its span is not measured."""


def _limits(channel: int, muscle: str) -> dict[str, Any]:
    return {
        "channel": channel,
        "muscle": muscle,
        "max_current_mA": 25.0,
        "max_pulse_width_us": 500.0,
        "max_charge_nC": 10000.0,
        "max_current_slew_mA_per_pulse": 5.0,
        "max_pulse_width_slew_us_per_pulse": 50.0,
    }


def ordinary_process(nice: int) -> None:
    """This process (a tab's, as a browser's would be) under the default policy at niceness
    ``nice``: it was started from the bench's real-time main thread, whose policy it inherits."""
    if hasattr(os, "sched_setscheduler"):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    os.nice(nice)


def socket_tabs_process(
    port: int, tabs: int, password: str, connected: Any, stop: Any, results: Any, nice: int
) -> None:
    """``tabs`` protocol clients until ``stop`` (manager proxies), at niceness ``nice``; puts
    each one's arrivals (the series ``arrived``)."""
    ordinary_process(nice)
    clients = [
        TabClient(
            f"ws://127.0.0.1:{port}", f"http://127.0.0.1:{port}", USERNAME, password, THETA_LABEL
        )
        for _ in range(tabs)
    ]
    for client in clients:
        client.start()
    deadline = time.monotonic() + CONNECT_TIMEOUT_S
    while not all(THETA_LABEL in client.uuids for client in clients):  # all logged in
        if time.monotonic() > deadline:
            return
        time.sleep(0.1)
    connected.set()
    stop.wait()
    for client in clients:
        client.stop()
        results.put({"shown": {"arrived": client.arrivals}, "frames_3d": [], "main_thread": {}})


def browser_tabs_process(
    port: int, tabs: int, password: str, connected: Any, stop: Any, results: Any, nice: int
) -> None:
    """``tabs`` chromium pages until ``stop``, chromium's processes at niceness ``nice``; puts
    each one's changes of the shown θ (the series ``painted`` and ``in the page``:
    bench/browser_tabs.py)."""
    ordinary_process(nice)  # chromium's processes inherit it
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS)
        try:
            pages = [logged_in_page(browser, port, USERNAME, password) for _ in range(tabs)]
            for page in pages:
                record_changes(page, THETA_LABEL)
            sessions = [main_thread_metrics(page) for page in pages]
            before = [main_thread_seconds(session) for session in sessions]
            connected.set()
            stop.wait()
            for page, session, start in zip(pages, sessions, before, strict=True):
                end = main_thread_seconds(session)
                span = end["Timestamp"] - start["Timestamp"]
                results.put(
                    {
                        "shown": shown_values(page),
                        "frames_3d": frames_3d(page),
                        "main_thread": {
                            name: (end[name] - start[name]) / span for name in MAIN_THREAD_METRICS
                        },
                    }
                )
        finally:
            browser.close()


@dataclass(frozen=True, slots=True)
class Window:
    """One measured window: its span (monotonic s), its ticks, its threads' CPU and gc, and the
    CPU of the tabs' processes per kind (share of one core)."""

    label: str
    span: tuple[float, float]
    ticks: np.ndarray
    cpu: dict[str, float]
    gc_pauses: list[tuple[float, int, float]]
    tab_processes: dict[str, float]
    preempted: dict[str, float]
    """Per thread group, involuntary context switches per second."""

    @property
    def seconds(self) -> float:
        return self.span[1] - self.span[0]


class Bench:
    """The app, its station and UI, and what the bench measured."""

    def __init__(self, client: TestClient, station: Station, ui: ClinicianUi) -> None:
        self.client = client
        self.station = station
        self.ui = ui
        response = client.post(
            "/api/v1/auth/token", data={"username": USERNAME, "password": PASSWORD}
        )
        response.raise_for_status()
        self.headers = {"Authorization": f"Bearer {response.json()['access_token']}"}
        self.gc = GcPauses()
        viser_thread = ui.server._websock_server._server_thread
        self.thread_names: dict[int, str] = {}
        if viser_thread is not None and viser_thread.native_id is not None:
            self.thread_names[viser_thread.native_id] = "viser event loop"

    def post(self, path: str, body: Any = None) -> Any:
        response = self.client.post(f"/api/v1{path}", headers=self.headers, json=body)
        if response.status_code not in (200, 201):
            raise SystemExit(f"POST {path}: {response.status_code} {response.text}")
        return response.json()

    def start_session(self) -> int:
        code = f"BENCH-{secrets.token_hex(4)}"
        self.post("/subjects", {"code": code})
        model = true_parameters(load_subject_config("nominal"))
        identification = {
            "parameters": parameter_set_to_mapping(model),
            "provenance": {"method": "simulation"},
        }
        self.post(f"/subjects/{code}/identifications", identification)
        limits = [_limits(1, "anterior_deltoid"), _limits(2, "posterior_deltoid")]
        self.post(f"/subjects/{code}/setups", {"channel_limits": limits})
        phases = [
            {"kind": "lambda_range_calibration", "timeout_s": CALIBRATION_TIMEOUT_S},
            {"kind": "lambda_gain_tuning", "timeout_s": CALIBRATION_TIMEOUT_S},
            {"kind": "angle_control", "duration_s": ANGLE_CONTROL_S, "reference": SINE},
        ]
        session = self.post("/sessions", {"subject_code": code, "protocol": {"phases": phases}})
        self.post(f"/sessions/{session['id']}/arm")
        self.post(f"/sessions/{session['id']}/start")
        return int(session["id"])

    @property
    def ring(self) -> RingBuffer:
        view = self.station.view
        if view is None:
            raise SystemExit("the session's runtime did not start")
        return view.ring

    def wait_for_angle_control(self) -> None:
        """Until the session's calibration and tuning are done (θ moves only then)."""
        angle_control = PHASE_CODES[PipelinePhase.ANGLE_CONTROL]
        deadline = time.monotonic() + 2 * CALIBRATION_TIMEOUT_S
        with tqdm(desc="calibrating and tuning", unit="s", leave=False) as progress:
            while (latest := self.ring.latest()) is None or latest["phase"] != angle_control:
                if time.monotonic() > deadline:
                    raise SystemExit("the session did not reach angle control")
                time.sleep(1.0)
                progress.update()

    def measure(self, label: str, seconds: float, tabs_pid: int | None = None) -> Window:
        """``seconds`` of the running session, with a progress bar; with ``tabs_pid``, also the
        CPU of that process and its descendants (the tabs)."""
        before = thread_cpu_s(self.thread_names)
        preempted_before = thread_preemptions(self.thread_names)
        tabs_before = {} if tabs_pid is None else process_tree_cpu_s(tabs_pid)
        span = _wait(seconds, label)
        share = cpu_share(before, thread_cpu_s(self.thread_names), span[1] - span[0])
        preempted = cpu_share(
            preempted_before, thread_preemptions(self.thread_names), span[1] - span[0]
        )
        tabs_after = {} if tabs_pid is None else process_tree_cpu_s(tabs_pid)
        tab_processes = process_cpu_share(tabs_before, tabs_after, span[1] - span[0])
        ring = self.ring
        rows = ring.read(max(ring.written - ring.capacity, 0)).rows
        wake = rows[:, ring.column("wake_s")]
        ticks = rows[(wake >= span[0]) & (wake < span[1])]
        if len(ticks) < MIN_TICKS_SHARE * (span[1] - span[0]) / SAMPLE_PERIOD_S:
            raise SystemExit(f"{label}: the loop ran only {len(ticks)} ticks; did it stop?")
        return Window(label, span, ticks, share, self.gc.within(span), tab_processes, preempted)


def _wait(seconds: float, label: str) -> tuple[float, float]:
    """Sleep ``seconds`` with a progress bar; the window on the monotonic clock."""
    start = time.monotonic()
    for _ in tqdm(range(round(seconds)), desc=label, unit="s", leave=False):
        time.sleep(1.0)
    return start, time.monotonic()


def delays(
    wake_s: np.ndarray, theta: np.ndarray, arrivals: list[tuple[float, float]]
) -> list[float]:
    """Per arrival (time, value shown), arrival − the wake-up of the latest tick at or before it
    whose θ rounds to the value (three decimals); arrivals no tick explains are left out."""
    shown = np.round(theta, 3)
    found = []
    for arrived, value in arrivals:
        candidates = np.nonzero((wake_s <= arrived) & (shown == round(value, 3)))[0]
        if len(candidates):
            found.append(arrived - float(wake_s[candidates[-1]]))
    return found


def _ms(values: np.ndarray | list[float], q: float) -> float:
    return float(np.percentile(values, q)) * 1e3 if len(values) else float("nan")


def _load() -> str:
    return "/".join(f"{load:.2f}" for load in os.getloadavg())


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="Goals: >= 10 Hz per tab, delay p95 <= 150 ms, lateness p99 change <= 0.2 ms.",
    )
    parser.add_argument("--duration", type=float, default=20.0, help="seconds per window")
    parser.add_argument("--tabs", type=int, default=3, help="UI tabs connected")
    parser.add_argument(
        "--browser", action="store_true", help="chromium pages instead of protocol clients"
    )
    parser.add_argument(
        "--polls-out-of-step",
        action="store_true",
        help="the live publisher's polls not in step with the ticks (to compare the lateness)",
    )
    parser.add_argument(
        "--tabs-nice",
        type=int,
        default=0,
        help="niceness of the tabs' process and its children (19: below the station's server)",
    )
    parser.add_argument(
        "--connect-timeout",
        type=float,
        default=CONNECT_TIMEOUT_S,
        help="seconds the tabs may take to start and log in",
    )
    args = parser.parse_args()
    # As `fes-station serve` does before its first thread: the threads below inherit it.
    request_background_realtime()
    with tempfile.TemporaryDirectory() as directory:
        settings = Settings(
            data_dir=Path(directory),
            database_url=f"sqlite:///{directory}/bench.sqlite3",
            secret_key=SecretStr(secrets.token_urlsafe(48)),
            station_id="bench-ui",
        )
        station = Station.from_config("bench-ui")
        app = create_app(settings, station=station)
        with TestClient(app) as client:
            state = app.state
            with state.session_factory.begin() as db:
                user_service.create_user(
                    db, username=USERNAME, password=PASSWORD, role=Role.CLINICIAN, actor=None
                )
            state.users.reload()
            state.live.in_step = not args.polls_out_of_step
            services = UiServices(settings, state.session_factory, state.sessions, station)
            ui = ClinicianUi(
                services,
                throttle=state.login_throttle,
                directory=state.users,
                live=state.live,
                port=0,
            )
            try:
                run(args, Bench(client, station, ui))
            finally:
                ui.stop()


def run(args: argparse.Namespace, bench: Bench) -> None:
    load_before = _load()
    session_id = bench.start_session()
    bench.wait_for_angle_control()
    _wait(SETTLE_S, "settling")
    target = browser_tabs_process if args.browser else socket_tabs_process
    context = multiprocessing.get_context("spawn")
    with bench.gc.recording(), context.Manager() as manager:
        baseline = bench.measure("no tabs", args.duration)
        connected, stop, results = manager.Event(), manager.Event(), manager.Queue()
        tabs = context.Process(
            target=target,
            args=(bench.ui.port, args.tabs, PASSWORD, connected, stop, results, args.tabs_nice),
            daemon=True,  # ended with the bench, also when it gives up on them
        )
        tabs.start()
        with tqdm(desc="tabs starting and logging in", unit="s", leave=False) as progress:
            started = time.monotonic()
            while not connected.wait(1.0):
                if not tabs.is_alive() or time.monotonic() - started > args.connect_timeout:
                    raise SystemExit(
                        f"the tabs did not all log in within {args.connect_timeout:.0f} s "
                        "(chromium draws viser's 3D view in software: a busy machine may need "
                        "a longer --connect-timeout, or fewer --tabs)"
                    )
                progress.update()
        _wait(SETTLE_S, "tabs settling")
        loaded = bench.measure(f"{args.tabs} tabs", args.duration, tabs.pid)
        stop.set()
        per_tab = [results.get(timeout=60.0) for _ in range(args.tabs)]
        tabs.join(30.0)
    timing = bench.station.timing_statistics()  # while it runs: the mitigations in effect
    bench.post(f"/sessions/{session_id}/stop")
    kind = "chromium pages" if args.browser else "protocol clients (no browser)"
    print(
        f"session {session_id}: {args.tabs} tabs ({kind}, nice {args.tabs_nice}), "
        f"{args.duration:.0f} s per window; "
        f"load average (1/5/15 min) {load_before} before, {_load()} after, "
        f"{os.cpu_count()} CPUs"
    )
    print(
        f"live publisher: a poll every {POLL_INTERVAL_S * 1e3:.0f} ms "
        f"({1 / POLL_INTERVAL_S:.1f} Hz, {POLL_TICKS} ticks), "
        f"{'NOT in step' if args.polls_out_of_step else 'in step'} with the ticks; "
        f"WebSocket rows every {DECIMATION}rd tick"
    )
    shown = [tab["shown"] for tab in per_tab]
    report(bench.ring, baseline, loaded, shown, [tab["frames_3d"] for tab in per_tab], timing)
    if args.browser:
        print("\neach page's main thread from login to the end, in % of one core")
        print(f"{'tab':>4} " + " ".join(f"{name:>20}" for name in MAIN_THREAD_METRICS))
        for k, tab in enumerate(per_tab):
            print(
                f"{k:4d} " + " ".join(f"{tab['main_thread'][n]:20.1%}" for n in MAIN_THREAD_METRICS)
            )


def report(
    ring: RingBuffer,
    baseline: Window,
    loaded: Window,
    shown: list[dict[str, list[tuple[float, float]]]],
    frames: list[list[float]],
    timing: dict[str, float],
) -> None:
    """The figures and the goals; a tab's first series (``arrived``, or a browser's
    ``painted``) is the one the goals are judged on."""
    wake, theta = ring.column("wake_s"), ring.column("theta")
    ticks = np.concatenate([baseline.ticks, loaded.ticks])
    print(f"\nθ (rad) shown per tab (delay: the tick's wake-up → shown), {loaded.label}")
    print(
        f"{'tab':>4} {'series':>12} {'changes':>8} {'rate Hz':>8} {'matched':>8} "
        f"{'delay p50':>10} {'p95':>8} (ms)"
    )
    rates, all_delays = [], []
    for k, tab in enumerate(shown):
        for n, (series, changes) in enumerate(tab.items()):
            within = [(t, v) for t, v in changes if loaded.span[0] <= t < loaded.span[1]]
            found = delays(ticks[:, wake], ticks[:, theta], within)
            if n == 0:
                rates.append(len(within) / loaded.seconds)
                all_delays += found
            print(
                f"{k:4d} {series:>12} {len(within):8d} {len(within) / loaded.seconds:8.2f} "
                f"{len(found):8d} {_ms(found, 50):10.1f} {_ms(found, 95):8.1f}"
            )
    if any(frames):
        drawn = [sum(loaded.span[0] <= t < loaded.span[1] for t in tab) for tab in frames]
        print(
            "3D view drawn per tab (frames/s): "
            + ", ".join(f"{count / loaded.seconds:.1f}" for count in drawn)
        )
    rounded = np.round(loaded.ticks[:, theta], 3)
    still = float(np.mean(rounded[POLL_TICKS:] == rounded[:-POLL_TICKS]))
    print(
        f"θ unchanged (3 decimals) over {POLL_TICKS} ticks (one poll) in {still:.1%} of the "
        f"window (viser sends no unchanged value): at most {(1 - still) / POLL_INTERVAL_S:.2f} Hz"
    )
    late = ring.column("lateness_s")
    print("\ncontrol loop lateness (wake-up − deadline) from the ring")
    print(
        f"{'window':>14} {'ticks':>6} {'p50':>8} {'p99':>8} {'max':>8} (ms)  "
        f"late > {SLOW_WAKE_S * 1e3:.1f} ms (the GIL held elsewhere, or no free core)"
    )
    for window in (baseline, loaded):
        column = window.ticks[:, late]
        print(
            f"{window.label:>14} {len(column):6d} {_ms(column, 50):8.3f} {_ms(column, 99):8.3f} "
            f"{float(np.max(column)) * 1e3:8.3f}       {float(np.mean(column > SLOW_WAKE_S)):.1%}"
        )
    print(
        f"runtime, whole session: {timing.get('ticks', 0):.0f} ticks, "
        f"{timing.get('overruns', 0):.0f} overruns, max lateness "
        f"{timing.get('lateness_max_s', 0) * 1e3:.3f} ms; GIL switch interval "
        f"{timing.get('switch_interval_s', 0) * 1e3:.1f} ms, SCHED_FIFO "
        f"{'granted' if timing.get('sched_fifo') else 'not granted'}, "
        f"{gc.get_freeze_count()} objects frozen out of gc (as `fes-station serve` runs it)"
    )
    print(
        "\nthis process's threads: CPU in % of one core, and preemptions per second (the kernel "
        "took the core while the thread could run); gc pauses (every thread waits)"
    )
    groups = sorted(set(baseline.cpu) | set(loaded.cpu), key=lambda g: -loaded.cpu.get(g, 0.0))
    print(
        f"{'':>22} {baseline.label:>9} {loaded.label:>9}  "
        f"preempted/s {baseline.label} → {loaded.label}"
    )
    for group in groups:
        if max(baseline.cpu.get(group, 0.0), loaded.cpu.get(group, 0.0)) >= 0.001:
            before, after = baseline.preempted.get(group, 0.0), loaded.preempted.get(group, 0.0)
            print(
                f"{group:>22} {baseline.cpu.get(group, 0.0):9.1%} {loaded.cpu.get(group, 0.0):9.1%}"
                f"  {before:8.1f} → {after:.1f}"
            )
    for window in (baseline, loaded):
        pauses = [pause for _, _, pause in window.gc_pauses]
        print(
            f"gc, {window.label}: {len(pauses)} collections, {sum(pauses) * 1e3:.1f} ms in all, "
            f"longest {max(pauses, default=0.0) * 1e3:.2f} ms"
        )
    tabs_cpu = sum(loaded.tab_processes.values())
    print(
        f"\nthe tabs' processes, {loaded.label}: CPU in % of one core "
        f"({tabs_cpu:.1%} in all, {tabs_cpu / len(shown):.1%} per tab)"
    )
    for kind, share in sorted(loaded.tab_processes.items(), key=lambda item: -item[1]):
        if share >= 0.001:
            print(f"{kind:>22} {share:9.1%}")
    change = _ms(loaded.ticks[:, late], 99) - _ms(baseline.ticks[:, late], 99)
    delay_p95 = _ms(all_delays, 95)
    goals = [
        (
            f"rate >= {RATE_GOAL_HZ:.0f} Hz per tab",
            f"min {min(rates):.2f} Hz",
            min(rates) >= RATE_GOAL_HZ,
        ),
        (
            f"delay p95 <= {DELAY_P95_GOAL_S * 1e3:.0f} ms",
            f"{delay_p95:.1f} ms",
            delay_p95 <= DELAY_P95_GOAL_S * 1e3,
        ),
        (
            f"lateness p99 change <= {LATENESS_P99_CHANGE_GOAL_S * 1e3:.1f} ms",
            f"{change:+.3f} ms",
            change <= LATENESS_P99_CHANGE_GOAL_S * 1e3,
        ),
    ]
    print()
    for goal, measured, met in goals:
        print(f"goal {goal}: {measured}, {'met' if met else 'NOT met'}")


if __name__ == "__main__":
    main()
