"""The messages of the ``/api/v1/live`` WebSocket as models: their JSON Schemas are served by
``GET /api/v1/live/schema`` (OpenAPI has no WebSocket routes) and docs/live-stream.md explains
them. :mod:`server.services.live` builds the messages; the live tests validate what it sends
against these models, so that the description cannot drift from the stream."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from server.safety.supervisor import SupervisorState

LIVE_STREAM_DESCRIPTION = """\
**Live stream.** `GET /api/v1/live` upgraded to a WebSocket streams the station's session as it
runs: a `schema` message (the tick fields and the legends of every coded value), the last
`status`, then about every 0.1 s the new `ticks` (every 3rd tick, about 9.3 Hz), the new
`events` (at session time and UTC) and the `status` when it changed. Authenticate with an
`Authorization: Bearer <token>` header, the `token` query parameter or a first message
`{"token": "..."}`; a bad token closes with code 1008 and a short reason.
`GET /api/v1/live/schema` gives the JSON Schema of every message and the close codes."""
"""For the API's OpenAPI description (WebSocket routes are not part of OpenAPI)."""


class LiveMessage(BaseModel):
    """A message of the stream: every field is always present, no other field is sent."""

    model_config = ConfigDict(extra="forbid")


class LegendCode(LiveMessage):
    code: float | str = Field(description="the number recorded (or the text sent)")
    name: str
    meaning: str


class Legend(LiveMessage):
    columns: list[str] = Field(description="the tick fields holding these codes (none: text)")
    description: str
    codes: list[LegendCode]


class SchemaMessage(LiveMessage):
    """First on every connection: the names of the row values and the legends of the codes."""

    type: Literal["schema"]
    fields: list[str] = Field(
        description="names of a ticks row's values, in order: seq, then the tick record"
    )
    decimation: int = Field(description="every decimation-th tick is sent (by seq)", ge=1)
    period_s: float = Field(description="the control period Ta [s] between ticks", gt=0)
    legends: dict[str, Legend] = Field(
        description="code -> name and meaning of every coded field (phase, fault, ...)"
    )


class TicksMessage(LiveMessage):
    """New tick records of the session, oldest first (a poll's worth, about every 0.1 s)."""

    type: Literal["ticks"]
    session_id: int
    rows: list[list[float | None]] = Field(
        description="one row per sent tick, values in the schema's field order; a value that "
        "is not a finite number is null; row[0] is seq, the tick's row in the recording"
    )


class LiveEvent(LiveMessage):
    t_s: float = Field(description="session time [s]: since the session's runtime started")
    occurred_at: datetime = Field(description="UTC wall time (session start + t_s), ISO 8601")
    tick: int = Field(description="the tick at whose boundary it happened (-1: outside one)")
    kind: str = Field(description="what happened (armed, fault, limits_changed, ...)")
    message: str
    data: dict[str, Any]


class EventsMessage(LiveMessage):
    """Safety and runtime events of the session since the last one, in the order they happened."""

    type: Literal["events"]
    session_id: int
    events: list[LiveEvent] = Field(min_length=1)


class StatusMessage(LiveMessage):
    """Whenever one of its values changes (and the last one, after the schema, on connect)."""

    type: Literal["status"]
    session_id: int
    running: bool = Field(description="false: the runtime stopped; every tick was sent before")
    supervisor: SupervisorState
    phase: str | None = Field(description="the pipeline's phase (see legends.phase), null: none")
    recording: str | None = Field(description="what is not being stored; null while all is")


MESSAGES: dict[str, type[LiveMessage]] = {
    "schema": SchemaMessage,
    "ticks": TicksMessage,
    "events": EventsMessage,
    "status": StatusMessage,
}
"""Every message of the stream by its ``type``."""


class CloseCode(LiveMessage):
    code: int
    meaning: str


CLOSE_CODES = (
    CloseCode(code=1000, meaning="normal closure (the server shuts down, or the client closed)"),
    CloseCode(
        code=1008,
        meaning="policy violation: no token, a malformed, invalid or expired one, or a "
        "deactivated or deleted user; the reason says which (at most 123 bytes)",
    ),
    CloseCode(code=1011, meaning="this server has no station devices: nothing to stream"),
)


class LiveStreamSchema(BaseModel):
    """What ``GET /api/v1/live/schema`` answers: the stream's messages and close codes."""

    url: str = Field(description="the WebSocket's path")
    authentication: str
    messages: dict[str, dict[str, Any]] = Field(
        description="the JSON Schema of every message, by its type"
    )
    close_codes: list[CloseCode]


def live_stream_schema(path: str) -> LiveStreamSchema:
    """The description of the stream at ``path``."""
    return LiveStreamSchema(
        url=path,
        authentication="the access token as an 'Authorization: Bearer <token>' header, as the "
        '\'token\' query parameter, or as the first message {"token": "..."} (browsers cannot '
        "set headers on a WebSocket); checked without the database",
        messages={name: model.model_json_schema() for name, model in MESSAGES.items()},
        close_codes=list(CLOSE_CODES),
    )
