"""The guided session's identification step on a live viser server and a real app with a
simulated station on the virtual clock: what it needs, the fit it shows against the one the REST
route stores from the same session, accept activating the version (read over REST) and showing
it in the subject's record, a researcher's accepted fit saved inactive, redo as a second session,
and a viewer who cannot act."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import viser
from sqlalchemy.engine import URL

from server.security import Role
from tests.server.station_api import NOMINAL, StationApi, station_api
from tests.web.app_context import RecordingContext, context_for
from tests.web.guided_steps import click, run_created_session
from tests.web.socket_tab import SocketTab
from web.panels import guided_session, subject
from web.panels.guided_session import CONTROL, IDENTIFY, TUNE, GuidedSessionPanel
from web.panels.identification_step import (
    EXCITATION,
    PARAMETER_LABELS,
    identification_protocol,
)

Tab = tuple[GuidedSessionPanel, RecordingContext]
PENDING = "needs the identification accepted (or redone, then accepted)"


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[StationApi]:
    url = URL.create("sqlite", database=str(tmp_path_factory.mktemp("s") / "ui.sqlite3"))
    yield from station_api(url, tmp_path_factory.mktemp("data"), "station-ui")


@pytest.fixture
def server() -> Iterator[viser.ViserServer]:
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield server
    server.stop()


def tab_of(api: StationApi, server: viser.ViserServer, role: Role) -> Iterator[Tab]:
    with SocketTab(server) as socket:
        context = context_for(api.app, socket.client, role)
        yield guided_session.build(context), context


@pytest.fixture
def tab(api: StationApi, server: viser.ViserServer) -> Iterator[Tab]:
    yield from tab_of(api, server, Role.CLINICIAN)


def versions(api: StationApi, code: str) -> dict[str, Any]:
    return api.ok(api.get(f"/subjects/{code}/identifications"))


def test_the_step_needs_tuned_gains_and_says_what_it_will_run(api: StationApi, tab: Tab) -> None:
    panel, _ = tab
    uncalibrated = api.subject()
    panel.subject.reload(select=uncalibrated)
    step = panel.steps[IDENTIFY]
    assert step.needs == ["needs a tuned λ-gain of muscle 1", "needs a tuned λ-gain of muscle 2"]
    assert step.start.disabled
    assert step.status.content == (
        "Needs: needs a tuned λ-gain of muscle 1; needs a tuned λ-gain of muscle 2"
    )

    panel.subject.reload(select=api.calibrated_subject())
    assert step.needs == []
    assert not step.start.disabled
    assert step.accept is not None
    assert step.accept.disabled
    assert step.redo is not None
    assert step.redo.disabled
    assert step.planned_s == EXCITATION["duration_s"] == 40.0
    assert step.status.content == "Ready."
    # Skipping the step keeps the active model: angle control does not wait for it.
    assert panel.steps[CONTROL].needs == []


def test_a_tuning_run_in_the_tab_is_accepted_before_the_identification(
    api: StationApi, tab: Tab
) -> None:
    panel, _ = tab
    panel.subject.reload(select=api.calibrated_subject())
    tuning = panel.steps[TUNE]
    click(tuning.start)
    assert tuning.session_id is not None
    run_created_session(api, tuning.session_id, panel)
    pending = "needs the gain tuning accepted (or redone, then accepted)"
    assert panel.steps[IDENTIFY].needs == [pending]
    assert panel.steps[IDENTIFY].start.disabled
    click(tuning.accept)
    assert panel.steps[IDENTIFY].needs == []


def cells(line: str) -> list[str]:
    """The cells of a markdown table's row."""
    return [cell.strip() for cell in line.strip().strip("|").split("|")]


def shown_rows(markdown: str) -> dict[str, list[str]]:
    """The parameter table's cells by parameter label."""
    rows = [cells(line) for line in markdown.splitlines() if line.startswith("|")]
    return {row[0]: row[1:] for row in rows[2:]}


def test_the_fit_shown_is_the_services_and_accepting_it_activates_it(
    api: StationApi, tab: Tab
) -> None:
    panel, context = tab
    code = api.calibrated_subject()
    panel.subject.reload(select=code)
    step = panel.steps[IDENTIFY]
    click(step.start)
    first = step.session_id
    assert first is not None
    assert api.ok(api.get(f"/sessions/{first}"))["protocol"] == identification_protocol()
    run_created_session(api, first, panel)
    assert panel.steps[CONTROL].needs == [PENDING]

    # The redo is a second session with the same excitation; until it ends nothing is shown.
    click(step.redo)
    assert step.session_id == first + 1
    assert step.accept is not None
    assert step.accept.disabled
    assert panel.fit_view.numbers.content == ""
    assert np.isnan(panel.fit_view.plot.data[1]).all()  # no data: one point of NaN
    run_created_session(api, step.session_id, panel)
    second = step.session_id
    assert api.ok(api.get(f"/sessions/{second}"))["protocol"] == identification_protocol()
    assert step.status.content == (
        f"Session {second} finished: the protocol completed. "
        "Accept it (it becomes the active model) or redo it."
    )
    before = versions(api, code)
    assert before["active_version"] == 1
    assert [v["version"] for v in before["versions"]] == [1]  # the fit is not saved yet

    # What the REST route stores from the same session is what the step shows.
    body = {"store_redo": True}
    stored = api.ok(api.post(f"/sessions/{second}/identification", Role.CLINICIAN, body), 201)
    quality = stored["provenance"]["quality"]
    assert quality["verdict"] == "good"
    numbers = panel.fit_view.numbers.content
    assert numbers.startswith(
        "**Verdict: good**: use it: the model predicts the held-out angle closely and every "
        f"parameter is well determined.\nReason: {quality['reason']}.\n"
    )
    assert (
        f"Held-out NRMSE of θ {quality['nrmse']:.3f} on {quality['n_validation']} ticks, "
        f"fitted on {quality['n_fit']} ticks with θ from "
        f"{quality['angle_range_rad'][0]:.3f} to {quality['angle_range_rad'][1]:.3f} rad."
    ) in numbers
    rows = shown_rows(numbers)
    assert list(rows) == list(PARAMETER_LABELS.values())
    parameters = stored["parameters"]
    for name, label in PARAMETER_LABELS.items():
        identified, error, in_use = rows[label]
        assert identified == f"{parameters[name]:.3f}"
        assert in_use == f"{NOMINAL[name]:.3f}"
        if name in ("b1", "b2"):
            assert error == f"loop fit r² {quality['loop_r_squared'][name]:.3f}"
        else:
            se = quality["standard_errors"][name]
            assert error == f"± {se:.3f} ({100 * abs(se / parameters[name]):.0f} %)"
    assert parameters["Km_J"] == pytest.approx(NOMINAL["Km_J"], rel=0.1)  # a real fit
    # The figure: the held-out θ measured and simulated, whose error is the NRMSE shown.
    t, measured, simulated = panel.fit_view.plot.data
    assert len(t) == len(measured) == len(simulated) == quality["n_validation"]
    assert np.allclose(np.diff(t), 0.036)
    assert np.sqrt(np.mean((simulated - measured) ** 2)) / np.std(measured) == pytest.approx(
        quality["nrmse"], rel=1e-9
    )

    click(step.accept)
    assert context.errors == []
    after = versions(api, code)
    accepted = stored["version"] + 1
    assert after["active_version"] == accepted
    active = api.ok(api.get(f"/subjects/{code}/identifications/active"))
    assert active["parameters"] == parameters
    assert active["provenance"]["source_session_ids"] == [second]
    assert active["provenance"]["quality"] == quality
    assert step.accepted
    assert step.accept.disabled
    panel.accept(step)  # a second (forged) click saves nothing more
    assert versions(api, code) == after
    assert step.status.content.endswith(" Accepted: it is the active model.")
    assert panel.steps[CONTROL].needs == []
    assert context.notifications[-1][:2] == (
        f"Identification v{accepted} active",
        f"The model of {code} identified in session {second} is version {accepted}, now "
        "active: sessions created from now on use it.",
    )

    # The subject's record shows it, active, above the versions before it.
    record = subject.build(context)
    record.subject.reload(select=code)
    table = record.record.content.split("**Identification (model)**")[1].split("**Past")[0]
    listed = [cells(line) for line in table.splitlines() if line.startswith("| v")]
    assert [row[0] for row in listed] == [
        f"v{accepted} (active)", f"v{stored['version']}", "v1",
    ]  # fmt: skip
    method, by = "station identification of a recorded session", "clin"
    nrmse = f"{quality['nrmse']:.3f}"
    assert [row[1:3] + row[4:] for row in listed] == [
        [method, by, str(second), "good", nrmse],
        [method, by, str(second), "good", nrmse],
        ["simulation", "clin", "–", "–", "–"],
    ]


def identification_run(api: StationApi) -> tuple[str, int]:
    """A calibrated subject and its finished session of the step's protocol, run over REST."""
    code = api.calibrated_subject()
    session_id = api.armed_and_started(code, identification_protocol())
    api.station.run_virtual()
    assert api.wait_for_end(session_id)["state"] == "finished"
    return code, session_id


def test_a_viewer_sees_a_fit_but_can_neither_start_nor_accept(
    api: StationApi, server: viser.ViserServer
) -> None:
    code, session_id = identification_run(api)
    for panel, context in tab_of(api, server, Role.VIEWER):
        panel.subject.reload(select=code)
        step = panel.steps[IDENTIFY]
        assert step.needs == ["needs a role that runs protocols"]
        assert step.start.disabled
        step.session_id = session_id  # as if this tab had run it
        panel.update()
        assert panel.fit_view.numbers.content.startswith("**Verdict: good**")
        assert step.accept is not None
        assert step.accept.disabled
        panel.accept(step)  # a forged click
        assert context.errors == [
            "Accept the identification: refused: role 'viewer' may not identify_model; ask a "
            "user with role clinician or researcher"
        ]
        assert not step.accepted
    assert [v["version"] for v in versions(api, code)["versions"]] == [1]


def test_a_researchers_accepted_fit_is_saved_inactive_for_a_clinician(
    api: StationApi, server: viser.ViserServer
) -> None:
    code, session_id = identification_run(api)
    for panel, context in tab_of(api, server, Role.RESEARCHER):
        panel.subject.reload(select=code)
        step = panel.steps[IDENTIFY]
        step.session_id = session_id  # as if this tab had run it
        panel.update()
        assert step.accept is not None
        assert not step.accept.disabled
        panel.accept(step)
        assert context.errors == []
        assert step.accepted
        [saved] = [v for v in versions(api, code)["versions"] if v["version"] != 1]
        assert context.notifications[-1][:2] == (
            f"Identification v{saved['version']} saved",
            f"The model of {code} identified in session {session_id} is saved as version "
            f"{saved['version']}, inactive until a clinician activates it "
            f"(POST /subjects/{code}/identifications/{saved['version']}/activate).",
        )
    assert versions(api, code)["active_version"] == 1  # the model in use is unchanged
    path = f"/subjects/{code}/identifications/{saved['version']}/activate"
    assert api.post(path, Role.RESEARCHER).status_code == 403
    assert api.ok(api.post(path, Role.CLINICIAN))["version"] == saved["version"]
    assert versions(api, code)["active_version"] == saved["version"]


ONE_SIDED = {
    "phases": [
        {
            **EXCITATION,
            "reference": {"shape": "steps", "levels_rad": [0.1, 0.15], "step_duration_s": 20.0},
            "Tcc_d": 0.0,
        }
    ]
}
"""Two holds at angles > 0, without co-contraction: muscle 2 never works (a ``redo``)."""


def test_a_redo_verdict_cannot_be_accepted(api: StationApi, tab: Tab) -> None:
    panel, context = tab
    code = api.calibrated_subject()
    session_id = api.armed_and_started(code, ONE_SIDED)
    api.station.run_virtual()
    assert api.wait_for_end(session_id)["state"] == "finished"
    panel.subject.reload(select=code)
    step = panel.steps[IDENTIFY]
    step.session_id = session_id  # as if the step had run this excitation
    panel.update()
    numbers = panel.fit_view.numbers.content
    assert numbers.startswith(
        "**Verdict: redo**: do not use it: run the identification again.\n"
        "Reason: muscle 2 was not excited (r_λ2 standard deviation 0.000 < 0.03 in the fit part)."
    )
    assert step.status.content.endswith(" Its verdict says to redo it.")
    assert step.accept is not None
    assert step.accept.disabled
    assert step.redo is not None
    assert not step.redo.disabled
    panel.accept(step)  # a forged click: the service refuses it
    (error,) = context.errors
    assert error.startswith("Accept the identification: refused: session ")
    assert "gives no usable model: muscle 2 was not excited" in error
    assert [v["version"] for v in versions(api, code)["versions"]] == [1]
    assert panel.steps[CONTROL].needs == [PENDING]
