"""Bounded requests through the real app: JSON depth and length limits, the CSV upload cap, the
audit log's digests of large documents and strict numbers, on SQLite and on PostgreSQL (the
``api`` fixture); the body-size limit against a real uvicorn server on loopback, where a body
can arrive in chunks without a length."""

from __future__ import annotations

import hashlib
import json
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import httpx2
import pytest
from pydantic import ValidationError
from sqlalchemy.engine import URL

from server.api import create_app
from server.api.request_limits import MAX_BODY_DEPTH, MAX_JSON_ITEMS
from server.audit_documents import INLINE_AUDIT_BYTES, canonical_json
from server.security import Role
from server.services import profiles
from server.services import users as user_service
from server.services.validation import MAX_JSON_DEPTH
from server.settings import Settings
from tests.server.api_settings import PASSWORD, settings_for
from tests.server.loopback import served_on_loopback
from tests.server.station_api import StationApi, limits

CALIBRATION = {"muscle": "anterior_deltoid", "values": {"lambda_base": 0.02, "lambda_max": 0.9}}
STEPS = {"shape": "steps", "levels_rad": [0.0, 0.1], "step_duration_s": 0.36}


def _nested(depth: int) -> Any:
    """``depth`` arrays, one inside the other, around a number."""
    document: Any = 1
    for _ in range(depth):
        document = [document]
    return document


def _csv(rows: int) -> str:
    """A θ_ref table of ``rows`` samples at the station's Ta."""
    return "t,theta_ref\n" + "".join(f"{k * 0.036:.3f},0.01\n" for k in range(rows))


def _refused_fields(response: httpx2.Response) -> list[list[Any]]:
    assert response.status_code == 422, response.text
    return [error["loc"] for error in response.json()["detail"]]


def _audited(api: StationApi, target: str) -> list[dict[str, Any]]:
    return api.ok(api.get("/audit", Role.RESEARCHER, params={"target": target}))


# --- JSON depth and length -----------------------------------------------------------------------


@pytest.mark.parametrize("depth", [MAX_BODY_DEPTH + 1, 100_000])
def test_a_body_nested_too_deep_is_a_422_naming_the_limit(api: StationApi, depth: int) -> None:
    # 100 000 levels would be a RecursionError in the parser (and in the client's encoder).
    text = '{"code": ' + "[" * depth + "1" + "]" * depth + "}"
    headers = {**api.auth(Role.CLINICIAN), "Content-Type": "application/json"}
    response = api.client.post("/api/v1/subjects", content=text, headers=headers)
    assert response.status_code == 422, response.text
    [error] = response.json()["detail"]
    assert error["type"] == "json_too_deep"
    assert error["loc"] == ["body"]
    assert f"limit is {MAX_BODY_DEPTH}" in error["msg"]


def test_a_stored_document_nested_too_deep_is_a_422_naming_its_field(api: StationApi) -> None:
    code = api.subject()
    body = {**CALIBRATION, "raw_data": {"trace": _nested(MAX_JSON_DEPTH)}}
    response = api.post(f"/subjects/{code}/calibrations", Role.CLINICIAN, body)
    assert _refused_fields(response) == [["body", "raw_data"]]
    assert f"deeper than {MAX_JSON_DEPTH} levels" in response.json()["detail"][0]["msg"]
    body["raw_data"] = {"trace": _nested(MAX_JSON_DEPTH - 1)}
    api.ok(api.post(f"/subjects/{code}/calibrations", Role.CLINICIAN, body), 201)


def test_an_array_longer_than_the_limit_is_a_422_naming_it(api: StationApi) -> None:
    code = api.subject()
    samples = [0.5] * MAX_JSON_ITEMS
    body = {**CALIBRATION, "raw_data": {"samples": samples}}
    api.ok(api.post(f"/subjects/{code}/calibrations", Role.CLINICIAN, body), 201)
    body = {**CALIBRATION, "raw_data": {"samples": [*samples, 0.5]}}
    response = api.post(f"/subjects/{code}/calibrations", Role.CLINICIAN, body)
    assert response.status_code == 422, response.text
    [error] = response.json()["detail"]
    assert error["type"] == "json_too_long"
    assert f"holds {MAX_JSON_ITEMS + 1} items; the limit is {MAX_JSON_ITEMS}" in error["msg"]
    versions = api.ok(api.get(f"/subjects/{code}/calibrations/anterior_deltoid"))["versions"]
    assert len(versions) == 1


# --- the CSV upload ------------------------------------------------------------------------------


def test_a_csv_upload_with_too_many_rows_is_refused(api: StationApi) -> None:
    name = f"long-{uuid.uuid4().hex[:8]}"
    definition = {"shape": "csv", "csv": _csv(profiles.MAX_CSV_ROWS + 1)}
    response = api.post(
        "/reference-profiles", Role.RESEARCHER, {"name": name, "definition": definition}
    )
    assert _refused_fields(response) == [["body", "definition", "csv"]]
    assert f"at most {profiles.MAX_CSV_ROWS}" in response.json()["detail"][0]["msg"]
    assert api.get(f"/reference-profiles/{name}").status_code == 404


# --- the audit log -------------------------------------------------------------------------------


def test_the_audit_entry_of_a_large_profile_holds_its_digest_and_size(api: StationApi) -> None:
    name = f"upload-{uuid.uuid4().hex[:8]}"
    table = _csv(2000)  # about 26 kB
    body = {"name": name, "definition": {"shape": "csv", "csv": table}}
    saved = api.ok(api.post("/reference-profiles", Role.RESEARCHER, body), 201)
    [entry] = _audited(api, f"profile:{name}")
    stored = canonical_json(saved["parameters"])
    assert len(stored) > INLINE_AUDIT_BYTES
    assert entry["after"]["parameters"] == {
        "sha256": hashlib.sha256(stored).hexdigest(),
        "size_bytes": len(stored),
    }
    assert (entry["after"]["kind"], entry["after"]["version"]) == ("csv", 1)
    assert table.splitlines()[500] not in json.dumps(entry)


def test_a_small_document_is_copied_into_its_audit_entry(api: StationApi) -> None:
    name = f"steps-{uuid.uuid4().hex[:8]}"
    saved = api.ok(
        api.post("/reference-profiles", Role.RESEARCHER, {"name": name, "definition": STEPS}), 201
    )
    [entry] = _audited(api, f"profile:{name}")
    assert entry["after"]["parameters"] == saved["parameters"]
    assert saved["signals"]["theta_ref"] == STEPS


def test_the_audit_entry_of_a_large_protocol_holds_its_digest_and_size(api: StationApi) -> None:
    protocol = {
        "phases": [
            {"kind": "angle_control", "duration_s": 0.5 + k / 1000, "reference": 0.0, "Tcc_d": 0.0}
            for k in range(100)
        ]
    }
    session_id = api.session(api.subject(), protocol)
    saved = api.ok(api.get(f"/sessions/{session_id}"))["protocol"]
    [created] = [e for e in api.audit(session_id) if e["action"] == "session.create"]
    stored = canonical_json(saved)
    assert len(stored) > INLINE_AUDIT_BYTES
    assert created["after"]["protocol"] == {
        "sha256": hashlib.sha256(stored).hexdigest(),
        "size_bytes": len(stored),
    }


# --- strict numbers ------------------------------------------------------------------------------


def _setup_with(**changes: Any) -> dict[str, Any]:
    return {"channel_limits": [{**limits(1, "anterior_deltoid"), **changes}]}


@dataclass(frozen=True)
class NumberField:
    """A numeric field of a request: the route (under the subject unless it starts with /), the
    body with the field set to a value, and the field's loc below ``body``."""

    route: str
    body: Callable[[Any], dict[str, Any]]
    loc: tuple[str | int, ...]


def _profile(**fields: Any) -> Callable[[Any], dict[str, Any]]:
    """A reference-profile body whose fields given as None take the value under test."""
    return lambda v: {
        "name": "strict",
        **{name: v if value is None else value for name, value in fields.items()},
    }


def _definition(kind: str, **fields: Any) -> Callable[[Any], dict[str, Any]]:
    """A reference-profile body whose definition's fields given as None take the value."""
    return lambda v: {
        "name": "strict",
        "definition": {"shape": kind, **{k: v if f is None else f for k, f in fields.items()}},
    }


# One per kind of numeric field: a float, an int, an optional float, a nested float, a list item,
# a dict value, fields of a reference profile's definition (its own models), a version number.
NUMBER_FIELDS = [
    NumberField("setups", lambda v: _setup_with(max_current_mA=v),
                ("channel_limits", 0, "max_current_mA")),
    NumberField("setups", lambda v: _setup_with(channel=v), ("channel_limits", 0, "channel")),
    NumberField("calibrations", lambda v: {**CALIBRATION, "quality": v}, ("quality",)),
    NumberField("calibrations",
                lambda v: {**CALIBRATION, "values": {"lambda_base": v, "lambda_max": 0.9}},
                ("values", "lambda_base")),
    NumberField("identifications",
                lambda v: {"parameters": {}, "provenance": {"method": "m",
                                                            "source_session_ids": [v]}},
                ("provenance", "source_session_ids", 0)),
    NumberField("identifications",
                lambda v: {"parameters": {}, "fit_metrics": {"rmse": v},
                           "provenance": {"method": "m"}},
                ("fit_metrics", "rmse")),
    NumberField("/reference-profiles",
                _definition("steps", levels_rad=[0.0], step_duration_s=None),
                ("definition", "steps", "step_duration_s")),
    NumberField("/reference-profiles", _definition("sine", amplitude_rad=None, frequency_hz=1),
                ("definition", "sine", "amplitude_rad")),
    NumberField("/reference-profiles",
                _definition("trapezoid", low_rad=0, high_rad=0.1, rise_s=1, hold_s=1, fall_s=1,
                            repetitions=None),
                ("definition", "trapezoid", "repetitions")),
    NumberField("/reference-profiles",
                _profile(definition=STEPS, subject_code="{code}", identification_version=None),
                ("identification_version",)),
]  # fmt: skip


# "2" is inside every field's range: a lax model would take it for the number.
@pytest.mark.parametrize("value", ["2", True], ids=repr)
@pytest.mark.parametrize("field", NUMBER_FIELDS, ids=lambda f: ".".join(map(str, f.loc)))
def test_a_string_or_boolean_for_a_number_is_a_422_naming_the_field(
    api: StationApi, field: NumberField, value: Any
) -> None:
    code = api.subject()
    path = field.route if field.route.startswith("/") else f"/subjects/{code}/{field.route}"
    document = json.loads(json.dumps(field.body(value)).replace("{code}", code))
    response = api.post(path, Role.CLINICIAN, document)
    assert ["body", *field.loc] in _refused_fields(response)


def test_integers_are_accepted_where_floats_are_due(api: StationApi) -> None:
    code = api.subject()
    setup = _setup_with(max_current_mA=20, max_pulse_width_us=300, max_charge_nC=6000)
    saved = api.ok(api.post(f"/subjects/{code}/setups", Role.CLINICIAN, setup), 201)
    assert saved["channel_limits"][0]["max_current_mA"] == 20.0
    body = {"name": f"ints-{uuid.uuid4().hex[:8]}", "definition": {**STEPS, "levels_rad": [0, 1],
            "step_duration_s": 1}}  # fmt: skip
    profile = api.ok(api.post("/reference-profiles", Role.RESEARCHER, body), 201)
    levels = profile["signals"]["theta_ref"]["levels_rad"]
    assert levels == [0.0, 1.0]
    assert all(isinstance(level, float) for level in levels)
    calibration = {**CALIBRATION, "values": {"lambda_base": 0, "lambda_max": 1}, "quality": 1}
    api.ok(api.post(f"/subjects/{code}/calibrations", Role.CLINICIAN, calibration), 201)


@pytest.mark.parametrize("text", ["1.0", "+1", " 1", "1_0", "true", "١"])
def test_a_path_number_must_be_decimal_digits(api: StationApi, text: str) -> None:
    code = api.subject()
    assert _refused_fields(api.get(f"/sessions/{text}")) == [["path", "session_id"]]
    assert _refused_fields(api.get(f"/subjects/{code}/setups/{text}")) == [["path", "version"]]
    assert api.get("/sessions/999").status_code == 404
    assert api.get(f"/subjects/{code}/setups/1").status_code == 200


# --- the settings --------------------------------------------------------------------------------


def test_the_body_limits_are_settings_with_sane_defaults(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    defaults = Settings(data_dir=tmp_path)
    assert (defaults.max_body_bytes, defaults.max_upload_bytes) == (1024 * 1024, 4 * 1024 * 1024)
    monkeypatch.setenv("FES_MAX_BODY_BYTES", "65536")
    assert Settings(data_dir=tmp_path).max_body_bytes == 65536
    refused = r"max_upload_bytes \(32768\) must be at least max_body_bytes \(65536\)"
    with pytest.raises(ValidationError, match=refused):
        Settings(data_dir=tmp_path, max_upload_bytes=32768)
    with pytest.raises(ValidationError, match="max_body_bytes"):
        Settings(data_dir=tmp_path, max_body_bytes=10**9)


# --- the body-size limit, on a real server -------------------------------------------------------

MAX_BODY_BYTES = 64 * 1024
MAX_UPLOAD_BYTES = 256 * 1024


@contextmanager
def _served(url: URL, data_dir: Path) -> Iterator[httpx.Client]:
    """A database-only app with small body limits, served by uvicorn on a loopback port, and a
    client logged in as a clinician."""
    settings = settings_for(data_dir, url).model_copy(
        update={"max_body_bytes": MAX_BODY_BYTES, "max_upload_bytes": MAX_UPLOAD_BYTES}
    )
    app = create_app(settings)
    with served_on_loopback(app) as served:
        with app.state.session_factory.begin() as db:
            user_service.create_user(
                db, username="clin", password=PASSWORD, role=Role.CLINICIAN, actor=None
            )
        with httpx.Client(base_url=f"{served.url}/api/v1", timeout=30.0) as http:
            login = http.post("/auth/token", data={"username": "clin", "password": PASSWORD})
            assert login.status_code == 200, login.text
            http.headers["Authorization"] = f"Bearer {login.json()['access_token']}"
            yield http


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[httpx.Client]:
    url = URL.create("sqlite", database=str(tmp_path_factory.mktemp("db") / "fes.sqlite3"))
    with _served(url, tmp_path_factory.mktemp("data")) as http:
        yield http


def _padded(document: dict[str, Any], size: int) -> bytes:
    """``document`` as JSON, padded with spaces to ``size`` bytes."""
    text = json.dumps(document).encode()
    return text + b" " * (size - len(text))


def _in_chunks(body: bytes, size: int = 4096) -> Iterator[bytes]:
    for start in range(0, len(body), size):
        yield body[start : start + size]


@pytest.mark.parametrize("chunked", [False, True], ids=["content-length", "chunked"])
def test_a_body_over_the_limit_is_a_413_naming_it_and_changes_nothing(
    served: httpx.Client, chunked: bool
) -> None:
    code = f"S-{uuid.uuid4().hex[:8]}"
    body = _padded({"code": code}, MAX_BODY_BYTES + 1)
    content = _in_chunks(body) if chunked else body
    response = served.post(
        "/subjects", content=content, headers={"Content-Type": "application/json"}
    )
    assert ("content-length" in response.request.headers) is not chunked
    assert response.status_code == 413, response.text
    assert response.json() == {
        "detail": f"the request body is larger than the limit of {MAX_BODY_BYTES} bytes"
    }
    assert served.get(f"/subjects/{code}").status_code == 404


@pytest.mark.parametrize("chunked", [False, True], ids=["content-length", "chunked"])
def test_a_body_at_the_limit_is_read(served: httpx.Client, chunked: bool) -> None:
    code = f"S-{uuid.uuid4().hex[:8]}"
    body = _padded({"code": code}, MAX_BODY_BYTES)
    content = _in_chunks(body) if chunked else body
    response = served.post(
        "/subjects", content=content, headers={"Content-Type": "application/json"}
    )
    assert response.status_code == 201, response.text
    assert served.get(f"/subjects/{code}").status_code == 200


def test_an_upload_may_be_larger_up_to_its_own_limit(served: httpx.Client) -> None:
    table = _csv(8000)  # about 100 kB: over the body limit, under the upload limit
    name = f"upload-{uuid.uuid4().hex[:8]}"
    body = json.dumps({"name": name, "definition": {"shape": "csv", "csv": table}}).encode()
    assert MAX_BODY_BYTES < len(body) < MAX_UPLOAD_BYTES
    headers = {"Content-Type": "application/json"}
    response = served.post("/reference-profiles", content=_in_chunks(body), headers=headers)
    assert response.status_code == 201, response.text
    assert len(response.json()["signals"]["theta_ref"]["values_rad"]) == 8000
    # Another route keeps the body limit; the upload route has its own.
    assert served.post("/subjects", content=body, headers=headers).status_code == 413
    too_large = _padded({"name": f"{name}-2", "definition": STEPS}, MAX_UPLOAD_BYTES + 1)
    refused = served.post("/reference-profiles", content=_in_chunks(too_large), headers=headers)
    assert refused.status_code == 413, refused.text
    assert f"limit of {MAX_UPLOAD_BYTES} bytes" in refused.json()["detail"]
    assert served.get(f"/reference-profiles/{name}-2").status_code == 404
