"""``fes-station simulate session`` end to end, and its bad inputs."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from fes_station.cli import main

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
REQUIRED_COLUMNS = [
    "t", "phase", "theta", "theta_ref", "theta_nom", "Td", "T_est", "Tcc_d",
    "lambda_hat1", "lambda_hat2", "r_lambda1", "r_lambda2", "v1", "v2",
    "current_mA1", "current_mA2", "pulse_width_us1", "pulse_width_us2",
]  # fmt: skip


def test_default_session_writes_results_and_figures(tmp_path: Path, capsys) -> None:
    out = tmp_path / "session"
    args = ["simulate", "session", "--subject", "threshold_drift", "--duration", "100"]
    assert main([*args, "--eemg", "feature", "--seed", "4", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "RMS(theta - theta_nom)" in printed
    assert "identification: verdict " in printed
    assert "the controller used it" in printed
    with (out / "result.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert list(rows[0])[: len(REQUIRED_COLUMNS)] == REQUIRED_COLUMNS
    # The session ran under the supervisor: armed throughout, no fault latched.
    assert {row["armed"] for row in rows} == {"1"}
    assert {row["fault"] for row in rows} == {"0"}
    phases = [row["phase"] for row in rows]
    assert phases[0] == "lambda_range_calibration"
    assert "lambda_gain_tuning" in phases
    assert phases.count("identification") > 0.95 * 60.0 / 0.036
    assert phases.index("identification") < phases.index("angle_control")
    # 100 s: about 14 s of procedures, 60 s of identification, 8 s of rest, 18 s of control.
    assert phases.count("angle_control") > 15.0 / 0.036
    assert float(rows[-1]["t"]) == pytest.approx(len(rows) * 0.036, abs=1e-6)
    report = json.loads((out / "calibration.json").read_text())
    assert report["subject"] == "threshold_drift"
    identified = json.loads((out / "identification.json").read_text())
    assert identified["controller_model"] == "identified"
    assert identified["applied"] is True
    fields = ["Km_J", "Rm_J", "theta_max1", "theta_max2", "ks1_J", "ks2_J", "a", "b1", "b2"]
    assert all(isinstance(identified[name], float) for name in fields)
    assert identified["quality"]["verdict"] in ("good", "usable", "redo")
    assert (out / "identification.png").read_bytes()[:8] == PNG_SIGNATURE
    # ``fes-station identify`` on the CSV finds the same rows, those of the identification phase.
    again = tmp_path / "again"
    main(["identify", str(out / "result.csv"), "--out", str(again)])
    from_csv = json.loads((again / "identification.json").read_text())
    assert from_csv["source"]["first_row"] == identified["source"]["first_row"]
    assert from_csv["source"]["rows"] == identified["source"]["rows"]
    for name in fields:
        assert from_csv[name] == pytest.approx(identified[name], rel=1e-6)
    for muscle in ("muscle1", "muscle2"):
        assert 0.1 < report[muscle]["lambda_range"]["curve"]["threshold"] < 0.35
        assert report[muscle]["lambda_gain"] > 0.0
        assert len(report[muscle]["lambda_range"]["v"]) > 100  # the data it came from
    for name in ("angle", "lambda", "stimulation", "recruitment"):
        assert (out / f"{name}.png").read_bytes()[:8] == PNG_SIGNATURE


def test_the_model_flag_chooses_what_the_controller_uses(tmp_path: Path, capsys) -> None:
    out = tmp_path / "fixed"
    args = ["simulate", "session", "--duration", "85", "--eemg", "feature", "--model", "table-1b"]
    assert main([*args, "--out", str(out)]) == 0
    assert "the controller used table-1b" in capsys.readouterr().out
    identified = json.loads((out / "identification.json").read_text())
    assert identified["controller_model"] == "table-1b"
    assert identified["applied"] is False


def test_protocol_file_drives_the_session(tmp_path: Path) -> None:
    protocol = tmp_path / "protocol.toml"
    protocol.write_text(
        """
[[phases]]
kind = "lambda_range_calibration"
[[phases]]
kind = "lambda_gain_tuning"
[[phases]]
kind = "torque_control"
duration_s = 4
Td = { shape = "sine", amplitude = 0.2, frequency_hz = 0.5 }
Tcc_d = 0.05
"""
    )
    out = tmp_path / "out"
    code = main(
        ["simulate", "session", "--protocol", str(protocol), "--eemg", "feature", "--out", str(out)]
    )
    assert code == 0
    with (out / "result.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    torque = [row for row in rows if row["phase"] == "torque_control"]
    assert len(torque) == round(4 / 0.036)
    assert max(float(row["Td"]) for row in torque) > 0.15


BAD = {
    "unknown preset": (["--subject", "martian"], "martian", ""),
    "bad subject field": (["--subject", "{subject}"], "{subject}", "mechanics.Km_J_s2"),
    "unknown phase kind": (["--protocol", "{protocol}"], "{protocol}", "phases[0].kind"),
    "bad protocol json": (["--protocol", "{broken}"], "{broken}:2", ""),
    "overlong phase": (["--protocol", "{overlong}"], "{overlong}", "phases[0].duration_s"),
    "stored profile": (["--protocol", "{stored}"], "{stored}", "phases[0].reference"),
    "missing protocol": (["--protocol", "{missing}"], "{missing}", ""),
    "bad duration": (["--duration", "-5"], "--duration", ""),
    "missing model file": (["--model", "{missing}"], "{missing}", ""),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_session_input(case: str, tmp_path: Path, capsys) -> None:
    files = {
        "subject": tmp_path / "subject.toml",
        "protocol": tmp_path / "protocol.json",
        "broken": tmp_path / "broken.json",
        "missing": tmp_path / "missing.json",
        "overlong": tmp_path / "overlong.json",
        "stored": tmp_path / "stored.json",
    }
    files["subject"].write_text("[mechanics]\nKm_J_s2 = -1.0\n")
    files["protocol"].write_text(json.dumps({"phases": [{"kind": "nap", "duration_s": 1}]}))
    files["broken"].write_text('{"phases":\n  [,]}\n')
    files["overlong"].write_text(json.dumps({"phases": [{"kind": "rest", "duration_s": 1e308}]}))
    stored = {"kind": "angle_control", "duration_s": 1, "reference": {"profile": "fig7"}}
    files["stored"].write_text(json.dumps({"phases": [stored]}))
    names = {key: str(path) for key, path in files.items()}
    flags, where, field = BAD[case]
    out = tmp_path / "never"
    argv = ["simulate", "session", *(flag.format(**names) for flag in flags), "--out", str(out)]
    assert main(argv) == 2
    message = capsys.readouterr().err.strip()
    assert message.startswith("fes-station: error: ")
    assert where.format(**names) in message
    if field:
        assert field in message
    assert not out.exists()
