"""``fes-station serve`` end to end, in a subprocess on free loopback ports."""

from __future__ import annotations

import os
import signal
import sqlite3
import stat
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from sqlalchemy import select
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode
from websockets.sync.client import connect

from devices.realtime import BACKGROUND_RR_PRIORITY
from fes_station.cli import build_parser
from server.db import make_engine, make_session_factory
from server.db.models import Event, SessionState, StimulationSession
from server.db.recording import read_recording
from server.security import Role
from server.settings import DATABASE_FILENAME, DEFAULT_MAX_BODY_BYTES, SECRET_KEY_FILENAME
from tests.scheduling import policy_permitted
from tests.server.http_api import HttpApi, create_users
from tests.server.loopback import free_port
from tests.server.serve_process import FES_STATION, START_DEADLINE_S, serving
from tests.server.station_api import USERS
from tests.waiting import holds_within, wait_until

STOP_DEADLINE_S = 15.0


def thread_policies(pid: int) -> set[tuple[int, int]]:
    """(policy, priority) of every thread of process ``pid``."""
    policies = set()
    for tid in (int(name) for name in os.listdir(f"/proc/{pid}/task")):
        try:
            policies.add((os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority))
        except ProcessLookupError:
            continue  # the thread ended meanwhile
    return policies


def test_serve_has_help() -> None:
    help_text = build_parser()._subparsers._group_actions[0].choices["serve"].format_help()
    options = ("--host", "--port", "--ui-host", "--ui-port", "--data-dir", "--database-url")
    for option in (*options, "--devices"):
        assert option in help_text


def test_serve_answers_on_both_ports_and_stops_cleanly_on_sigterm(tmp_path: Path) -> None:
    started = time.monotonic()
    with serving(tmp_path, "serve-test") as served:
        startup_s = time.monotonic() - started
        api_port, ui_port = served.api_port, served.ui_port
        assert f"API:         http://127.0.0.1:{api_port}/api/v1\n" in served.lines
        assert f"Clinician UI: http://127.0.0.1:{ui_port}/\n" in served.lines
        health = httpx.get(f"http://127.0.0.1:{api_port}/api/v1/health", timeout=1.0)
        assert health.status_code == 200, health.text
        assert health.json()["station_id"] == "serve-test"
        assert health.json()["devices"]["stimulator"]["state"] == "ready"
        # No thread of serve is left under the default policy where the host permits real-time
        # scheduling: such a thread would hold the interpreter lock while the host runs other
        # processes, and the device and control threads would wait for it.
        policies = thread_policies(served.process.pid)
        if policy_permitted(os.SCHED_RR, BACKGROUND_RR_PRIORITY):
            assert (os.SCHED_RR, BACKGROUND_RR_PRIORITY) in policies
            assert {policy for policy, _ in policies} <= {os.SCHED_RR, os.SCHED_FIFO}
        else:
            assert policies == {(os.SCHED_OTHER, 0)}
        # A WebSocket message is held to the body limit as a request body is.
        with connect(f"ws://127.0.0.1:{api_port}/api/v1/live", max_size=None) as socket:
            socket.send("x" * (DEFAULT_MAX_BODY_BYTES + 1))
            with pytest.raises(ConnectionClosed) as closed:
                socket.recv(timeout=10.0)
        assert closed.value.rcvd is not None
        assert closed.value.rcvd.code == CloseCode.MESSAGE_TOO_BIG
        page = httpx.get(f"http://127.0.0.1:{ui_port}/", timeout=5.0)
        assert page.status_code == 200
        assert "<html" in page.text.lower()
        # The data it created is the station account's alone.
        modes = {
            path.name: stat.S_IMODE(path.stat().st_mode)
            for path in [served.data_dir, *served.data_dir.iterdir()]
        }
        assert modes == {
            "var": 0o700,
            SECRET_KEY_FILENAME: 0o600,
            **{f"{DATABASE_FILENAME}{suffix}": 0o600 for suffix in ("", "-wal", "-shm")},
        }
        served.process.send_signal(signal.SIGTERM)
        stderr = served.process.stderr
        assert served.process.wait(STOP_DEADLINE_S) == 0, stderr.read() if stderr else ""
        print(f"serve answered after {startup_s:.2f} s")


DRAIN_HOLD_S = 1.5
"""How long the test keeps a request open after SIGTERM, so that uvicorn's drain lasts that
long: 40 ticks during which stimulation would go on if it were stopped only after the drain."""


def test_sigterm_latches_stimulation_off_before_the_drain(tmp_path: Path) -> None:
    with serving(tmp_path, "sigterm-test") as served:
        engine = make_engine(served.database_url)
        factory = make_session_factory(engine)
        create_users(factory)
        base_url = f"http://127.0.0.1:{served.api_port}"
        with httpx.Client(base_url=base_url, timeout=30.0) as http:
            api = HttpApi(http)
            api.log_in(USERS)
            session_id = api.running_session()

            def stimulating() -> bool:
                live = api.ok(api.get(f"/sessions/{session_id}/live-statistics"))
                latest = live["latest"] or {}
                return live["supervisor"] == "armed" and latest.get("stim_current_mA1", 0) > 0

            wait_until(stimulating, what="the session to stimulate")
            armed_seen_s = time.monotonic()

            # A request still open when the signal comes: its body arrives only on release, so
            # uvicorn's graceful drain waits for it.
            headers_sent, release = threading.Event(), threading.Event()
            answer: list[httpx.Response] = []

            def slow_body() -> Iterator[bytes]:
                headers_sent.set()
                yield b'{"note": "sent during'
                release.wait(STOP_DEADLINE_S)
                yield b' the drain"}'

            def annotate() -> None:
                with httpx.Client(base_url=base_url, timeout=30.0) as other:
                    answer.append(
                        other.post(
                            f"/api/v1/sessions/{session_id}/annotations",
                            content=slow_body(),
                            headers={
                                **api.headers(Role.RESEARCHER),
                                "Content-Type": "application/json",
                            },
                        )
                    )

            threading.Thread(target=annotate, daemon=True).start()
            assert headers_sent.wait(STOP_DEADLINE_S)
            api.ok(http.get("/api/v1/health"))  # a round trip: the open request was read
        served.process.send_signal(signal.SIGTERM)
        wait_until(
            lambda: served.printed("SIGTERM: stimulation latched off; draining connections"),
            what="the latch to be reported",
        )
        latch_seen_s = time.monotonic()  # the line is printed before the drain begins
        # The drain waits for the open request: the process lives on meanwhile.
        assert not holds_within(lambda: served.process.poll() is not None, DRAIN_HOLD_S)
        released_s = time.monotonic()
        release.set()
        stderr = served.process.stderr
        assert served.process.wait(STOP_DEADLINE_S) == 0, stderr.read() if stderr else ""
        assert [response.status_code for response in answer] == [201]  # served in the drain

        with factory() as db:
            row = db.get_one(StimulationSession, session_id)
            events = list(db.scalars(select(Event).where(Event.session_id == session_id)))
            recording = read_recording(db, session_id)
        engine.dispose()
    assert (row.state, row.end_reason) == (SessionState.ABORTED, "the station server shut down")
    # The control thread's clock is CLOCK_MONOTONIC, as this process's time.monotonic(): the
    # last armed tick ran before the latch was reported (so before the drain began), no tick
    # at all ran after the drain's open request was released, and it had stimulated till then.
    columns = recording.column_names
    wake_s = recording.values[:, columns.index("wake_s")]
    armed = recording.values[:, columns.index("armed")] == 1.0
    assert armed_seen_s < wake_s[armed].max() < latch_seen_s
    assert wake_s.max() < released_s
    faults = [e for e in events if e.kind == "fault"]
    assert [(e.data["fault"], e.data["was_armed"], e.message) for e in faults] == [
        ("shutdown", True, "the station received SIGTERM")
    ]
    assert any(e.kind == "annotation" and e.message == "sent during the drain" for e in events)


def test_a_station_that_cannot_start_stops_serve_with_its_error_in_one_line(tmp_path: Path) -> None:
    station_file = tmp_path / "station.toml"
    station_file.write_text(
        '[stimulator]\ndriver = "sciencemode2"\nport = "/nonexistent/ttyUSB9"\n'
    )
    command = [
        *FES_STATION, "serve", "--port", str(free_port()), "--ui-port", str(free_port()),
        "--data-dir", str(tmp_path / "var"), "--devices", str(station_file),
    ]  # fmt: skip
    result = subprocess.run(
        command, check=False, capture_output=True, text=True, timeout=START_DEADLINE_S
    )
    assert result.returncode == 1
    (line,) = result.stderr.splitlines()  # one line, no traceback
    assert line.startswith("fes-station: error: Cannot open /nonexistent/ttyUSB9 for the RehaStim")
    assert "Clinician UI:" not in result.stdout


def test_a_database_that_cannot_be_migrated_stops_serve_with_one_line(tmp_path: Path) -> None:
    # A database migrated by a newer FES Station: its revision is unknown here.
    data_dir = tmp_path / "var"
    data_dir.mkdir(mode=0o700)
    database = data_dir / DATABASE_FILENAME
    with sqlite3.connect(database) as connection:
        connection.execute("CREATE TABLE alembic_version (version_num VARCHAR(32) PRIMARY KEY)")
        connection.execute("INSERT INTO alembic_version VALUES ('deadbeef')")
    database.chmod(0o600)
    command = [
        *FES_STATION, "serve", "--port", str(free_port()), "--ui-port", str(free_port()),
        "--data-dir", str(data_dir),
    ]  # fmt: skip
    result = subprocess.run(
        command, check=False, capture_output=True, text=True, timeout=START_DEADLINE_S
    )
    assert (result.returncode, result.stderr) == (
        1,
        f"fes-station: error: the database sqlite:///{database} could not be migrated to "
        "head: CommandError: Can't locate revision identified by 'deadbeef'\n",
    )
    assert "Clinician UI:" not in result.stdout
