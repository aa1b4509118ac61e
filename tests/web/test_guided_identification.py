"""The guided session's identification step on a live viser server and a real app with a
simulated station on the virtual clock: the plan shown before the phase starts (from the
session's snapshot once created), the live segment, the version the phase stored shown with its
figure and accepted by activating it (no second version), a researcher who cannot activate, a
viewer who cannot act, a phase stopped early, redo as a new phase, and the tab's own frames
from the UI's live publisher bringing the result."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import viser
from sqlalchemy.engine import URL

from control_core.signals import SAMPLE_PERIOD_S
from server.db import repository
from server.security import Role
from server.services.actor import Actor
from server.services.identification_phase import OUTCOME_EVENT
from tests.server.api_settings import PASSWORD
from tests.server.station_api import NOMINAL, USERS, StationApi, station_api
from tests.waiting import wait_until
from tests.web.app_context import RecordingContext, panel_in_tab
from tests.web.guided_steps import click, run_created_session, start_created_session
from tests.web.socket_tab import SocketTab
from tests.web.ui_harness import FakeClock, log_in, open_tab, ui_on
from web.panel_context import LiveFrame
from web.panels import guided_session
from web.panels.assign import assign
from web.panels.guided_session import CONTROL, IDENTIFY, TUNE, GuidedSessionPanel
from web.panels.identification_step import PARAMETER_LABELS, identification_protocol

Tab = tuple[GuidedSessionPanel, RecordingContext]
PENDING = "needs the identification accepted (or redone, then accepted)"
SEGMENT_S = 6.0
"""Six segments of 6 s: a 36 s phase, quick on the virtual clock; its expected verdict is
``usable`` (from the duration alone), and the simulated subject's fit is ``good``."""
FIT_WAIT_S = 120.0
"""The station's fit takes seconds; on a loaded 2-core machine, tens of them."""


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[StationApi]:
    url = URL.create("sqlite", database=str(tmp_path_factory.mktemp("s") / "ui.sqlite3"))
    yield from station_api(url, tmp_path_factory.mktemp("data"), "station-ui")


def create_phase_session(panel: GuidedSessionPanel) -> int:
    """Set the step's segment length to :data:`SEGMENT_S` and press Start: the id of the
    identification session it created (not armed yet)."""
    step = panel.steps[IDENTIFY]
    assign(panel.segment, SEGMENT_S)
    click(step.start)
    assert step.session_id is not None
    return step.session_id


def tab_of(api: StationApi, server: viser.ViserServer, role: Role) -> Iterator[Tab]:
    return panel_in_tab(api.app, server, role, guided_session.build)


@pytest.fixture
def tab(api: StationApi, server: viser.ViserServer) -> Iterator[Tab]:
    yield from tab_of(api, server, Role.CLINICIAN)


def versions(api: StationApi, code: str) -> dict[str, Any]:
    return api.ok(api.get(f"/subjects/{code}/identifications"))


def stored_version(api: StationApi, code: str, count: int) -> dict[str, Any]:
    """The newest version of ``code`` once there are ``count`` (the phase's, stored by the
    station's thread after the end)."""
    wait_until(
        lambda: len(versions(api, code)["versions"]) == count, FIT_WAIT_S, what="the version"
    )
    return versions(api, code)["versions"][-1]


def test_the_step_needs_tuned_gains(api: StationApi, tab: Tab) -> None:
    panel, _ = tab
    panel.subject.reload(select=api.subject())
    step = panel.steps[IDENTIFY]
    assert step.needs == ["needs a tuned λ-gain of muscle 1", "needs a tuned λ-gain of muscle 2"]
    assert step.start.disabled

    panel.subject.reload(select=api.calibrated_subject())
    assert step.needs == []
    assert not step.start.disabled
    assert step.accept is not None
    assert step.accept.disabled
    assert step.status.content == "Ready."
    # Skipping the step keeps the active model: angle control does not wait for it.
    assert panel.steps[CONTROL].needs == []


def test_the_plan_is_shown_before_the_phase_starts(api: StationApi, tab: Tab) -> None:
    panel, _ = tab
    panel.subject.reload(select=api.calibrated_subject())
    step = panel.steps[IDENTIFY]
    plan = panel.plan.content
    assert plan.startswith("**Plan** (a phase started now): the PRBS runs **60.0 s** in 6 ")
    assert "segments of 10.0 s: muscle 1 (floor 0.00), muscle 2 (floor 0.00), both muscles " in plan
    assert "The first 42.0 s are fitted, the last 18.0 s judge the fit." in plan
    assert "**Expected verdict: good**" in plan
    assert step.planned_s == 60.0

    assign(panel.segment, SEGMENT_S)
    plan = panel.plan.content
    assert "the PRBS runs **36.0 s** in 6 segments of 6.0 s" in plan
    assert (
        "**Expected verdict: usable**, from the duration alone (expected usable: a fit part of "
        "25.2 s < 40 s): it promises a record long enough, not a subject that matches the model."
    ) in plan
    assert step.planned_s == 36.0

    assign(panel.segment, 0.5)  # below the phase's shortest segment: refused, nothing runs
    assert step.start.disabled
    (need,) = step.needs
    assert need.startswith("needs a segment length the phase accepts (")
    assert panel.plan.content.startswith(
        "The phase refuses this segment length: phases[0].segment_s: "
    )

    session_id = create_phase_session(panel)
    session = api.ok(api.get(f"/sessions/{session_id}"))
    assert session["state"] == "created"  # not started: the plan is what the therapist sees
    assert session["protocol"] == identification_protocol(SEGMENT_S, seed=1)
    (snapshot,) = session["parameter_snapshot"]["identification_plan"]
    assert snapshot["duration_s"] == 36.0
    assert snapshot["expected_verdict"] == "usable"
    plan = panel.plan.content
    assert plan.startswith(f"**Plan** (session {session_id}'s snapshot): the PRBS runs **36.0 s**")
    assert (
        f"**Expected verdict: usable**, from the duration alone ({snapshot['expected_reason']})"
        in plan
    )
    api.end(session_id)


def cells(line: str) -> list[str]:
    """The cells of a markdown table's row."""
    return [cell.strip() for cell in line.strip().strip("|").split("|")]


def shown_rows(markdown: str) -> dict[str, list[str]]:
    """The parameter table's cells by parameter label."""
    rows = [cells(line) for line in markdown.splitlines() if line.startswith("|")]
    return {row[0]: row[1:] for row in rows[2:]}


def test_accept_activates_the_version_the_phase_stored(api: StationApi, tab: Tab) -> None:
    panel, context = tab
    code = api.calibrated_subject()
    panel.subject.reload(select=code)
    step = panel.steps[IDENTIFY]
    session_id = create_phase_session(panel)

    # Live: the progress against the plan's 36 s and the segment playing.
    start_created_session(api, session_id, panel)
    assert step.planned_s == 36.0
    assert "Segment 1 of 6: muscle 1 driven, floor 0.00." in step.status.content
    api.station.run_virtual()
    api.wait_for_end(session_id)
    panel.refresh(LiveFrame(api.station.status(), {}))
    assert panel.steps[CONTROL].needs == [PENDING]

    stored = stored_version(api, code, 2)
    assert versions(api, code)["active_version"] == 1  # stored inactive

    def shown() -> bool:  # the frames after the end, as the publisher keeps sending them
        panel.refresh(LiveFrame(api.station.status(), {}))
        return step.accept is not None and not step.accept.disabled

    wait_until(shown, FIT_WAIT_S, what="the stored version in the step")
    quality = stored["provenance"]["quality"]
    assert quality["verdict"] == "good"
    assert step.status.content == (
        f"Session {session_id} finished: the protocol completed. Version v2 is stored, "
        "inactive. Accept it (v2 becomes the active model) or redo it."
    )
    events = api.ok(api.get(f"/sessions/{session_id}/events"))
    (outcome,) = [event for event in events if event["kind"] == OUTCOME_EVENT]
    assert outcome["data"] == {"version": 2, "verdict": "good"}

    numbers = panel.fit_view.numbers.content
    assert numbers.startswith(
        "**Version v2, verdict: good**: use it: the model predicts the held-out angle closely "
        f"and every parameter is well determined.\nReason: {quality['reason']}.\n"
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
    assert parameters["Km_J"] == pytest.approx(NOMINAL["Km_J"], rel=0.2)  # a real fit
    # The figure: the held-out θ measured and simulated, whose error is the stored NRMSE.
    t, measured, simulated = panel.fit_view.plot.data
    assert len(t) == len(measured) == len(simulated) == quality["n_validation"]
    assert np.allclose(np.diff(t), SAMPLE_PERIOD_S)
    assert np.sqrt(np.mean((simulated - measured) ** 2)) / np.std(measured) == pytest.approx(
        quality["nrmse"], rel=1e-9
    )

    click(step.accept)
    assert context.errors == []
    after = versions(api, code)
    assert [v["version"] for v in after["versions"]] == [1, 2]  # activated, none added
    assert after["active_version"] == 2
    active = api.ok(api.get(f"/subjects/{code}/identifications/active"))
    assert (active["version"], active["provenance"]) == (2, stored["provenance"])  # that row
    assert step.accepted
    assert step.accept.disabled
    assert step.status.content.endswith(" Accepted: version v2 is the active model.")
    assert context.notifications[-1][:2] == (
        "Identification v2 active",
        f"The model of {code} identified in session {session_id} (version 2) is now active: "
        "sessions created from now on use it.",
    )
    panel.accept(step)  # a second (forged) click changes nothing
    assert versions(api, code) == after
    assert panel.steps[CONTROL].needs == []

    # Redo: a new phase, a new PRBS, the result of the first gone from the step.
    click(step.redo)
    assert step.session_id == session_id + 1
    redo = api.ok(api.get(f"/sessions/{step.session_id}"))
    assert redo["protocol"] == identification_protocol(SEGMENT_S, seed=2)
    assert panel.fit_view.numbers.content == ""
    assert step.accept.disabled
    assert panel.steps[CONTROL].needs == [PENDING]
    api.end(step.session_id)


def identification_run(api: StationApi) -> tuple[str, int, dict[str, Any]]:
    """A calibrated subject, its finished session of the step's protocol run over REST and the
    version the phase stored."""
    code = api.calibrated_subject()
    session_id = api.armed_and_started(code, identification_protocol(SEGMENT_S))
    api.station.run_virtual()
    assert api.wait_for_end(session_id)["state"] == "finished"
    return code, session_id, stored_version(api, code, 2)


def test_a_researcher_sees_the_version_wait_for_a_clinician(
    api: StationApi, server: viser.ViserServer
) -> None:
    code, session_id, stored = identification_run(api)
    for panel, context in tab_of(api, server, Role.RESEARCHER):
        panel.subject.reload(select=code)
        step = panel.steps[IDENTIFY]
        step.session_id = session_id  # as if this tab had run it
        panel.update()
        assert panel.fit_view.numbers.content.startswith("**Version v2, verdict: good**")
        assert step.status.content.endswith(
            " Version v2 is stored, inactive: activating a model is a clinician's decision "
            "(it waits for one); a clinician accepts it here or activates it in the Subject "
            "panel."
        )
        assert step.accept is not None
        assert step.accept.disabled
        panel.accept(step)  # a forged click: the service refuses it
        assert context.errors == [
            "Accept the identification: refused: role 'researcher' may not activate_model; "
            "ask a user with role clinician"
        ]
        assert not step.accepted
        assert panel.steps[CONTROL].needs == []  # angle control runs on the active model
    listed = versions(api, code)
    assert listed["active_version"] == 1
    assert [v["version"] for v in listed["versions"]] == [1, stored["version"]]


def test_a_viewer_sees_the_result_but_can_neither_start_nor_accept(
    api: StationApi, server: viser.ViserServer
) -> None:
    code, session_id, _ = identification_run(api)
    for panel, context in tab_of(api, server, Role.VIEWER):
        panel.subject.reload(select=code)
        step = panel.steps[IDENTIFY]
        assert step.needs == ["needs a role that runs protocols"]
        assert step.start.disabled
        step.session_id = session_id
        panel.update()
        assert panel.fit_view.numbers.content.startswith("**Version v2, verdict: good**")
        assert step.accept is not None
        assert step.accept.disabled
        panel.accept(step)
        assert context.errors == [
            "Accept the identification: refused: role 'viewer' may not activate_model; ask a "
            "user with role clinician"
        ]
    assert versions(api, code)["active_version"] == 1


def test_a_phase_stopped_early_stores_nothing_and_says_why(api: StationApi, tab: Tab) -> None:
    panel, _ = tab
    code = api.calibrated_subject()
    panel.subject.reload(select=code)
    step = panel.steps[IDENTIFY]
    session_id = create_phase_session(panel)
    start_created_session(api, session_id, panel)
    ended = api.end(session_id)
    planned = round(6 * SEGMENT_S / SAMPLE_PERIOD_S)

    def said() -> bool:
        panel.update()
        return "no identification stored" in step.status.content.lower()

    wait_until(said, FIT_WAIT_S, what="the phase's outcome")
    assert step.status.content.startswith(f"Session {session_id} {ended['state']}: ")
    assert "No identification stored: the identification phase ran " in step.status.content
    assert step.status.content.endswith(f" of its {planned} ticks. Redo it.")
    assert step.accept is not None
    assert step.accept.disabled
    assert step.redo is not None
    assert not step.redo.disabled
    assert [v["version"] for v in versions(api, code)["versions"]] == [1]
    assert panel.steps[CONTROL].needs == [PENDING]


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


def test_the_publishers_frames_bring_the_stored_version_to_the_tab(
    api: StationApi, clock: FakeClock, sockets: list[SocketTab]
) -> None:
    """The UI with its live publisher: after the end, the tab's own frames (no refresh by the
    test) show the plan's segments live, then the version once the station has stored it."""
    code = api.calibrated_subject()
    ui = ui_on(api, clock, live=True)
    try:
        tab = open_tab(ui, sockets)
        log_in(tab, USERS[Role.CLINICIAN], PASSWORD)
        [panel] = [p for p in tab.panels if isinstance(p, GuidedSessionPanel)]
        panel.subject.reload(select=code)
        step = panel.steps[IDENTIFY]
        session_id = create_phase_session(panel)
        with api.app.state.session_factory() as db:
            actor = Actor.of(repository.get_user(db, USERS[Role.CLINICIAN]))
        api.app.state.sessions.arm(session_id, actor)
        api.app.state.sessions.start(session_id, actor)
        api.station.run_virtual(max_ticks=300)  # 10.8 s: into the second segment
        wait_until(
            lambda: "Segment 2 of 6: muscle 2 driven" in step.status.content,
            what="the segment playing in the tab",
        )
        api.station.run_virtual()
        api.wait_for_end(session_id)
        wait_until(
            lambda: "Version v2 is stored, inactive." in step.status.content,
            FIT_WAIT_S,
            what="the stored version in the tab",
        )
        assert step.accept is not None
        assert not step.accept.disabled
        assert panel.fit_view.numbers.content.startswith("**Version v2, verdict: good**")
    finally:
        ui.stop()
