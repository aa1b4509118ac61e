"""The byte-emulated station end to end, the way a user runs it from the README.

``fes-station devices emulate --subject nominal --link-dir DIR`` runs the emulators as a
separate process; a station file names the stable links it prints; ``devices check`` connects
to every device, twice; ``fes-station serve --devices`` runs the station on the real drivers;
a REST session calibrates the λ-ranges, tunes the λ-gains and runs 30 s of angle control,
whose export must track the controller's nominal response. Then the emulator process is killed
(SIGKILL) in the middle of a second session: its recording must show stimulation off within
one tick of the last update the stimulator acknowledged, with a fault event; the server stays
up; once the emulators are started again under the same links, a third session runs to its end.
Once with the RehaStim 2, once with the RehaStim 1.

The ticks run on the wall clock through ptys, so these are slow tests (about a minute and a
half each) that need a host with a CPU free for their processes: ``timing``, run on their own
after the rest of the suite (:data:`tests.budgets.EMULATED_STATION_SESSION_S`).
"""

from __future__ import annotations

import csv
import io
import json
import math
import signal
import subprocess
import threading
import time
import zipfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import httpx
import pytest

from server.security import Role
from tests import budgets
from tests.server.api_settings import PASSWORD
from tests.server.http_api import HttpApi
from tests.server.serve_process import FES_STATION, Served, serving
from tests.server.station_api import USERS, new_subject
from tests.waiting import wait_until

pytestmark = [pytest.mark.slow, pytest.mark.timing, pytest.mark.timeout(900)]

T = TypeVar("T")

ROLES = ("stimulator", "emg", "imu", "angle_encoder")
DRIVERS = {
    "emg": "framed-emg:generic-emg-int24-2ch-4k",
    "imu": "razor",
    "angle_encoder": "framed-angle:generic-angle-encoder-int16-200hz",
}
STIMULATOR_DRIVERS = {"rehastim2": "sciencemode2", "rehastim1": "sciencemode1"}
SENSOR_EMULATORS = ("razor", "emg", "angle")

START_S = 60.0
"""Bound on the emulators printing their ports (a Python process importing numpy and scipy: a
few seconds, tens on a loaded host), and on a session arming or changing state."""
PERIOD_S = 0.036

ANGLE_CONTROL_S = 30.0
LEVELS_RAD = [0.0, 0.1, 0.0, -0.1]
TRACKING_RMS_RAD = 0.05
"""RMS(θ − θ_nom) over the angle control the export must stay within (the issue's goal)."""
PROTOCOL: dict[str, Any] = {
    "phases": [
        {"kind": "lambda_range_calibration", "timeout_s": 30.0},
        {"kind": "lambda_gain_tuning", "timeout_s": 30.0},
        {"kind": "rest", "duration_s": 1.0},
        {
            "kind": "angle_control",
            "duration_s": ANGLE_CONTROL_S,
            "Tcc_d": 0.05,
            "reference": {
                "shape": "steps",
                "levels_rad": LEVELS_RAD,
                "step_duration_s": ANGLE_CONTROL_S / len(LEVELS_RAD),
            },
        },
    ]
}


def holding(duration_s: float) -> dict[str, Any]:
    """Angle control at rest (0 rad) for ``duration_s``, on the subject's stored calibrations."""
    return {
        "phases": [
            {"kind": "angle_control", "duration_s": duration_s, "reference": 0.0, "Tcc_d": 0.05}
        ]
    }


KILLED_AFTER_TICKS = 150
"""Ticks of the second session before its emulators are killed (about 5 s)."""


@dataclass
class Emulators:
    """A running ``fes-station devices emulate`` process and the links it printed."""

    process: subprocess.Popen[str]
    links: dict[str, Path] = field(default_factory=dict)
    """Role → the stable port name (a link in the link folder)."""


@contextmanager
def emulating(names: list[str], link_dir: Path) -> Iterator[Emulators]:
    """``devices emulate NAMES --subject nominal --link-dir link_dir`` until it printed one
    ``role name link pty`` line per emulator; killed on exit if still running."""
    command = [
        *FES_STATION, "devices", "emulate", *names,
        "--subject", "nominal", "--seed", "3", "--link-dir", str(link_dir),
    ]  # fmt: skip
    process = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
    emulators = Emulators(process)
    lines: list[list[str]] = []

    def read_stdout() -> None:
        assert process.stdout is not None
        lines.extend(line.split() for line in process.stdout)

    threading.Thread(target=read_stdout, daemon=True).start()
    try:
        wait_until(
            lambda: len(lines) == len(names) or process.poll() is not None,
            START_S,
            what="the emulators' ports",
        )
        assert process.poll() is None, f"devices emulate exited with {process.returncode}"
        for role, name, link, pty in lines:
            assert Path(link).resolve() == Path(pty), (name, link, pty)
            emulators.links[role] = Path(link)
        yield emulators
    finally:
        if process.poll() is None:
            process.kill()
        process.wait()


def station_file(path: Path, stimulator: str, links: dict[str, Path]) -> Path:
    """The station TOML a user writes from the printed ports."""
    drivers = {"stimulator": STIMULATOR_DRIVERS[stimulator], **DRIVERS}
    path.write_text(
        "".join(f'[{role}]\ndriver = "{drivers[role]}"\nport = "{links[role]}"\n' for role in ROLES)
    )
    return path


def check_devices(station: Path, stimulator: str) -> None:
    result = subprocess.run(
        [*FES_STATION, "devices", "check", str(station)],
        capture_output=True, text=True, check=False, timeout=60,
    )  # fmt: skip
    assert (result.returncode, result.stderr) == (0, ""), result.stderr
    driver = STIMULATOR_DRIVERS[stimulator]
    assert result.stdout.splitlines()[0].startswith(f"stimulator: ready ({driver} on ")
    for line in result.stdout.splitlines():
        assert ": ready (" in line, line


def create_users(data_dir: Path) -> None:
    """One account per role of :data:`USERS`, made with ``fes-station users create``."""
    for role, username in USERS.items():
        subprocess.run(
            [*FES_STATION, "users", "create", "--username", username, "--role", role.value,
             "--password-stdin", "--data-dir", str(data_dir)],
            input=PASSWORD, text=True, check=True, capture_output=True, timeout=60,
        )  # fmt: skip


ASK_EVERY_S = 0.25
"""How often a waiting test asks the server (wait_until polls every few milliseconds; a
request that often would load the station it observes)."""


def asked_every(question: Callable[[], T]) -> Callable[[], T]:
    """``question``, asked of the server at most every :data:`ASK_EVERY_S` (the last answer
    in between)."""
    asked: list[tuple[float, T]] = []

    def answer() -> T:
        now = time.monotonic()
        if not asked or now - asked[-1][0] >= ASK_EVERY_S:
            asked[:] = [(now, question())]
        return asked[-1][1]

    return answer


def session_state(api: HttpApi, session_id: int) -> str:
    state: str = api.ok(api.get(f"/sessions/{session_id}"))["state"]
    return state


def run_session(api: HttpApi, subject: str, protocol: dict[str, Any]) -> int:
    """Create, arm and start a session of ``protocol`` on ``subject``; its id."""
    body = {"subject_code": subject, "protocol": protocol}
    session_id: int = api.ok(api.post("/sessions", Role.RESEARCHER, body), 201)["id"]
    for action, role in (("arm", Role.CLINICIAN), ("start", Role.RESEARCHER)):
        response = api.post(f"/sessions/{session_id}/{action}", role)
        if response.status_code != 200:
            events = "\n".join(events_of(api, session_id))
            pytest.fail(f"{action}: {response.status_code} {response.text}\n{events}")
    return session_id


def assert_completed(api: HttpApi, ended: dict[str, Any]) -> None:
    """The session ran its protocol to the end; else the failure shows all its events."""
    if (ended["state"], ended["end_reason"]) != ("finished", "the protocol completed"):
        events = "\n".join(events_of(api, ended["id"]))
        pytest.fail(f"session {ended['id']} {ended['state']}: {ended['end_reason']}\n{events}")


def events_of(api: HttpApi, session_id: int) -> list[str]:
    """The session's events, one line each (what a failure message shows)."""
    events = api.ok(api.get(f"/sessions/{session_id}/events"))
    return [f"{event['t_s']:.3f} {event['kind']}: {event['message']}" for event in events]


def wait_for_end(api: HttpApi, session_id: int, deadline_s: float) -> dict[str, Any]:
    state = asked_every(lambda: session_state(api, session_id))
    wait_until(
        lambda: state() in ("finished", "aborted"), deadline_s, what=f"session {session_id} to end"
    )
    ended: dict[str, Any] = api.ok(api.get(f"/sessions/{session_id}"))
    return ended


@dataclass(frozen=True)
class Recording:
    rows: list[dict[str, float]]
    events: list[dict[str, Any]]
    phase_names: dict[float, str]

    def phase(self, row: dict[str, float]) -> str:
        return self.phase_names[row["phase"]]


def export(api: HttpApi, session_id: int) -> Recording:
    """The session's CSV export: its ticks and its events (the JSON sidecar)."""
    response = api.get(f"/sessions/{session_id}/export?format=csv")
    assert response.status_code == 200, response.text
    with zipfile.ZipFile(io.BytesIO(response.content)) as bundle:
        text = io.TextIOWrapper(bundle.open(f"session-{session_id}.csv"))
        rows = [{k: float(v) for k, v in row.items()} for row in csv.DictReader(text)]
        sidecar = json.loads(bundle.read(f"session-{session_id}.json"))
    codes = sidecar["legends"]["phase"]["codes"]
    return Recording(rows, sidecar["events"], {code["code"]: code["name"] for code in codes})


def run_the_station(tmp_path: Path, stimulator: str) -> None:
    names = [stimulator, *SENSOR_EMULATORS]
    link_dir = tmp_path / "ports"
    home = tmp_path / "station"
    create_users(home / "var")
    with emulating(names, link_dir) as emulators:
        station = station_file(tmp_path / "station.toml", stimulator, emulators.links)
        check_devices(station, stimulator)
        check_devices(station, stimulator)  # the emulators accept a new connection
        with serving(home, f"e2e-{stimulator}", devices=station) as served:
            with httpx.Client(base_url=served.base_url, timeout=30.0) as http:
                api = HttpApi(http)
                api.log_in(USERS)
                subject = new_subject(api)
                tracked_session(api, subject)
                killed_session(api, subject, emulators, served)
            with (
                emulating(names, link_dir),
                httpx.Client(base_url=served.base_url, timeout=30.0) as http,
            ):
                api = HttpApi(http)
                api.log_in(USERS)
                again = run_session(api, subject, holding(3.0))
                ended = wait_for_end(api, again, budgets.EMULATED_STATION_SESSION_S)
                assert_completed(api, ended)


def tracked_session(api: HttpApi, subject: str) -> None:
    """Calibration, tuning and 30 s of angle control that tracks θ_nom within 0.05 rad RMS."""
    session_id = run_session(api, subject, PROTOCOL)
    ended = wait_for_end(api, session_id, budgets.EMULATED_STATION_SESSION_S)
    assert_completed(api, ended)
    recording = export(api, session_id)
    assert [row["tick"] for row in recording.rows] == [float(n) for n in range(len(recording.rows))]
    control = [row for row in recording.rows if recording.phase(row) == "angle_control"]
    assert abs(len(control) - ANGLE_CONTROL_S / PERIOD_S) <= 2
    assert all(row["armed"] == 1.0 and row["fault"] == 0.0 for row in control)
    errors = [row["theta"] - row["theta_nom"] for row in control]
    rms = math.sqrt(sum(e * e for e in errors) / len(errors))
    print(f"angle control: RMS(θ − θ_nom) = {rms:.4f} rad over {len(control)} ticks")
    assert rms <= TRACKING_RMS_RAD
    # The arm really moved to the levels (not a subject at rest that θ_nom never left).
    assert max(row["theta"] for row in control) > 0.05
    assert min(row["theta"] for row in control) < -0.05
    assert "fault" not in {event["kind"] for event in recording.events}


def killed_session(api: HttpApi, subject: str, emulators: Emulators, served: Served) -> None:
    """SIGKILL the emulators mid-session: stimulation off within one tick, a fault event,
    the server still up."""
    session_id = run_session(api, subject, holding(120.0))

    def progress() -> tuple[str, int]:
        statistics = api.ok(api.get(f"/sessions/{session_id}/live-statistics"))
        return statistics["state"], statistics["ticks"]

    asked = asked_every(progress)
    wait_until(
        lambda: asked()[0] != "running" or asked()[1] >= KILLED_AFTER_TICKS,
        START_S,
        what="the session to run",
    )
    if asked()[0] != "running":
        pytest.fail(f"session {session_id} ended early:\n" + "\n".join(events_of(api, session_id)))
    emulators.process.send_signal(signal.SIGKILL)
    emulators.process.wait()
    ended = wait_for_end(api, session_id, START_S)
    assert ended["state"] == "aborted", ended
    assert served.process.poll() is None  # the server stays up
    assert api.http.get("/api/v1/health").status_code == 200

    recording = export(api, session_id)
    rows = recording.rows
    sent = [i for i, row in enumerate(rows) if row["armed"] == 1.0 and row["fault"] == 0.0]
    assert len(sent) >= KILLED_AFTER_TICKS - 5
    last_acknowledged = sent[-1]
    # Every update before the fault was acknowledged (an unacknowledged one faults its tick).
    assert sent == list(range(sent[0], last_acknowledged + 1))
    faulted = rows[last_acknowledged + 1]
    assert faulted["fault"] != 0.0  # the next tick found the lost devices
    for row in rows[last_acknowledged + 2 :]:
        assert row["armed"] == 0.0
        assert row["stim_current_mA1"] == row["stim_current_mA2"] == 0.0
    faults = [event for event in recording.events if event["kind"] == "fault"]
    assert faults, [event["kind"] for event in recording.events]
    assert faults[0]["data"]["was_armed"] is True


@pytest.mark.parametrize("stimulator", ["rehastim2", "rehastim1"])
def test_an_emulated_station_runs_loses_its_devices_and_runs_again(
    tmp_path: Path, stimulator: str
) -> None:
    run_the_station(tmp_path, stimulator)
