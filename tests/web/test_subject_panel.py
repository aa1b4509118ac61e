"""The subject panel on a live viser server and a real app: registering, the record, limits
that are lowered at once and raised only after the confirmation, and a viewer's locked form."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import viser
from sqlalchemy.engine import URL

from server.db import repository
from server.security import Role
from tests.server.station_api import StationApi, station_api
from tests.web.app_context import RecordingContext, panel_in_tab
from web.panels import subject
from web.panels.assign import assign
from web.panels.limit_changes import ANGLE_MAX, ANGLE_MIN, channel_key
from web.panels.subject_record import LIMIT_LABELS


@pytest.fixture
def api(tmp_path: Path) -> Iterator[StationApi]:
    yield from station_api(
        URL.create("sqlite", database=str(tmp_path / "ui.sqlite3")), tmp_path, "station-ui"
    )


def panel_as(
    api: StationApi, server: viser.ViserServer, role: Role
) -> Iterator[tuple[subject.SubjectPanel, RecordingContext]]:
    return panel_in_tab(api.app, server, role, subject.build)


@pytest.fixture
def clinician(
    api: StationApi, server: viser.ViserServer
) -> Iterator[tuple[subject.SubjectPanel, RecordingContext]]:
    yield from panel_as(api, server, Role.CLINICIAN)


def setup_versions(api: StationApi, code: str) -> list[int]:
    with api.app.state.session_factory() as db:
        rows = repository.list_setup_versions(db, repository.get_subject(db, code))
        return [row.version for row in rows]


def chosen(api: StationApi, panel: subject.SubjectPanel, code: str) -> str:
    """A new subject ``code`` with the simulated subject's set-up, chosen in ``panel``."""
    api.subject(code)
    panel.subject.reload(select=code)
    return code


def save_with(panel: subject.SubjectPanel, values: dict[str, float]) -> None:
    """Type ``values`` into the limits form and press Save set-up."""
    for key, value in values.items():
        assign(panel.inputs[key], value)
    assign(panel.save, True)


def test_a_registered_subject_is_in_the_database_and_chosen(
    api: StationApi, clinician: tuple[subject.SubjectPanel, RecordingContext]
) -> None:
    panel, context = clinician
    assert "pseudonymous" in panel.new_code.hint
    assign(panel.new_code, "P-017")
    assign(panel.register, True)  # a click
    assert context.errors == []
    with api.app.state.session_factory() as db:
        assert repository.get_subject(db, "P-017").code == "P-017"
    assert panel.subject.dropdown.value == "P-017"
    assert "P-017" in panel.subject.dropdown.options
    assert "**Set-up:** none yet" in panel.record.content


def test_a_name_is_refused_as_a_code_and_nothing_is_saved(
    api: StationApi, clinician: tuple[subject.SubjectPanel, RecordingContext]
) -> None:
    panel, context = clinician
    assign(panel.new_code, "Jane Doe")
    assign(panel.register, True)
    assert len(context.errors) == 1
    assert "pseudonymous code" in context.errors[0]
    with api.app.state.session_factory() as db:
        assert [s.code for s in repository.list_subjects(db)] == []


def test_the_record_lists_the_set_up_identification_and_sessions(
    api: StationApi, clinician: tuple[subject.SubjectPanel, RecordingContext]
) -> None:
    panel, _ = clinician
    code = api.subject("P-100")
    session_id = api.session(code)
    panel.subject.reload(select=code)
    record = panel.record.content
    assert "**Set-up v1** (active; by clin" in record
    assert "| 1 | anterior_deltoid | 25.000 | 500.000 | 10000.000 | 5.000 | 50.000 |" in record
    assert "| v1 (active) | simulation | clin |" in record
    assert f"| {session_id} | created |" in record
    assert record.rstrip().endswith("| res |")
    assert panel.inputs[channel_key(2, "max_current_mA")].value == 25.0


def test_lowering_a_limit_saves_a_new_version_at_once(
    api: StationApi, clinician: tuple[subject.SubjectPanel, RecordingContext]
) -> None:
    panel, context = clinician
    code = chosen(api, panel, "P-101")
    save_with(panel, {channel_key(1, "max_current_mA"): 18.0})
    assert panel.confirmation is None
    assert context.errors == []
    assert setup_versions(api, code) == [1, 2]
    active = api.ok(api.get(f"/subjects/{code}/setups/active"))
    assert active["version"] == 2
    assert [row["max_current_mA"] for row in active["channel_limits"]] == [18.0, 25.0]


def test_a_raise_is_saved_only_after_the_confirmation(
    api: StationApi, clinician: tuple[subject.SubjectPanel, RecordingContext]
) -> None:
    panel, context = clinician
    code = chosen(api, panel, "P-102")
    save_with(
        panel,
        {channel_key(2, "max_pulse_width_us"): 600.0, channel_key(1, "max_current_mA"): 20.0},
    )
    assert panel.confirmation is not None
    assert panel.confirm is not None
    assert setup_versions(api, code) == [1]  # not without the confirmation
    assert panel.confirmation_text is not None
    assert panel.confirmation_text.content.splitlines()[-2:] == [
        "- Channel 1: Max current (mA): 25 -> 20",
        "- Channel 2: Max pulse width (µs): 500 -> 600 **(raised)**",
    ]
    assign(panel.confirm, True)
    assert context.errors == []
    assert panel.confirmation is None
    assert setup_versions(api, code) == [1, 2]
    active = api.ok(api.get(f"/subjects/{code}/setups/active"))
    assert [row["max_pulse_width_us"] for row in active["channel_limits"]] == [500.0, 600.0]
    assert [row["max_current_mA"] for row in active["channel_limits"]] == [20.0, 25.0]


def test_a_cancelled_raise_changes_nothing(
    api: StationApi, clinician: tuple[subject.SubjectPanel, RecordingContext]
) -> None:
    panel, _ = clinician
    code = chosen(api, panel, "P-103")
    assign(panel.own_range, True)  # a range of its own narrows the model's alone ...
    save_with(panel, {ANGLE_MAX: 0.5, channel_key(1, "max_charge_nC"): 12000.0})  # ... this raises
    assert panel.cancel is not None
    assign(panel.cancel, True)
    assert panel.confirmation is None
    assert setup_versions(api, code) == [1]


def test_widening_the_range_of_motion_is_a_raise(
    api: StationApi, clinician: tuple[subject.SubjectPanel, RecordingContext]
) -> None:
    panel, _ = clinician
    code = chosen(api, panel, "P-104")
    assign(panel.own_range, True)
    save_with(panel, {ANGLE_MIN: -0.2, ANGLE_MAX: 0.25})  # a narrowing: saved at once
    assert panel.confirmation is None
    assert setup_versions(api, code) == [1, 2]
    save_with(panel, {ANGLE_MAX: 0.3})
    assert panel.confirmation is not None
    assert setup_versions(api, code) == [1, 2]
    assert panel.confirm is not None
    assign(panel.confirm, True)
    active = api.ok(api.get(f"/subjects/{code}/setups/active"))
    assert (active["version"], active["angle_min_rad"], active["angle_max_rad"]) == (3, -0.2, 0.3)


def test_a_limit_beyond_the_stimulator_is_refused_by_the_request_model(
    api: StationApi, clinician: tuple[subject.SubjectPanel, RecordingContext]
) -> None:
    panel, context = clinician
    code = chosen(api, panel, "P-105")
    save_with(panel, {channel_key(1, "max_current_mA"): 1000.0})
    assert panel.confirm is not None
    assign(panel.confirm, True)
    assert len(context.errors) == 1
    assert "channel_limits" in context.errors[0]
    assert setup_versions(api, code) == [1]


def test_a_viewer_reads_the_record_with_every_control_disabled(
    api: StationApi, server: viser.ViserServer
) -> None:
    code = api.subject("P-106")
    for panel, context in panel_as(api, server, Role.VIEWER):
        panel.subject.reload(select=code)
        assert "**Set-up v1**" in panel.record.content
        assert panel.new_code.disabled
        assert panel.register.disabled
        assert panel.own_range is not None
        assert panel.own_range.disabled
        assert panel.save is not None
        assert panel.save.disabled
        assert len(panel.inputs) == 2 + 2 * len(LIMIT_LABELS)
        assert all(handle.disabled for handle in panel.inputs.values())
        assign(panel.inputs[channel_key(1, "max_current_mA")], 5.0)
        panel.save_setup()  # what a forged click would reach
        assert panel.confirm is None
        assert len(context.errors) == 1
        assert "may not edit_limits" in context.errors[0]
        assert setup_versions(api, code) == [1]
