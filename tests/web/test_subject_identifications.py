"""The subject panel's identification history on a live viser server and a real app: a
clinician activates an inactive version (the active flag moves, no version is added), an
implausible version is refused with the reason and changes nothing, and a researcher's and a
viewer's controls are disabled with why (a forged click is refused)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import viser
from sqlalchemy.engine import URL

from server.db import repository
from server.security import Role
from tests.server.station_api import NOMINAL, USERS, StationApi, station_api
from tests.web.app_context import RecordingContext, panel_in_tab
from web.panels import subject
from web.panels.assign import assign

Panel = tuple[subject.SubjectPanel, RecordingContext]


@pytest.fixture
def api(tmp_path: Path) -> Iterator[StationApi]:
    yield from station_api(
        URL.create("sqlite", database=str(tmp_path / "ui.sqlite3")), tmp_path, "station-ui"
    )


def panel_as(api: StationApi, server: viser.ViserServer, role: Role) -> Iterator[Panel]:
    return panel_in_tab(api.app, server, role, subject.build)


def versions(api: StationApi, code: str) -> dict[str, Any]:
    return api.ok(api.get(f"/subjects/{code}/identifications"))


def with_inactive_version(api: StationApi) -> str:
    """A subject whose active v1 is the station's model and whose v2 (Km/J 10 % higher) a
    researcher saved, inactive."""
    code = api.subject()
    body = {
        "parameters": {**NOMINAL, "Km_J": 1.1 * NOMINAL["Km_J"]},
        "provenance": {"method": "typed in"},
    }
    api.ok(api.post(f"/subjects/{code}/identifications", Role.RESEARCHER, body), 201)
    assert versions(api, code)["active_version"] == 1
    return code


def test_a_clinician_activates_an_inactive_version(
    api: StationApi, server: viser.ViserServer
) -> None:
    code = with_inactive_version(api)
    for panel, context in panel_as(api, server, Role.CLINICIAN):
        panel.subject.reload(select=code)
        assert list(panel.activate) == [2]  # v1 is active: nothing to activate
        button = panel.activate[2]
        assert button.label == "Activate v2 (typed in)"
        assert not button.disabled
        assign(button, True)  # a click
        assert context.errors == []
        assert context.notifications[-1][:2] == (
            "Identification v2 active",
            f"Version 2 is the model of {code}: sessions created from now on use it.",
        )
        listed = versions(api, code)
        assert listed["active_version"] == 2
        assert [v["version"] for v in listed["versions"]] == [1, 2]  # none added
        # The record and the controls follow: v2 active, v1 may be activated again.
        assert "| v2 (active) | typed in |" in panel.record.content
        assert list(panel.activate) == [1]
        assign(panel.activate[1], True)
        assert versions(api, code)["active_version"] == 1


def test_an_implausible_version_is_refused_with_the_reason(
    api: StationApi, server: viser.ViserServer
) -> None:
    code = api.subject()
    with api.app.state.session_factory.begin() as db:  # saved before today's bounds existed
        repository.create_identification_version(
            db,
            subject=repository.get_subject(db, code),
            parameters={**NOMINAL, "Km_J": 1e5},
            fit_metrics={},
            provenance={"method": "an old import"},
            actor=repository.get_user(db, USERS[Role.CLINICIAN]),
            active=False,
        )
    for panel, context in panel_as(api, server, Role.CLINICIAN):
        panel.subject.reload(select=code)
        assign(panel.activate[2], True)
        (error,) = context.errors
        assert error.startswith(
            f"Activate identification v2: refused: identification v2 of {code!r} cannot be "
            "used: parameters.Km_J: "
        )
        assert error.endswith("; save a new identification")
        assert list(panel.activate) == [2]  # still inactive, still offered
    assert versions(api, code)["active_version"] == 1


@pytest.mark.parametrize("role", [Role.RESEARCHER, Role.VIEWER])
def test_other_roles_see_the_control_disabled_with_why(
    api: StationApi, server: viser.ViserServer, role: Role
) -> None:
    code = with_inactive_version(api)
    for panel, context in panel_as(api, server, role):
        panel.subject.reload(select=code)
        button = panel.activate[2]
        assert button.disabled
        assert button.hint == "activating a model is a clinician's decision (it waits for one)"
        assert panel.models_status.content == (
            "Only a clinician may activate one: activating a model is a clinician's decision "
            "(it waits for one)."
        )
        panel.activate_version(2)  # a forged click: the service refuses it
        assert context.errors == [
            f"Activate identification v2: refused: role {role.value!r} may not activate_model; "
            "ask a user with role clinician"
        ]
    assert versions(api, code)["active_version"] == 1
