"""Recording faults through the real app on a simulated station (virtual clock).

A full disk (a small tmpfs holding the SQLite database, filled by a file), a stopped
PostgreSQL server and a dead recorder thread. In each: ``/health`` is degraded and names the
problem, armed stimulation pauses at the first tick ``recording_grace_s`` after the last
commit (counted on the runtime's virtual clock), the events that could not be written are saved
once writing works again, and the session's stored state ends up the run's.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError
from sqlalchemy.engine import URL
from sqlalchemy.exc import OperationalError

from devices.interfaces import DeviceError
from server.db import make_engine
from server.db.write_errors import STORAGE, TRANSIENT, write_error_kind
from server.recording import Recorder, RecorderConfig
from server.security import Role
from server.services.actor import Actor
from server.services.errors import EndNotStored
from server.services.live import FIELDS
from server.services.sessions import SessionService
from server.settings import DEFAULT_RECORDING_GRACE_S, Settings
from tests.server.api_settings import settings_for
from tests.server.postgres import PostgresUnavailableError, TemporaryPostgres
from tests.server.station_api import StationApi, station_api
from tests.waiting import holds_within, wait_until

TMPFS_SIZE = "8m"
"""Room for the migrated database and a few minutes of ticks; the filler takes the rest."""

LONG_CONTROL = {
    "phases": [
        {
            "kind": "angle_control",
            "duration_s": 600.0,
            "reference": {"shape": "steps", "levels_rad": [0.0, 0.05, 0.0], "step_duration_s": 1.3},
        }
    ]
}
"""Longer than any test here runs: the session stays running until it is stopped."""

FAIL_POLL_S = 0.2
MAX_TICKS = 2000


@contextlib.contextmanager
def station(url: URL, data_dir: Path) -> Iterator[StationApi]:
    yield from station_api(url, data_dir, "station-a")


@pytest.fixture
def small_tmpfs(tmp_path: Path) -> Iterator[Path]:
    """A mounted tmpfs of :data:`TMPFS_SIZE` (root only), unmounted afterwards."""
    mount = tmp_path / "tmpfs"
    mount.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("a full disk is a small tmpfs, and mounting one needs root")
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={TMPFS_SIZE}", "tmpfs", str(mount)],
        capture_output=True,
        text=True,
        check=False,
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {mounted.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "--lazy", str(mount)], check=False)


@pytest.fixture
def own_postgres() -> Iterator[TemporaryPostgres]:
    """A PostgreSQL server of this test alone (it is stopped and started again)."""
    try:
        server = TemporaryPostgres.start()
    except PostgresUnavailableError as error:
        pytest.skip(f"PostgreSQL tests need a local PostgreSQL installation: {error}")
    try:
        yield server
    finally:
        server.stop()


def fill(directory: Path) -> Path:
    """A file that takes every free byte of ``directory``'s file system."""
    path = directory / "filler"
    with path.open("wb", buffering=0) as filler:
        for size in (1 << 20, 1 << 16, 1 << 12, 1 << 9):
            with contextlib.suppress(OSError):
                while True:
                    filler.write(bytes(size))
    statvfs = os.statvfs(directory)
    assert statvfs.f_bavail * statvfs.f_frsize < 1 << 12
    return path


def run_until_failing(api: StationApi, recorder: Recorder, kind: str) -> None:
    """Run ticks (a few at a time) until the recorder's writes fail with ``kind``."""
    for _ in range(MAX_TICKS // 5):
        api.station.run_virtual(max_ticks=5)
        if holds_within(lambda: recorder.stats().write_error_kind == kind, FAIL_POLL_S):
            return
    pytest.fail(f"the recorder never failed ({kind}): {recorder.stats()}")


def ticks_until_disarmed(api: StationApi) -> int:
    """Run one tick at a time until stimulation is disarmed; the ticks run."""
    runtime = api.station.view.runtime
    for ticks in range(MAX_TICKS):
        if not runtime.supervisor.armed:
            return ticks
        runtime.run_ticks(1)  # with or without a protocol
    pytest.fail("stimulation was never paused")


def assert_paused_at_grace(api: StationApi, last_commit_s: float) -> None:
    """The tick that disarmed woke ``grace`` after the last commit, not a tick later; it sent
    nothing, the one before it was armed."""
    runtime = api.station.view.runtime
    period_s = runtime.options.period_s
    rows = runtime.ring.read(runtime.ring.written - 2).rows
    before, paused = (dict(zip(FIELDS[1:], row, strict=True)) for row in rows)
    assert before["armed"] == 1.0
    assert paused["armed"] == 0.0
    assert paused["stim_current_mA1"] == paused["stim_current_mA2"] == 0.0
    unrecorded_s = paused["wake_s"] - last_commit_s
    assert DEFAULT_RECORDING_GRACE_S <= unrecorded_s < DEFAULT_RECORDING_GRACE_S + period_s


def stimulator_fails(api: StationApi) -> None:
    """Five ticks whose stimulator update fails (a fault, then the session ends)."""
    spy = api.wiring.stimulator
    assert spy is not None
    spy.fail_update = DeviceError("stimulator link lost")
    try:
        api.station.run_virtual(max_ticks=5)
    finally:
        spy.fail_update = None


def health(api: StationApi) -> tuple[int, dict[str, Any]]:
    response = api.client.get("/api/v1/health")
    return response.status_code, response.json()


def event_kinds(api: StationApi, session_id: int) -> list[str]:
    return [event["kind"] for event in api.ok(api.get(f"/sessions/{session_id}/events"))]


def stored_state(api: StationApi, session_id: int) -> str:
    return api.ok(api.get(f"/sessions/{session_id}"))["state"]


def test_write_errors_are_classified_storage_or_transient(tmp_path: Path) -> None:
    path = tmp_path / "db.sqlite3"
    engine = make_engine(f"sqlite:///{path}")
    with engine.begin() as connection:
        connection.exec_driver_sql("CREATE TABLE ticks (t REAL)")
    engine.dispose()
    read_only = make_engine(f"sqlite:///file:{path}?mode=ro&uri=true")
    with pytest.raises(OperationalError) as raised, read_only.begin() as connection:
        connection.exec_driver_sql("INSERT INTO ticks VALUES (0.036)")
    assert "readonly" in str(raised.value)
    assert write_error_kind(raised.value) == STORAGE
    assert write_error_kind(OSError(errno.ENOSPC, "No space left on device")) == STORAGE
    unreachable = make_engine(f"sqlite:///{tmp_path / 'missing' / 'db.sqlite3'}")
    with pytest.raises(OperationalError) as raised, unreachable.connect():
        pass
    assert write_error_kind(raised.value) == TRANSIENT
    assert write_error_kind(ValueError("a bug")) is None


def test_a_full_disk_pauses_stimulation_after_the_grace_and_nothing_is_lost(
    small_tmpfs: Path,
) -> None:
    url = URL.create("sqlite", database=str(small_tmpfs / "fes.sqlite3"))
    with station(url, small_tmpfs) as api:
        session_id = api.armed_and_started(api.subject(), LONG_CONTROL)
        run = api.app.state.sessions._run
        api.station.run_virtual(max_ticks=50)
        run.recorder.flush()
        filler = fill(small_tmpfs)

        run_until_failing(api, run.recorder, STORAGE)
        stats = run.recorder.stats()
        assert "full" in stats.write_error or "I/O" in stats.write_error
        assert stats.fault is not None
        assert "cannot be written" in stats.fault
        code, report = health(api)
        assert (code, report["status"]) == (200, "degraded")
        assert report["database"]["reachable"]
        assert any("(storage)" in problem for problem in report["problems"])
        live = api.ok(api.get(f"/sessions/{session_id}/live-statistics"))
        assert live["recorder"]["write_error_kind"] == STORAGE
        assert "(storage)" in live["recording_problem"]
        publisher = api.app.state.live
        wait_until(
            lambda: json.loads(publisher.status_text or "{}").get("recording") is not None,
            what="the live feed's status to name the recording problem",
        )

        ticks_until_disarmed(api)
        assert_paused_at_grace(api, stats.last_commit_s)
        # The run is paused; the database cannot hold that yet.
        wait_until(lambda: run.state.value == "paused", what="the monitor to pause the run")
        assert stored_state(api, session_id) == "running"

        # Space again: the buffered ticks, the events and the pause are all saved.
        filler.unlink()
        wait_until(lambda: stored_state(api, session_id) == "paused", what="the stored pause")
        wait_until(lambda: run.recorder.stats().write_error is None, what="the recorder back")
        run.recorder.flush()
        kinds = event_kinds(api, session_id)
        stalled = kinds.index("recording_stalled")  # (the eEMG recorder reports its own too)
        assert "recording_fault" in kinds[:stalled]
        assert "recording_outage" in kinds[stalled:]
        assert kinds[stalled + 1 : stalled + 3] == ["paused", "disarmed"]
        recorded = api.recording(session_id)
        assert len(recorded) == api.station.view.runtime.ring.written
        assert not np.isnan(recorded).any()
        # The eEMG recorder retries on its own schedule: health is ok once it is back too.
        wait_until(lambda: health(api)[1]["status"] == "ok", what="health ok with space again")

        # A clinician resumes; the disk fills again and the session is stopped: the answer
        # says the run finished although its end is not stored, and it is stored once it can.
        assert api.ok(api.post(f"/sessions/{session_id}/resume", Role.CLINICIAN))["state"] == (
            "running"
        )
        filler = fill(small_tmpfs)
        run_until_failing(api, run.recorder, STORAGE)
        response = api.post(f"/sessions/{session_id}/stop", Role.RESEARCHER)
        assert response.status_code == 503, response.text
        body = response.json()
        assert (body["state"], body["stored"], body["session_id"]) == (
            "finished", False, session_id
        )  # fmt: skip
        assert not api.station.view.runtime.supervisor.armed
        assert any("not stored yet" in problem for problem in health(api)[1]["problems"])
        filler.unlink()
        wait_until(lambda: stored_state(api, session_id) == "finished", what="the stored end")
        # The events of the end and the recorder's last words, saved with the end.
        events = api.ok(api.get(f"/sessions/{session_id}/events"))
        kinds = [e["kind"] for e in events]
        tail = events[kinds.index("resumed") + 1 :]
        assert [e["kind"] for e in tail] == [
            "recording_fault",  # the disk is full
            "fault",  # the stop while armed latches (shutdown)
            "stimulator_stopped",
            "runtime_stopped",
            "recording_fault",  # the ticks the stop could not save, counted
            "recording_fault",  # the eEMG recorder's two
            "recording_fault",
        ]
        assert "ticks unsaved" in tail[4]["message"]
        assert health(api)[1]["status"] == "ok"
        assert api.post(f"/sessions/{session_id}/stop", Role.RESEARCHER).status_code == 409


@pytest.mark.postgres
def test_a_stopped_postgresql_pauses_stimulation_and_a_fault_still_ends_the_session(
    own_postgres: TemporaryPostgres, tmp_path: Path
) -> None:
    with station(own_postgres.create_database("fes_outage"), tmp_path) as api:
        service: SessionService = api.app.state.sessions
        service.recorder_config = RecorderConfig(stop_timeout_s=1.0)  # a quick end in the outage
        session_id = api.armed_and_started(api.subject(), LONG_CONTROL)
        run = service._run
        api.station.run_virtual(max_ticks=50)
        run.recorder.flush()

        own_postgres.stop_server()
        run_until_failing(api, run.recorder, TRANSIENT)
        last_commit_s = run.recorder.stats().last_commit_s
        code, report = health(api)
        assert (code, report["status"]) == (503, "degraded")
        assert "the database is unreachable" in report["problems"]
        assert any("(transient)" in problem for problem in report["problems"])
        ticks_until_disarmed(api)
        assert_paused_at_grace(api, last_commit_s)

        own_postgres.start_server()
        wait_until(lambda: stored_state(api, session_id) == "paused", what="the stored pause")
        run.recorder.flush()
        kinds = event_kinds(api, session_id)
        assert "recording_outage" in kinds[kinds.index("recording_stalled") :]
        assert not np.isnan(api.recording(session_id)).any()

        # Re-armed, then the database goes again and the stimulator fails: the fault latches
        # and ends the session although nothing can be written; the end lands later.
        api.ok(api.post(f"/sessions/{session_id}/resume", Role.CLINICIAN))
        api.station.run_virtual(max_ticks=10)
        own_postgres.stop_server()
        stimulator_fails(api)
        wait_until(run.ended.is_set, what="the fault to end the run")
        assert run.end_state.value == "aborted"
        assert not run.stored
        with pytest.raises(EndNotStored, match="not stored yet"):
            service.stop(session_id, Actor(run.clinician.id, run.clinician.username))
        own_postgres.start_server()
        wait_until(lambda: stored_state(api, session_id) == "aborted", what="the stored end")
        session = api.ok(api.get(f"/sessions/{session_id}"))
        assert "stimulator_error" in session["end_reason"]
        assert "fault" in event_kinds(api, session_id)


def test_a_fault_ends_and_audits_the_session_with_the_recorder_dead(api: StationApi) -> None:
    session_id = api.armed_and_started(api.subject())
    api.station.run_virtual(max_ticks=20)
    run = api.app.state.sessions._run
    run.recorder.stop()  # its threads end: nothing reads the ring or writes any more
    assert not run.recorder.stats().running
    status, report = health(api)
    assert (status, report["status"]) == (200, "degraded")
    assert f"the recorder of session {session_id} stopped" in report["problems"][0]
    stimulator_fails(api)
    session = api.wait_for_end(session_id)
    assert session["state"] == "aborted"
    assert "stimulator_error" in session["end_reason"]
    runtime = api.station.view.runtime
    latest = runtime.ring.latest()
    assert latest is not None
    assert latest["fault"] > 0.0
    assert latest["armed"] == 0.0
    actions = [(e["action"], e["actor"]) for e in api.audit(session_id)]
    assert ("safety.fault", "system") in actions
    assert ("session.aborted", "system") in actions
    # The events the dead recorder held were saved with the end.
    faults = [e for e in api.ok(api.get(f"/sessions/{session_id}/events")) if e["kind"] == "fault"]
    assert [e["data"]["fault"] for e in faults] == ["stimulator_error"]


def test_the_grace_is_a_station_setting(tmp_path: Path) -> None:
    settings = settings_for(tmp_path, URL.create("sqlite", database=str(tmp_path / "s.db")))
    assert settings.recording_grace_s == DEFAULT_RECORDING_GRACE_S == 5.0
    with pytest.raises(ValidationError, match="recording_grace_s"):
        Settings(**{**settings.model_dump(), "recording_grace_s": 0.0})


def test_a_stall_before_the_protocol_started_pauses_the_armed_session(api: StationApi) -> None:
    session_id = api.session(api.subject(), LONG_CONTROL)
    assert api.ok(api.post(f"/sessions/{session_id}/arm", Role.CLINICIAN))["state"] == "armed"
    runtime = api.station.view.runtime
    unrecorded_since_s: list[float | None] = [runtime.clock.now_ns() / 1e9]
    runtime.watch_recording(lambda: unrecorded_since_s[0], DEFAULT_RECORDING_GRACE_S)
    ticks_until_disarmed(api)
    assert_paused_at_grace(api, unrecorded_since_s[0])  # type: ignore[arg-type]
    wait_until(lambda: stored_state(api, session_id) == "paused", what="the stored pause")

    # Recording again: resuming re-arms the session that had not started; then it starts.
    unrecorded_since_s[0] = None
    assert api.ok(api.post(f"/sessions/{session_id}/resume", Role.CLINICIAN))["state"] == "armed"
    assert api.ok(api.post(f"/sessions/{session_id}/start", Role.RESEARCHER))["state"] == (
        "running"
    )
    api.station.run_virtual(max_ticks=10)
    assert runtime.supervisor.armed
    api.ok(api.post(f"/sessions/{session_id}/stop", Role.RESEARCHER))
