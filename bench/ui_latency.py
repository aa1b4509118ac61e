"""The clinician UI's live feed under tabs: update rate and delay of ``θ (rad)``, loop lateness.

In this process: the real app (lifespan, SQLite in a temporary directory) with a simulated station
on the wall clock, the live publisher, and the clinician UI on a free loopback port; a subject
with the simulated subject's model and limits, and one session of angle control following a
sine, armed and started over REST. The control loop is measured for ``--duration`` seconds with
the UI up and no tab connected (the baseline), then ``--tabs`` tabs connect, log in as a
clinician through the login form, and it is measured again for ``--duration`` seconds.

The tabs are websocket clients that speak viser's protocol (bench/viser_tab_client.py), in a
process of their own as browsers would be; each records when an update of its ``θ (rad)``
number arrives, on this host's monotonic clock. The runtime's ring has every tick's wake-up on
the same clock and its θ: a displayed value (three decimals) is matched to the latest tick at or
before its arrival whose θ rounds to it, and the delay is arrival − that tick's wake-up (while θ
holds still to three decimals this is a lower bound; the sine keeps it moving). The update rate
is a tab's θ updates over the measured window. Lateness (wake-up − deadline) p50/p99 comes from
the ring's rows of each window; the runtime's own timing statistics (overruns) are printed too.

    .venv/bin/python bench/ui_latency.py [--duration 20] [--tabs 3]

Goals: ≥ 10 Hz per tab, delay p95 ≤ 150 ms, lateness p99 with tabs − baseline ≤ 0.2 ms.
"""

from __future__ import annotations

import argparse
import multiprocessing
import secrets
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from fastapi.testclient import TestClient
from pydantic import SecretStr
from tqdm import tqdm

from bench.viser_tab_client import TabClient
from control_core.parameters import parameter_set_to_mapping
from control_core.pipeline import PHASE_CODES, PipelinePhase
from devices.simulated import load_subject_config
from server.api import create_app
from server.runtime.ring_buffer import RingBuffer
from server.security import Role
from server.services import users as user_service
from server.services.live import POLL_INTERVAL_S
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
POLL_TICKS = 3
"""Ticks (108 ms) about one poll of the live publisher (100 ms) apart."""
CALIBRATION_TIMEOUT_S = 60.0
"""Bound on each of the session's λ-range calibration and λ-gain tuning (wall clock)."""
SINE = {"shape": "sine", "amplitude_rad": 0.2, "frequency_hz": 0.25, "offset_rad": 0.1}
"""θ_ref of the session: θ changes every tick at three decimals."""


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


def tabs_process(
    url: str, tabs: int, password: str, connected: Any, stop: Any, results: Any
) -> None:
    """``tabs`` tab clients until ``stop`` (manager proxies); puts each one's arrivals."""
    origin = url.replace("ws", "http", 1)
    clients = [TabClient(url, origin, USERNAME, password, THETA_LABEL) for _ in range(tabs)]
    for client in clients:
        client.start()
    connected.set()
    stop.wait()
    for client in clients:
        client.stop()
        results.put(client.arrivals)


def _token(client: TestClient) -> dict[str, str]:
    response = client.post("/api/v1/auth/token", data={"username": USERNAME, "password": PASSWORD})
    response.raise_for_status()
    return {"Authorization": f"Bearer {response.json()['access_token']}"}


def _start_session(client: TestClient, duration_s: float) -> int:
    headers = _token(client)

    def post(path: str, body: Any = None) -> Any:
        response = client.post(f"/api/v1{path}", headers=headers, json=body)
        assert response.status_code in (200, 201), response.text
        return response.json()

    code = f"BENCH-{secrets.token_hex(4)}"
    post("/subjects", {"code": code})
    parameters = parameter_set_to_mapping(true_parameters(load_subject_config("nominal")))
    identification = {"parameters": parameters, "provenance": {"method": "simulation"}}
    post(f"/subjects/{code}/identifications", identification)
    setup = {"channel_limits": [_limits(1, "anterior_deltoid"), _limits(2, "posterior_deltoid")]}
    post(f"/subjects/{code}/setups", setup)
    phases = [
        {"kind": "lambda_range_calibration", "timeout_s": CALIBRATION_TIMEOUT_S},
        {"kind": "lambda_gain_tuning", "timeout_s": CALIBRATION_TIMEOUT_S},
        {"kind": "angle_control", "duration_s": duration_s, "reference": SINE},
    ]
    session = post("/sessions", {"subject_code": code, "protocol": {"phases": phases}})
    post(f"/sessions/{session['id']}/arm")
    post(f"/sessions/{session['id']}/start")
    return int(session["id"])


def _wait(seconds: float, label: str) -> tuple[float, float]:
    """Sleep ``seconds`` with a progress bar; the window on the monotonic clock."""
    start = time.monotonic()
    for _ in tqdm(range(round(seconds)), desc=label, unit="s", leave=False):
        time.sleep(1.0)
    return start, time.monotonic()


def _wait_for_angle_control(ring: RingBuffer) -> None:
    """Until the session's calibration and tuning are done (θ moves only then)."""
    angle_control = PHASE_CODES[PipelinePhase.ANGLE_CONTROL]
    deadline = time.monotonic() + 2 * CALIBRATION_TIMEOUT_S
    with tqdm(desc="calibrating and tuning", unit="s", leave=False) as progress:
        while (latest := ring.latest()) is None or latest["phase"] != angle_control:
            if time.monotonic() > deadline:
                raise SystemExit("the session did not reach angle control")
            time.sleep(1.0)
            progress.update()


def _window(ring: RingBuffer, window: tuple[float, float]) -> np.ndarray:
    rows = ring.read(max(ring.written - ring.capacity, 0)).rows
    wake = rows[:, ring.column("wake_s")]
    return rows[(wake >= window[0]) & (wake < window[1])]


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=20.0, help="seconds per measurement")
    parser.add_argument("--tabs", type=int, default=3, help="UI tabs connected")
    args = parser.parse_args()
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
            services = UiServices(settings, state.session_factory, state.sessions, station)
            ui = ClinicianUi(
                services,
                throttle=state.login_throttle,
                directory=state.users,
                live=state.live,
                port=0,
            )
            try:
                run(args, client, station, ui)
            finally:
                ui.stop()


def run(args: argparse.Namespace, client: TestClient, station: Station, ui: ClinicianUi) -> None:
    session_id = _start_session(client, 2 * args.duration + 4 * SETTLE_S + 10.0)
    view = station.view
    if view is None:
        raise SystemExit("the session's runtime did not start")
    ring = view.ring
    _wait_for_angle_control(ring)
    _wait(SETTLE_S, "settling")
    baseline = _window(ring, _wait(args.duration, "no tabs"))
    context = multiprocessing.get_context("spawn")
    with context.Manager() as manager:
        connected, stop, results = manager.Event(), manager.Event(), manager.Queue()
        url = f"ws://127.0.0.1:{ui.port}"
        tabs = context.Process(
            target=tabs_process, args=(url, args.tabs, PASSWORD, connected, stop, results)
        )
        tabs.start()
        connected.wait(30.0)
        _wait(SETTLE_S, "tabs logging in")
        window = _wait(args.duration, f"{args.tabs} tabs")
        loaded = _window(ring, window)
        stop.set()
        arrivals = [results.get(timeout=30.0) for _ in range(args.tabs)]
        tabs.join(10.0)
    timing = station.timing_statistics()
    report(args, ring, baseline, loaded, arrivals, window, timing, session_id)


def report(
    args: argparse.Namespace,
    ring: RingBuffer,
    baseline: np.ndarray,
    loaded: np.ndarray,
    arrivals: list[list[tuple[float, float]]],
    window: tuple[float, float],
    timing: dict[str, float],
    session_id: int,
) -> None:
    span = window[1] - window[0]
    all_delays: list[float] = []
    print(f"session {session_id}: {args.tabs} tabs, {args.duration:.0f} s per window")
    print(
        f"{'tab':>4} {'updates':>8} {'rate Hz':>8} {'matched':>8} {'delay p50':>10} {'p95':>8} (ms)"
    )
    for k, tab in enumerate(arrivals):
        shown = [(t, v) for t, v in tab if window[0] <= t < window[1]]
        ticks = np.concatenate([baseline, loaded])
        found = delays(ticks[:, ring.column("wake_s")], ticks[:, ring.column("theta")], shown)
        all_delays += found
        print(
            f"{k:4d} {len(shown):8d} {len(shown) / span:8.2f} {len(found):8d} "
            f"{_ms(found, 50):10.1f} {_ms(found, 95):8.1f}"
        )
    theta = np.round(loaded[:, ring.column("theta")], 3)
    still = float(np.mean(theta[POLL_TICKS:] == theta[:-POLL_TICKS])) if len(theta) else 0.0
    print(
        f"θ unchanged (3 decimals) over {POLL_TICKS} ticks in {still:.1%} of the window: "
        "viser sends no update for a value that did not change, so a tab's rate can be at most "
        f"{(1.0 - still) / POLL_INTERVAL_S:.2f} Hz here"
    )
    rates = [len([1 for t, _ in tab if window[0] <= t < window[1]]) / span for tab in arrivals]
    late = ring.column("lateness_s")
    base_p50, base_p99 = (_ms(baseline[:, late], q) for q in (50, 99))
    tab_p50, tab_p99 = (_ms(loaded[:, late], q) for q in (50, 99))
    delay_p95 = _ms(all_delays, 95)
    print(f"{'':14}{'ticks':>6} {'late p50':>9} {'p99':>8} (ms)")
    print(f"{'no tabs':14}{len(baseline):6d} {base_p50:9.3f} {base_p99:8.3f}")
    print(f"{f'{args.tabs} tabs':14}{len(loaded):6d} {tab_p50:9.3f} {tab_p99:8.3f}")
    print(
        f"ratios tabs/no tabs: lateness p50 {tab_p50 / base_p50:.2f}, p99 {tab_p99 / base_p99:.2f}"
    )
    print(
        f"runtime statistics: {timing.get('ticks', 0):.0f} ticks, "
        f"{timing.get('overruns', 0):.0f} overruns, max lateness "
        f"{timing.get('lateness_max_s', 0) * 1e3:.3f} ms"
    )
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
            f"{tab_p99 - base_p99:+.3f} ms",
            tab_p99 - base_p99 <= LATENESS_P99_CHANGE_GOAL_S * 1e3,
        ),
    ]
    for goal, measured, met in goals:
        print(f"goal {goal}: {measured} {'met' if met else 'NOT met'}")


if __name__ == "__main__":
    main()
