"""Script a whole closed-loop session on an FES station through its REST API.

What a researcher does, in order, each step one or two requests:

1. log in (``POST /api/v1/auth/token``, an OAuth2 password form) for a bearer token;
2. register the subject under its pseudonymous code, or reuse it;
3. save the set-up (the clinician's limits of both stimulation channels), or reuse the active
   one if it has the same limits;
4. reuse the subject's active model identification, or save one from ``--model`` (a parameter
   file, the form ``fes-station simulate --params`` reads);
5. store the reference profile (steps of θ_ref), or reuse its newest version if unchanged;
6. create a session whose protocol calibrates both muscles' λ-ranges, tunes their λ-gains,
   then plays the stored profile under angle control (``{"profile": name, "version": n}``);
7. arm (a clinician's action) and start it, sending a heartbeat so that stimulation latches
   off if this script dies;
8. follow ``/api/v1/live`` (the token as an ``Authorization: Bearer`` header), printing the
   session's events and a progress line about once a second, until the session ends;
9. download the recording (``GET /api/v1/sessions/{id}/export``) into the output directory.

Against a station with simulated devices (``make serve``) and a clinician account::

    .venv/bin/fes-station users create --username ana --role clinician --password-stdin
    export FES_PASSWORD='…'
    .venv/bin/python examples/scripted_session.py --username ana --subject P-0001 \\
        --model examples/simulated-subject-model.json --out out/scripted

The password comes from ``$FES_PASSWORD`` or, if that is unset, a prompt; never from the
command line, where other users of the machine could read it. A refused request ends the script
with the server's ``detail`` and exit status 1; the session, if one was created, is stopped.
It needs only ``httpx`` and ``websockets`` (both in the station's environment).
"""

from __future__ import annotations

import argparse
import getpass
import json
import os
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

import httpx
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

PASSWORD_VARIABLE = "FES_PASSWORD"

CHANNEL_LIMITS = [
    {
        "channel": channel,
        "muscle": muscle,
        "max_current_mA": 25.0,
        "max_pulse_width_us": 500.0,
        "max_charge_nC": 10000.0,
        "max_current_slew_mA_per_pulse": 5.0,
        "max_pulse_width_slew_us_per_pulse": 50.0,
    }
    for channel, muscle in ((1, "anterior_deltoid"), (2, "posterior_deltoid"))
]
"""The clinician's limits: channel 1 stimulates muscle 1 (adduction), channel 2 muscle 2."""

PROGRESS_EVERY_S = 1.0
"""Session time between two progress lines."""

END_TIMEOUT_S = 30.0
"""How long to wait for the server to store a session's end after the stream reports it."""


class Refused(Exception):
    """The station refused a request (``status``: its HTTP status) or cannot be reached
    (``status`` None); the message says which request and why."""

    def __init__(self, message: str, status: int | None = None) -> None:
        super().__init__(message)
        self.status = status


def detail_of(response: httpx.Response) -> str:
    """The server's reason for refusing ``response``: its ``detail``, one line per field for a
    validation error (422)."""
    try:
        detail = response.json()["detail"]
    except (ValueError, KeyError, TypeError):
        return response.text or response.reason_phrase
    if isinstance(detail, list):  # [{"loc": [...], "msg": ...}, ...]
        return "; ".join(
            ".".join(str(part) for part in issue["loc"]) + ": " + issue["msg"] for issue in detail
        )
    return str(detail)


class Station:
    """The station's REST API at ``base_url`` (e.g. ``http://127.0.0.1:8000``), logged in."""

    def __init__(self, base_url: str, username: str, password: str) -> None:
        self.base_url = base_url.rstrip("/")
        self.http = httpx.Client(base_url=f"{self.base_url}/api/v1", timeout=30.0)
        login = self.call("POST", "/auth/token", data={"username": username, "password": password})
        self.token: str = login["access_token"]
        self.http.headers["Authorization"] = f"Bearer {self.token}"

    def send(self, method: str, path: str, **request: Any) -> httpx.Response:
        """The answer to one request; a 4xx or 5xx raises :class:`Refused` with its detail."""
        try:
            response = self.http.request(method, path, **request)
        except httpx.TransportError as error:
            raise Refused(f"{method} {self.base_url}/api/v1{path}: {error}") from None
        if response.is_error:
            raise Refused(
                f"{method} /api/v1{path}: {response.status_code} {detail_of(response)}",
                response.status_code,
            )
        return response

    def call(self, method: str, path: str, **request: Any) -> Any:
        """The JSON answer to one request."""
        return self.send(method, path, **request).json()

    def find(self, path: str) -> Any | None:
        """The JSON at ``path``, or None if there is none (404)."""
        try:
            return self.call("GET", path)
        except Refused as refusal:
            if refusal.status == 404:
                return None
            raise

    def close(self) -> None:
        self.http.close()


# -- steps 2-5: what the session needs, saved once and reused after ------------------------------


def subject(station: Station, code: str) -> None:
    if station.find(f"/subjects/{code}") is None:
        station.call("POST", "/subjects", json={"code": code})
        print(f"subject {code}: registered")
    else:
        print(f"subject {code}: already registered")


def setup(station: Station, code: str) -> int:
    active = station.find(f"/subjects/{code}/setups/active")
    if active is not None and active["channel_limits"] == CHANNEL_LIMITS:
        print(f"set-up v{active['version']}: reused (same limits)")
        return int(active["version"])
    saved = station.call(
        "POST", f"/subjects/{code}/setups", json={"channel_limits": CHANNEL_LIMITS}
    )
    print(f"set-up v{saved['version']}: saved")
    return int(saved["version"])


def identification(station: Station, code: str, model: Path | None) -> int:
    active = station.find(f"/subjects/{code}/identifications/active")
    if active is not None:
        print(f"model identification v{active['version']}: reused")
        return int(active["version"])
    if model is None:
        raise Refused(f"subject {code} has no model identification: give one with --model FILE")
    body = {
        "parameters": json.loads(model.read_text()),
        "provenance": {"method": "file", "notes": f"{model.name}, saved by scripted_session.py"},
    }
    saved = station.call("POST", f"/subjects/{code}/identifications", json=body)
    print(f"model identification v{saved['version']}: saved from {model}")
    return int(saved["version"])


def profile(station: Station, name: str, code: str, levels: list[float], step_s: float) -> int:
    """The version of profile ``name`` that is these steps (checked against the subject's safe
    range when saved)."""
    steps = {"shape": "steps", "levels_rad": levels, "step_duration_s": step_s}
    newest = station.find(f"/reference-profiles/{name}")
    if newest is not None and newest["signals"].get("theta_ref") == steps:
        print(f"reference profile {name} v{newest['version']}: reused")
        return int(newest["version"])
    body = {"name": name, "definition": steps, "subject_code": code}
    saved = station.call("POST", "/reference-profiles", json=body)
    print(f"reference profile {name} v{saved['version']}: saved")
    return int(saved["version"])


def default_protocol(name: str, version: int, duration_s: float) -> dict[str, Any]:
    """λ-range calibration and λ-gain tuning of both muscles (each phase ends when its
    procedure reports done), then the stored profile under angle control, then rest."""
    return {
        "phases": [
            {"kind": "lambda_range_calibration", "timeout_s": 60.0},
            {"kind": "lambda_gain_tuning", "timeout_s": 60.0},
            {"kind": "rest", "duration_s": 1.0},
            {
                "kind": "angle_control",
                "duration_s": duration_s,
                "Tcc_d": 0.05,
                "reference": {"profile": name, "version": version},
            },
            {"kind": "rest", "duration_s": 1.0},
        ]
    }


# -- steps 7-8: run the session and follow it ----------------------------------------------------


@contextmanager
def live_stream(station: Station) -> Iterator[ClientConnection]:
    """``/api/v1/live``, authenticated by the bearer header (docs/live-stream.md)."""
    url = "ws" + station.base_url.removeprefix("http") + "/api/v1/live"
    try:
        socket = connect(url, additional_headers={"Authorization": f"Bearer {station.token}"})
    except (OSError, ConnectionClosed) as error:
        raise Refused(f"cannot follow {url}: {error}") from None
    with socket:
        yield socket


def receive(socket: ClientConnection, timeout_s: float | None = None) -> dict[str, Any] | None:
    """The stream's next message, None if none came within ``timeout_s``."""
    try:
        return json.loads(socket.recv(timeout=timeout_s))
    except TimeoutError:
        return None
    except ConnectionClosed as closed:  # e.g. 1008: the token expired
        raise Refused(f"the live stream closed: {closed}") from None


class Progress:
    """Prints the session's events as they come and a line of its signals once a second."""

    def __init__(self, schema: dict[str, Any]) -> None:
        self.column = {name: i for i, name in enumerate(schema["fields"])}
        self.period_s: float = schema["period_s"]
        phases = schema["legends"]["phase"]["codes"]
        self.phase_name = {code["code"]: code["name"] for code in phases}
        self.next_print_s = 0.0

    def ticks(self, rows: list[list[float | None]]) -> None:
        for row in rows:
            t_s = self.value(row, "tick") * self.period_s
            if t_s < self.next_print_s:
                continue
            self.next_print_s = t_s + PROGRESS_EVERY_S
            print(
                f"  {t_s:6.1f} s  {self.phase_name.get(row[self.column['phase']], '?'):<25}"
                f"θ {self.value(row, 'theta'):+.3f} rad  θ_ref {self.value(row, 'theta_ref'):+.3f}"
                f" rad  pulse widths {self.value(row, 'stim_pulse_width_us1'):3.0f}/"
                f"{self.value(row, 'stim_pulse_width_us2'):3.0f} µs",
                flush=True,
            )

    def value(self, row: list[float | None], name: str) -> float:
        value = row[self.column[name]]
        return float("nan") if value is None else value

    @staticmethod
    def events(events: list[dict[str, Any]]) -> None:
        for event in events:
            print(f"  {event['t_s']:6.1f} s  [{event['kind']}] {event['message']}", flush=True)


def heartbeat(station: Station, session_id: int) -> None:
    """Tell the station this script is alive. A 409 says the session is not armed now (a
    clinician paused it, or it has just ended): the stream will say which, so go on."""
    try:
        station.send("POST", f"/sessions/{session_id}/heartbeat")
    except Refused as refusal:
        if refusal.status != 409:
            raise


def run(
    station: Station, session_id: int, socket: ClientConnection, heartbeat_timeout_s: float
) -> None:
    """Arm and start the session, then print what the stream says until its runtime stops,
    sending a heartbeat three times per timeout meanwhile."""
    schema = receive(socket)  # the first message describes the others
    if schema is None or schema["type"] != "schema":
        raise Refused(f"the live stream began with {schema!r}, not its schema")
    progress = Progress(schema)
    print(f"session {session_id}: arming")
    station.call("POST", f"/sessions/{session_id}/arm")
    station.call("POST", f"/sessions/{session_id}/start")
    print(f"session {session_id}: running")
    heartbeat_every_s = heartbeat_timeout_s / 3.0
    last_heartbeat = time.monotonic()
    while True:
        if time.monotonic() - last_heartbeat >= heartbeat_every_s:
            heartbeat(station, session_id)
            last_heartbeat = time.monotonic()
        message = receive(socket, heartbeat_every_s)
        if message is None or message.get("session_id") != session_id:
            continue  # nothing new, or the last status of an earlier session
        if message["type"] == "ticks":
            progress.ticks(message["rows"])
        elif message["type"] == "events":
            progress.events(message["events"])
        elif message["type"] == "status" and not message["running"]:
            return


def ended(station: Station, session_id: int) -> dict[str, Any]:
    """The session once the server has stored its end."""
    deadline = time.monotonic() + END_TIMEOUT_S
    while time.monotonic() < deadline:
        session = station.call("GET", f"/sessions/{session_id}")
        if session["ended_at"] is not None:
            return session
        time.sleep(0.2)
    raise Refused(f"session {session_id} did not end within {END_TIMEOUT_S:g} s of its runtime")


def download(station: Station, session_id: int, fmt: str, out: Path) -> Path:
    """The session's export (``fmt``: csv, h5, edf, bdf) saved in ``out``, under the server's
    file name."""
    response = station.send("GET", f"/sessions/{session_id}/export", params={"format": fmt})
    disposition = response.headers.get("content-disposition", "")
    name = disposition.partition('filename="')[2].rstrip('"') or f"session-{session_id}.{fmt}"
    out.mkdir(parents=True, exist_ok=True)
    path = out / Path(name).name
    path.write_bytes(response.content)
    return path


# -- the command ---------------------------------------------------------------------------------


def levels_list(text: str) -> list[float]:
    try:
        return [float(level) for level in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"not a comma-separated list of angles: {text!r}"
        ) from None


def parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description="Run one scripted closed-loop session on an FES station: subject, set-up, "
        "model, stored reference profile, calibration, angle control, export.",
        epilog=f"The password is read from ${PASSWORD_VARIABLE}, else asked for.",
    )
    parser.add_argument("--url", default="http://127.0.0.1:8000", help="the station's address")
    parser.add_argument("--username", required=True, help="a clinician's account (arming)")
    parser.add_argument("--subject", required=True, help="the subject's pseudonymous code")
    parser.add_argument(
        "--model", type=Path, help="parameter file (JSON) to save if the subject has no model"
    )
    parser.add_argument("--profile", default="scripted-steps", help="the profile's name")
    parser.add_argument(
        "--levels",
        type=levels_list,
        default=[0.0, 0.1, 0.0, -0.1, 0.0],
        help="θ_ref levels in rad, comma-separated (default 0,0.1,0,-0.1,0)",
    )
    parser.add_argument("--step-s", type=float, default=3.0, help="seconds per level (3)")
    parser.add_argument(
        "--protocol",
        type=Path,
        help="a protocol (JSON) instead of the default; it may name the stored profile",
    )
    parser.add_argument(
        "--heartbeat-timeout",
        type=float,
        default=3.0,
        help="seconds without a heartbeat from this script before stimulation latches off (3)",
    )
    parser.add_argument("--format", default="csv", choices=["csv", "h5", "edf", "bdf"])
    parser.add_argument("--out", type=Path, default=Path("out/scripted"), help="output directory")
    return parser


def scripted_session(args: argparse.Namespace, password: str) -> tuple[dict[str, Any], Path]:
    """Steps 1-9 of the module docstring: the ended session and its downloaded export."""
    station = Station(args.url, args.username, password)
    try:
        subject(station, args.subject)
        setup(station, args.subject)
        identification(station, args.subject, args.model)
        version = profile(station, args.profile, args.subject, args.levels, args.step_s)
        if args.protocol is not None:
            protocol = json.loads(args.protocol.read_text())
        else:
            protocol = default_protocol(args.profile, version, len(args.levels) * args.step_s)
        body = {
            "subject_code": args.subject,
            "protocol": protocol,
            "heartbeat_timeout_s": args.heartbeat_timeout,
        }
        session_id = station.call("POST", "/sessions", json=body)["id"]
        print(f"session {session_id}: created")
        try:
            with live_stream(station) as socket:
                run(station, session_id, socket, args.heartbeat_timeout)
        except (Refused, KeyboardInterrupt):
            # Whatever went wrong, the session must not go on without this script, nor stay
            # open: a station runs one session at a time.
            with suppress(Refused):
                station.send("POST", f"/sessions/{session_id}/stop")
            raise
        session = ended(station, session_id)
        print(f"session {session_id}: {session['state']} ({session['end_reason']})")
        # A session that ended on a fault is exported too: its recording says why.
        return session, download(station, session_id, args.format, args.out)
    finally:
        station.close()


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    password = os.environ.get(PASSWORD_VARIABLE) or getpass.getpass(f"{args.username}'s password: ")
    started = time.monotonic()
    try:
        session, export = scripted_session(args, password)
    except Refused as refusal:
        print(f"error: {refusal}", file=sys.stderr)
        return 1
    except (OSError, json.JSONDecodeError) as error:  # a --model or --protocol file, or --out
        print(f"error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted (a session it had created is stopped)", file=sys.stderr)
        return 130
    print(f"export: {export} ({time.monotonic() - started:.1f} s in all)")
    return 0 if session["state"] == "finished" else 1


if __name__ == "__main__":
    sys.exit(main())
