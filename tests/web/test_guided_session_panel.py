"""The guided session panel on a live viser server and a real app with a simulated station on
the virtual clock: what each step needs, the reference preview, and a whole guided session —
calibration of both muscles, gain tuning, angle control, summary — on the simulated subject."""

from __future__ import annotations

import io
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import viser
from sqlalchemy.engine import URL

from control_core.signals import SAMPLE_PERIOD_S
from server.security import Role
from tests.server.station_api import StationApi, station_api
from tests.web.app_context import RecordingContext, context_for
from tests.web.guided_steps import click, run_created_session
from tests.web.socket_tab import SocketTab
from web.panels import guided_session
from web.panels.assign import assign
from web.panels.guided_session import CALIBRATE, CONTROL, IDENTIFY, TUNE, GuidedSessionPanel

Tab = tuple[GuidedSessionPanel, RecordingContext]


@pytest.fixture
def api(tmp_path: Path) -> Iterator[StationApi]:
    yield from station_api(
        URL.create("sqlite", database=str(tmp_path / "ui.sqlite3")), tmp_path, "station-ui"
    )


@pytest.fixture
def tab(api: StationApi) -> Iterator[Tab]:
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        with SocketTab(server) as socket:
            context = context_for(api.app, socket.client, Role.CLINICIAN)
            yield guided_session.build(context), context
    finally:
        server.stop()


def needs(panel: GuidedSessionPanel) -> dict[str, list[str]]:
    return {key: step.needs for key, step in panel.steps.items()}


def test_each_step_says_what_it_needs_and_stays_disabled_until_then(
    api: StationApi, tab: Tab
) -> None:
    panel, _ = tab
    api.ok(api.post("/subjects", Role.CLINICIAN, {"code": "G-1"}), 201)
    panel.subject.reload(select="G-1")
    setup_needed = "needs a set-up with limits for both muscles (Subject panel)"
    assert panel.setup_status.content.startswith("Needs: " + setup_needed)
    assert all(setup_needed in step_needs for step_needs in needs(panel).values())
    assert all(step.start.disabled for step in panel.steps.values())

    code = api.subject("G-2")  # the simulated subject's model and set-up
    panel.subject.reload(select=code)
    assert needs(panel) == {
        CALIBRATE[1]: [],
        CALIBRATE[2]: ["needs a λ-range calibration of muscle 1"],
        TUNE: [
            "needs a λ-range calibration of muscle 1",
            "needs a λ-range calibration of muscle 2",
        ],
        IDENTIFY: ["needs a tuned λ-gain of muscle 1", "needs a tuned λ-gain of muscle 2"],
        CONTROL: ["needs a tuned λ-gain of muscle 1", "needs a tuned λ-gain of muscle 2"],
    }
    assert [step.start.disabled for step in panel.steps.values()] == [
        False, True, True, True, True,
    ]  # fmt: skip
    assert panel.steps[CALIBRATE[1]].status.content == "Ready."


def test_a_viewer_sees_the_steps_but_cannot_start_one(api: StationApi) -> None:
    code = api.subject("G-3")
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        with SocketTab(server) as socket:
            panel = guided_session.build(context_for(api.app, socket.client, Role.VIEWER))
            panel.subject.reload(select=code)
            assert needs(panel)[CALIBRATE[1]] == ["needs a role that runs protocols"]
            assert panel.steps[CALIBRATE[1]].start.disabled
    finally:
        server.stop()


def test_a_redone_calibration_is_a_new_session_and_a_newer_version(
    api: StationApi, tab: Tab
) -> None:
    panel, _ = tab
    code = api.subject("G-5")
    panel.subject.reload(select=code)
    first = panel.steps[CALIBRATE[1]]
    click(first.start)
    assert first.session_id is not None
    run_created_session(api, first.session_id, panel)
    assert needs(panel)[CALIBRATE[2]] == [
        "needs the calibration of muscle 1 accepted (or redone, then accepted)"
    ]
    assert panel.steps[CALIBRATE[2]].start.disabled
    earlier = first.session_id
    click(first.redo)
    assert first.session_id == earlier + 1
    run_created_session(api, first.session_id, panel)
    versions = api.ok(api.get(f"/subjects/{code}/calibrations/anterior_deltoid"))
    assert versions["active_version"] == 2
    sources = [v["raw_data"]["source_session_id"] for v in versions["versions"]]
    assert sources == [earlier, first.session_id]
    click(first.accept)
    assert needs(panel)[CALIBRATE[2]] == []


def test_a_steps_reference_is_previewed_tick_by_tick(tab: Tab) -> None:
    panel, context = tab
    reference = panel.reference
    assign(reference.kind, "Steps")
    assign(reference.levels, "0, 0.1, -0.1")
    assign(reference.step_s, 2.0)
    assign(reference.duration, 6.0)
    t, theta_ref = reference.plot.data
    assert len(t) == round(6.0 / SAMPLE_PERIOD_S) == 167
    assert np.array_equal(t, np.arange(167) * SAMPLE_PERIOD_S)
    expected = np.where(t < 2.0, 0.0, np.where(t < 4.0, 0.1, -0.1))
    assert np.array_equal(theta_ref, expected)
    assert reference.phase() == {
        "kind": "angle_control",
        "duration_s": 6.0,
        "reference": {"shape": "steps", "levels_rad": [0.0, 0.1, -0.1], "step_duration_s": 2.0},
        "Tcc_d": 0.05,
    }
    assert not reference.ramp_s.visible
    assert reference.step_s.visible
    assert context.errors == []

    assign(reference.levels, "0, ten")
    assert reference.phase() is None
    assert context.errors == [
        "Reference: refused: levels: numbers in rad separated by commas, e.g. 0, 0.1, 0"
    ]


def test_a_ramp_reference_is_previewed_from_its_start_to_its_end(tab: Tab) -> None:
    panel, _ = tab
    reference = panel.reference
    assign(reference.kind, "Ramp")
    assign(reference.start_rad, 0.0)
    assign(reference.end_rad, 0.2)
    assign(reference.ramp_s, 1.8)  # 50 ticks
    assign(reference.duration, 3.6)
    t, theta_ref = reference.plot.data
    assert len(t) == 100
    assert np.allclose(theta_ref[:51], 0.2 * t[:51] / 1.8)
    assert np.all(theta_ref[51:] == 0.2)


def test_a_guided_session_runs_from_calibration_to_angle_control(
    api: StationApi, tab: Tab, monkeypatch: pytest.MonkeyPatch
) -> None:
    panel, context = tab
    code = api.subject("G-4")
    panel.subject.reload(select=code)
    for muscle in (1, 2):
        step = panel.steps[CALIBRATE[muscle]]
        click(step.start)
        assert step.session_id is not None
        run_created_session(api, step.session_id, panel)
        assert step.status.content.startswith(f"Session {step.session_id} finished")
        v, measured, fitted = step.plot.data
        assert len(v) > 50
        assert np.all(np.diff(v) >= 0.0)
        assert np.nanmin(fitted) >= 0.0
        assert np.nanmax(fitted) <= 1.0
        assert np.nanmax(measured) > 0.5  # the ramp reached the saturation
        click(step.accept)
        assert step.accepted
    tuning = panel.steps[TUNE]
    click(tuning.start)
    assert tuning.session_id is not None
    run_created_session(api, tuning.session_id, panel)
    assert "Designed on the calibrated curves: muscle 1: λ-gain" in tuning.status.content
    click(tuning.accept)

    assign(panel.reference.kind, "Steps")
    assign(panel.reference.levels, "0, 0.05, 0")
    assign(panel.reference.step_s, 1.3)
    assign(panel.reference.duration, 4.0)
    control = panel.steps[CONTROL]
    click(control.start)
    assert control.session_id is not None
    run_created_session(api, control.session_id, panel)
    assert context.errors == []
    summary = panel.summary.content
    assert f"**Session {control.session_id}** (finished: the protocol completed)" in summary
    assert "- Angle control: 3.996 s" in summary
    rms = float(summary.split("RMS ")[1].split(" rad")[0])
    assert 0.0 < rms < 0.05
    t, *loops = panel.loop_plot.data
    assert len(t) == round(4.0 / SAMPLE_PERIOD_S)
    assert all(len(loop) == len(t) for loop in loops)
    assert not panel.download.disabled
    session = api.ok(api.get(f"/sessions/{control.session_id}"))
    assert session["protocol"]["phases"][0]["reference"]["levels_rad"] == [0.0, 0.05, 0.0]

    sent: list[tuple[str, bytes]] = []
    monkeypatch.setattr(
        context.client, "send_file_download", lambda name, content: sent.append((name, content))
    )
    click(panel.download)
    ((name, content),) = sent
    assert name == f"session-{control.session_id}-csv.zip"
    with zipfile.ZipFile(io.BytesIO(content)) as archive:
        (table,) = [n for n in archive.namelist() if n.endswith(".csv")]
        rows = archive.read(table).decode().splitlines()
    assert len(rows) - 1 == len(api.recording(control.session_id))  # a header, then each tick
