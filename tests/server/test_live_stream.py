"""The live stream through a real uvicorn server on loopback and a real WebSocket client.

Authentication in every accepted way, every kind of bad token closing with 1008 and a short
reason, every message of a wall-clock session valid against its published JSON Schema, event
times as session time and UTC (never the runtime's monotonic clock), and one set of legends in
the stream, the CSV sidecar and the HDF5 attributes that covers every code the recording holds.
"""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from typing import Any

import h5py
import numpy as np
import pytest
from sqlalchemy.engine import URL
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect
from websockets.sync.connection import Connection

from server.api.live_messages import MESSAGES, SchemaMessage
from server.api.routes import live as live_route
from server.code_legends import LEGENDS, legends_document
from server.db import repository
from server.db.models import SessionState
from server.security import Role, create_access_token
from server.services import users as user_service
from server.services.live import FIELDS
from tests.server.api_settings import PASSWORD, SECRET_KEY
from tests.server.uvicorn_station import LiveStation, live_station
from tests.waiting import wait_until

DEACTIVATED = "gone"
RECEIVE_S = 10.0
"""Bound on waiting for one message or the close (the stream sends about every 0.1 s)."""


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveStation]:
    """A wall-clock station (its runtime's clock is the monotonic one) and a deactivated user."""
    directory = tmp_path_factory.mktemp("live")
    url = URL.create("sqlite", database=str(directory / "fes.sqlite3"))
    with live_station(url, directory / "data", virtual=False) as station:
        factory = station.app.state.session_factory
        with factory.begin() as db:
            user = user_service.create_user(
                db, username=DEACTIVATED, password=PASSWORD, role=Role.VIEWER, actor=None
            )
            repository.deactivate_user(db, user, actor=repository.get_user(db, "clin"))
        station.app.state.users.reload()
        yield station


def _url(live: LiveStation, query: str = "") -> str:
    return f"ws://127.0.0.1:{live.port}/api/v1/live{query}"


def _token(username: str, *, issued: datetime | None = None) -> str:
    return create_access_token(
        username, Role.VIEWER, secret_key=SECRET_KEY, lifetime=timedelta(hours=1), now=issued
    )


def _bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def _message(socket: Connection) -> dict[str, Any]:
    message = json.loads(socket.recv(timeout=RECEIVE_S))
    MESSAGES[message["type"]].model_validate(message)  # exactly as published
    assert isinstance(message, dict)
    return message


@pytest.mark.parametrize("way", ["header", "query", "first message"])
def test_the_token_is_accepted_as_a_bearer_header_a_query_or_the_first_message(
    live: LiveStation, way: str
) -> None:
    token = live.api.tokens[Role.VIEWER]
    query = f"?token={token}" if way == "query" else ""
    headers = _bearer(token) if way == "header" else None
    with connect(_url(live, query), additional_headers=headers, open_timeout=RECEIVE_S) as socket:
        if way == "first message":
            socket.send(json.dumps({"token": token}))
        schema = SchemaMessage.model_validate(_message(socket))
    assert schema.fields == list(FIELDS)
    assert (schema.decimation, schema.period_s) == (3, 0.036)
    assert schema.model_dump()["legends"] == legends_document()


TWO_HOURS_AGO = datetime.now(UTC) - timedelta(hours=2)
BAD_TOKENS = {
    "missing": ("", {}, None, "send the token first"),
    "not text": ("", {}, b"\x00\x01", "first message must be"),
    "no token field": ("", {}, json.dumps({"tok": 1}), "first message must be"),
    "malformed header": (
        "",
        {"Authorization": "Basic dmlldzpwdw=="},
        None,
        "malformed Authorization",
    ),
    "empty bearer": ("", {"Authorization": "Bearer "}, None, "malformed Authorization"),
    "not a token": ("", {"Authorization": "Bearer not-a-jwt"}, None, "invalid access token"),
    "long garbage": ("", {"Authorization": "Bearer " + "é" * 3000}, None, "invalid access token"),
    "forged": ("", _bearer(f"{_token('view')[:-4]}AAAA"), None, "invalid access token"),
    "expired": ("", _bearer(_token("view", issued=TWO_HOURS_AGO)), None, "expired"),
    "deactivated user": ("", _bearer(_token(DEACTIVATED)), None, "deactivated"),
    "bad query token": ("?token=nope", {}, None, "invalid access token"),
    "expired query token": (f"?token={_token('view', issued=TWO_HOURS_AGO)}", {}, None, "expired"),
    "deleted user": ("", _bearer(_token("nobody")), None, "no longer exists"),
}


@pytest.mark.parametrize("case", list(BAD_TOKENS))
def test_a_bad_token_closes_with_1008_and_a_short_reason(
    live: LiveStation, case: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    query, headers, first, reason = BAD_TOKENS[case]
    monkeypatch.setattr(live_route, "TOKEN_TIMEOUT_S", 0.3)  # "missing": nothing is sent
    with connect(_url(live, query), additional_headers=headers, open_timeout=RECEIVE_S) as socket:
        if first is not None:
            socket.send(first)
        with pytest.raises(ConnectionClosed) as closed:
            socket.recv(timeout=RECEIVE_S)
    frame = closed.value.rcvd
    assert frame is not None, "closed without a close frame (a protocol error)"
    assert frame.code == 1008
    assert reason in frame.reason
    assert 0 < len(frame.reason.encode("utf-8")) <= live_route.CLOSE_REASON_BYTES


def test_the_schema_endpoint_publishes_every_message_and_close_code(live: LiveStation) -> None:
    described = live.api.ok(live.api.get("/live/schema"))
    assert set(described["messages"]) == {"schema", "ticks", "events", "status"}
    assert described["messages"]["events"] == MESSAGES["events"].model_json_schema()
    assert [entry["code"] for entry in described["close_codes"]] == [1000, 1008, 1011]
    openapi = live.api.ok(live.api.http.get("/openapi.json"))
    assert "/api/v1/live/schema" in openapi["paths"]
    assert "Authorization: Bearer" in openapi["info"]["description"]


def _stream_until_stopped(socket: Connection, session_id: int) -> list[dict[str, Any]]:
    """Every message of session ``session_id`` until the status says its runtime stopped."""
    messages = []
    while True:
        message = _message(socket)
        if message.get("session_id") == session_id or message["type"] == "schema":
            messages.append(message)
        stopped = message["type"] == "status" and not message["running"]
        if stopped and message["session_id"] == session_id:
            return messages


def test_a_session_streams_its_events_at_session_time_and_exports_one_set_of_legends(
    live: LiveStation,
) -> None:
    headers = _bearer(live.api.tokens[Role.VIEWER])
    before = datetime.now(UTC)
    with connect(_url(live), additional_headers=headers, open_timeout=RECEIVE_S) as socket:
        schema = _message(socket)
        session_id = live.session_id = live.api.running_session()
        wait_until(lambda: live.runtime.ticks > 40, what="40 ticks of the session")
        live.api.ok(live.api.post(f"/sessions/{session_id}/emergency-stop", Role.VIEWER))
        messages = _stream_until_stopped(socket, session_id)
    wait_until(lambda: live.session_state() is SessionState.ABORTED, what="the stored end")
    run = live.sessions._run
    assert run is not None
    assert run.session_id == session_id
    origin = run.session_clock.utc_origin
    session = live.api.ok(live.api.get(f"/sessions/{session_id}"))
    assert before <= origin <= datetime.fromisoformat(session["armed_at"])

    # Events: session time since the runtime began, UTC = that start + session time.
    streamed = [event for m in messages if m["type"] == "events" for event in m["events"]]
    assert {"runtime_started", "armed", "fault", "runtime_stopped"} <= {e["kind"] for e in streamed}
    saved = live.api.ok(live.api.get(f"/sessions/{session_id}/events"))
    assert {"armed", "fault"} <= {event["kind"] for event in saved}
    ticks = live.runtime.ticks
    for event in [*streamed, *saved]:
        assert 0.0 <= event["t_s"] <= (ticks + 40) * 0.036, event  # not the monotonic clock
        occurred = datetime.fromisoformat(event["occurred_at"])
        assert abs(occurred - timedelta(seconds=event["t_s"]) - origin) < timedelta(
            microseconds=10
        ), event
    [stop] = [event for event in saved if event["kind"] == "fault"]
    assert stop["data"]["fault"] == "emergency_stop"
    assert [e["t_s"] for e in streamed if e["kind"] == "fault"] == [stop["t_s"]]
    # An event at a tick boundary is at that tick's wake-up, on the session's time axis.
    [armed] = [event for event in streamed if event["kind"] == "armed"]
    ring = live.runtime.ring
    wake_s = ring.read(0).rows[armed["tick"], ring.column("wake_s")]
    session_wake_s = run.session_clock.session_time_s(float(wake_s))
    assert session_wake_s <= armed["t_s"] <= session_wake_s + 0.036

    # One set of legends: the stream's schema, the CSV sidecar, the HDF5 attributes.
    csv_zip = live.api.get(f"/sessions/{session_id}/export?format=csv")
    assert csv_zip.status_code == 200, csv_zip.text
    with zipfile.ZipFile(io.BytesIO(csv_zip.content)) as bundle:
        sidecar = json.loads(bundle.read(f"session-{session_id}.json"))
    h5 = live.api.get(f"/sessions/{session_id}/export?format=h5")
    assert h5.status_code == 200, h5.text
    with h5py.File(io.BytesIO(h5.content), "r") as handle:
        h5_legends = json.loads(handle.attrs["legends"])
        columns = {name: handle["ticks"][name][()] for name in handle["ticks"].attrs["columns"]}
        per_column = {
            name: (
                dataset.attrs["legend"],
                list(dataset.attrs["codes"]),
                [str(n) for n in dataset.attrs["code_names"]],
            )
            for name, dataset in handle["ticks"].items()
            if "legend" in dataset.attrs
        }
        h5_events = handle["events"][()]
    assert schema["legends"] == sidecar["legends"] == h5_legends == legends_document()
    in_order = sorted(saved, key=lambda event: (event["t_s"], event["id"]))
    expected = [datetime.fromisoformat(event["occurred_at"]) for event in in_order]
    assert [datetime.fromisoformat(e["occurred_at"]) for e in sidecar["events"]] == expected
    assert [datetime.fromisoformat(row["occurred_at"].decode()) for row in h5_events] == expected
    coded = {column for legend in LEGENDS.values() for column in legend.columns}
    assert set(per_column) == coded
    for column in coded:
        name, codes, names = per_column[column]
        legend = sidecar["legends"][name]
        assert codes == [entry["code"] for entry in legend["codes"]]
        assert names == [entry["name"] for entry in legend["codes"]]
        recorded = columns[column][np.isfinite(columns[column])]
        assert set(recorded.tolist()) <= set(codes), column  # every code that occurs is named
    assert 13.0 in columns["fault"]  # the emergency stop's code is recorded, and named
    assert sidecar["legends"]["fault"]["codes"][13]["name"] == "emergency_stop"


def test_legend_meanings_are_given_for_every_code() -> None:
    for legend in LEGENDS.values():
        assert len({entry.code for entry in legend.codes}) == len(legend.codes)
        assert all(entry.name and entry.meaning for entry in legend.codes)
    assert [entry.code for entry in LEGENDS["linearizer_case"].codes][:2] == [-1.0, 0.0]


pytestmark = pytest.mark.timeout(180)
