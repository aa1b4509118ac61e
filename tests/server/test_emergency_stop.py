"""The emergency stop that nothing can block, through a real uvicorn server on loopback.

The station runs on the virtual clock (the test runs its ticks, so they can be counted), the
API in a real uvicorn server on its own thread and event loop, so that requests really run
concurrently. Each fault is injected through the real part: PostgreSQL stopped (``pg_ctl
stop``), SQLite locked by another connection (``BEGIN EXCLUSIVE``), anyio's worker-thread
limiter exhausted on the server's loop, the recorder's reader thread crashed. In every case
the emergency stop answers 200, naming the session it ended, stimulation is latched off
before the next tick (the stimulator got the stop, no pulse is sent afterwards) and, once the
database is back, the stop is in the audit log with its actor, source and time. The heartbeat
and the live socket, which authenticate the same database-free way, work through the fault.
"""

from __future__ import annotations

import json
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from contextlib import AbstractContextManager, contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import anyio.to_thread
import httpx
import numpy as np
import pytest
from sqlalchemy.engine import URL
from websockets.sync.client import connect

from server.db.models import SessionState
from server.runtime.emg_ring import EmgRing
from server.runtime.ring_buffer import RingBuffer
from server.safety.supervisor import SupervisorState
from server.security import Role
from tests import budgets
from tests.server.database_faults import postgres_stopped, sqlite_locked
from tests.server.postgres import TemporaryPostgres
from tests.server.uvicorn_station import STATION, LiveStation, live_station
from tests.waiting import wait_until

ARMED_TICKS = 100
"""Ticks the session stimulates before the fault (its λ-range calibration ramps up)."""

AFTER_TICKS = 10
"""Ticks run after the emergency stop: none of them may send a pulse."""


# --- the faults ----------------------------------------------------------------------------------

Fault = Callable[[LiveStation], AbstractContextManager[None]]


def database_locked(live: LiveStation) -> AbstractContextManager[None]:
    """Another connection holds SQLite's write lock: every writer waits (busy timeout)."""
    assert live.url.database is not None
    return sqlite_locked(live.url.database)


@contextmanager
def worker_pool_saturated(live: LiveStation) -> Iterator[None]:
    """Every token of anyio's worker-thread limiter on the server's loop is borrowed: no sync
    endpoint or dependency runs until they are given back."""
    holders: list[object] = []

    async def borrow_all() -> anyio.CapacityLimiter:
        limiter = anyio.to_thread.current_default_thread_limiter()
        while limiter.available_tokens > 0:
            holder = object()
            await limiter.acquire_on_behalf_of(holder)
            holders.append(holder)
        return limiter

    async def give_back(limiter: anyio.CapacityLimiter) -> None:
        for holder in holders:
            limiter.release_on_behalf_of(holder)

    limiter = live.on_loop(borrow_all())
    # It is real: a sync endpoint (GET /auth/me, a sync dependency) does not get through.
    blocked: Future[httpx.Response] = Future()
    threading.Thread(
        target=lambda: blocked.set_result(
            live.api.http.get("/api/v1/auth/me", headers=live.api.headers(Role.VIEWER))
        ),
        daemon=True,
    ).start()
    try:
        yield
        assert not blocked.done(), "a sync endpoint ran although no worker thread was free"
    finally:
        live.on_loop(give_back(limiter))
    assert blocked.result(timeout=10.0).status_code == 200


class _CrashingRing:
    """The session's ring, but reading it raises: the recorder's reader thread dies on it."""

    def __init__(self, ring: RingBuffer | EmgRing) -> None:
        self.ring = ring

    def __getattr__(self, name: str) -> Any:
        return getattr(self.ring, name)

    def read(self, since: int, limit: int | None = None) -> Any:
        raise RuntimeError("injected: the recorder's reader thread dies here")


@contextmanager
def recorder_dead(live: LiveStation) -> Iterator[None]:
    """The session's recorder has crashed (its reader thread is gone)."""
    run = live.sessions._run
    assert run is not None
    run.recorder.ring = _CrashingRing(run.recorder.ring)  # type: ignore[assignment]
    wait_until(
        lambda: "recorder crashed" in (run.recorder.stats().fault or ""),
        what="the recorder to crash",
    )
    yield


@pytest.fixture(
    params=[
        pytest.param("postgres-stopped", marks=pytest.mark.postgres),
        "sqlite-locked",
        "worker-pool-saturated",
        "recorder-dead",
    ]
)
def faulted(
    request: pytest.FixtureRequest, tmp_path: Path
) -> Iterator[tuple[str, LiveStation, Fault]]:
    """A live station on the database the fault needs, and the fault."""
    name = request.param
    fault: Fault
    if name == "postgres-stopped":
        server: TemporaryPostgres = request.getfixturevalue("postgres_server")
        url = server.create_database(f"fes_estop_{uuid.uuid4().hex[:12]}")

        def fault(_live: LiveStation) -> AbstractContextManager[None]:
            return postgres_stopped(server)

    else:
        url = URL.create("sqlite", database=str(tmp_path / "fes.sqlite3"))
        fault = {
            "sqlite-locked": database_locked,
            "worker-pool-saturated": worker_pool_saturated,
            "recorder-dead": recorder_dead,
        }[name]
    with live_station(url, tmp_path / "data") as live:
        live.session_id = live.api.running_session()
        yield name, live, fault


# --- the tests -----------------------------------------------------------------------------------


def _sent_after(live: LiveStation, first_tick: int) -> np.ndarray:
    """The armed flag and both sent currents of every tick from ``first_tick`` on."""
    ring = live.runtime.ring
    rows = ring.read(first_tick).rows
    columns = [ring.column(name) for name in ("armed", "stim_current_mA1", "stim_current_mA2")]
    return rows[:, columns]


def test_an_emergency_stop_latches_stimulation_off_whatever_else_fails(
    faulted: tuple[str, LiveStation, Fault],
) -> None:
    name, live, fault = faulted
    runtime, spy = live.runtime, live.wiring.stimulator
    assert spy is not None
    live.station.run_virtual(max_ticks=ARMED_TICKS)
    assert runtime.supervisor.armed
    before = _sent_after(live, 0)
    assert before[-1, 0] == 1.0  # armed at the last tick …
    assert before[:, 1:].max() > 0.0  # … and stimulating
    # The session's route for some faults, the station's (no session id) for the others.
    path = (
        "/station/emergency-stop"
        if name in ("sqlite-locked", "recorder-dead")
        else f"/sessions/{live.session_id}/emergency-stop"
    )
    with fault(live):
        # The heartbeat and the live view authenticate without the database, too.
        beat = live.api.ok(live.api.post(f"/sessions/{live.session_id}/heartbeat", Role.CLINICIAN))
        assert (beat["session_id"], beat["state"]) == (live.session_id, "running")
        socket_url = f"ws://127.0.0.1:{live.port}/api/v1/live?token={live.api.tokens[Role.VIEWER]}"
        with connect(socket_url, open_timeout=10.0) as socket:
            assert json.loads(socket.recv(timeout=10.0))["type"] == "schema"
        # A bad token is refused the same way: no database, no worker thread.
        forged = live.api.http.post(
            "/api/v1/station/emergency-stop", headers={"Authorization": "Bearer not-a-jwt"}
        )
        assert forged.status_code == 401
        assert runtime.supervisor.armed
        calls, stop_tick = len(spy.calls), runtime.ticks
        pressed_at = datetime.now(UTC)
        reply = live.api.ok(live.api.post(path, Role.VIEWER))
        assert reply == {
            "stopped": True,
            "station_id": STATION,
            "session_id": live.session_id,
            "state": "faulted",
            "detail": f"stimulation latched off; session {live.session_id} ends aborted",
        }
        # Latched before the next tick: the stimulator got the stop, nothing is sent after it.
        assert runtime.supervisor.state is SupervisorState.FAULTED
        assert spy.calls[calls:].count("emergency_stop") >= 1
        assert runtime.run_ticks(AFTER_TICKS) == AFTER_TICKS
        assert "update" not in spy.calls[calls:]
        after = _sent_after(live, stop_tick)
        assert after.shape == (AFTER_TICKS, 3)
        assert not after.any()
        healed_at = datetime.now(UTC)
    # Once the database is back, the stop is audited: who, from where, when it happened.
    wait_until(lambda: live.audit("emergency_stop") != [], what="the emergency stop's audit entry")
    [entry] = live.audit("emergency_stop")
    assert (entry["actor"], entry["target"]) == ("view", f"session:{live.session_id}")
    assert entry["after"]["source"] == f"POST {path}"
    assert entry["after"]["session_id"] == live.session_id
    at = entry["at"]  # SQLite gives it back naive (it was stored in UTC), PostgreSQL aware
    assert pressed_at <= (at.replace(tzinfo=UTC) if at.tzinfo is None else at) <= healed_at
    wait_until(
        lambda: live.session_state() is SessionState.ABORTED, what="the session to end aborted"
    )


@pytest.mark.timing
def test_an_emergency_stop_answers_within_its_budget_whatever_else_fails(
    faulted: tuple[str, LiveStation, Fault],
) -> None:
    name, live, fault = faulted
    live.station.run_virtual(max_ticks=ARMED_TICKS)
    with fault(live):
        replies_s = []
        for _ in range(3):  # the first ends the session, the next ones find none running
            start = time.perf_counter()
            reply = live.api.post("/station/emergency-stop", Role.VIEWER)
            replies_s.append(time.perf_counter() - start)
            assert reply.status_code == 200, reply.text
    print(f"{name}: emergency stop replies {[f'{s * 1e3:.1f} ms' for s in replies_s]}")
    assert max(replies_s) < budgets.EMERGENCY_STOP_REPLY_S
