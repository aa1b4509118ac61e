"""``fes-station simulate``: the studies end to end, and every kind of bad input."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from control_core.parameters import PRESETS, parameter_set_to_mapping
from devices.simulated import load_subject_config
from fes_station.cli import build_parser, command_paths, main

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
Ta = 0.036


def _read(path: Path) -> dict[str, np.ndarray]:
    with path.open() as handle:
        rows = list(csv.reader(handle))
    header, body = rows[0], np.asarray(rows[1:], dtype=float)
    return {name: body[:, i] for i, name in enumerate(header)}


def _assert_outputs(out: Path, columns: list[str]) -> dict[str, np.ndarray]:
    assert (out / "figure.png").read_bytes()[:8] == PNG_SIGNATURE
    with (out / "result.csv").open() as handle:
        assert next(csv.reader(handle)) == columns
    return _read(out / "result.csv")


# The columns the issue specifies, spelled out so that a rename fails here.
TORQUE_COLUMNS = ["k", "t", "Td", "Tcc_d", "T", "Tcc", "r_lambda1", "r_lambda2"]
TORQUE_COLUMNS += ["r_lambda1_demand", "r_lambda2_demand", "theta", "theta_dot"]
ANGLE_COLUMNS = ["k", "t", "theta_ref", "theta", "theta_nom", "Td", "T", "Tcc"]
ANGLE_COLUMNS += ["r_lambda1", "r_lambda2"]


def test_torque_study_with_and_without_the_extension(tmp_path: Path, capsys) -> None:
    assert main(["simulate", "torque-study", "--out", str(tmp_path / "ext")]) == 0
    extended = _assert_outputs(tmp_path / "ext", TORQUE_COLUMNS)
    assert "max |T(k+2) - Td(k)|" in capsys.readouterr().out
    assert np.max(np.abs(extended["T"][2:] - extended["Td"][:-2])) <= 1e-9
    assert (
        main(["simulate", "torque-study", "--no-extension", "--out", str(tmp_path / "plain")]) == 0
    )
    plain = _assert_outputs(tmp_path / "plain", TORQUE_COLUMNS)
    assert np.max(np.abs(plain["T"][2:] - plain["Td"][:-2])) > 0.15
    assert plain["r_lambda1_demand"].min() < 0.0 <= plain["r_lambda1"].min()
    np.testing.assert_array_equal(extended["k"], np.arange(len(extended["k"])))


def test_torque_study_reads_a_reference_on_the_grid_sample_for_sample(tmp_path: Path) -> None:
    n = 120
    t = np.arange(n) * Ta
    Td = 0.3 * np.sin(2 * np.pi * 0.5 * t)
    Tcc_d = np.full(n, 0.05)
    reference = tmp_path / "ref.csv"
    np.savetxt(
        reference,
        np.column_stack([t, Td, Tcc_d]),
        delimiter=",",
        header="t,Td,Tcc_d",
        comments="",
        fmt="%.12g",
    )
    out = tmp_path / "out"
    argv = ["simulate", "torque-study", "--reference", str(reference), "--params", "table-1b"]
    assert main([*argv, "--plant", "continuous", "--r-max", "inf", "--out", str(out)]) == 0
    result = _assert_outputs(out, TORQUE_COLUMNS)
    np.testing.assert_allclose(result["Td"], Td, rtol=0, atol=1e-12)
    np.testing.assert_allclose(result["t"], t, atol=1e-12)
    assert np.max(np.abs(result["T"][2:] - result["Td"][:-2])) < 5e-3  # continuous plant


def test_torque_study_holds_an_off_grid_reference(tmp_path: Path) -> None:
    reference = tmp_path / "ref.csv"
    reference.write_text("t,Td,Tcc_d\n0,0,0\n0.1,0.2,0\n0.5,-0.1,0.05\n1.0,0,0\n")
    out = tmp_path / "out"
    assert main(["simulate", "torque-study", "--reference", str(reference), "--out", str(out)]) == 0
    result = _read(out / "result.csv")
    assert len(result["t"]) == 28  # 0 .. 0.972 s
    expected = np.select([result["t"] < 0.1 - 1e-9, result["t"] < 0.5 - 1e-9], [0.0, 0.2], -0.1)
    np.testing.assert_array_equal(result["Td"][: len(expected)], expected)


def test_parameter_file_is_used(tmp_path: Path) -> None:
    params = parameter_set_to_mapping(PRESETS["table-1a"]) | {"Km_J": 6.0}
    path = tmp_path / "subject.json"
    path.write_text(json.dumps(params, indent=2))
    out = tmp_path / "out"
    assert main(["simulate", "torque-study", "--params", str(path), "--out", str(out)]) == 0
    result = _read(out / "result.csv")
    stock = tmp_path / "stock"
    assert main(["simulate", "torque-study", "--out", str(stock)]) == 0
    assert np.max(np.abs(result["theta"] - _read(stock / "result.csv")["theta"])) > 1e-3


def test_angle_study_default_and_with_a_reference(tmp_path: Path, capsys) -> None:
    out = tmp_path / "default"
    assert main(["simulate", "angle-study", "--params", "table-1b", "--out", str(out)]) == 0
    result = _assert_outputs(out, ANGLE_COLUMNS)
    assert "RMS(theta - theta_nom)" in capsys.readouterr().out
    rms = np.sqrt(np.mean((result["theta"] - result["theta_nom"]) ** 2))
    assert rms < 0.02
    assert np.abs(result["theta_ref"]).max() == pytest.approx(0.2)

    reference = tmp_path / "steps.csv"
    reference.write_text("t,theta_ref\n0,0\n1,0.1\n4,0\n")
    common = ["simulate", "angle-study", "--params", "table-1b", "--reference", str(reference)]
    common += ["--tcc", "0.1", "--plant", "continuous"]
    assert main([*common, "--out", str(tmp_path / "matched")]) == 0
    matched = _read(tmp_path / "matched" / "result.csv")
    assert matched["theta_ref"].max() == 0.1
    assert matched["Tcc"][-10:].min() == pytest.approx(0.1, abs=0.005)  # co-contraction held
    assert abs(matched["theta"][int(3.9 / Ta)] - 0.1) < 0.005
    stiffer = tmp_path / "stiffer.json"  # the real arm 20 % stiffer than the model
    stiffer.write_text(json.dumps(parameter_set_to_mapping(PRESETS["table-1b"]) | {"Km_J": 5.3}))
    assert main([*common, "--plant-params", str(stiffer), "--out", str(tmp_path / "stiff")]) == 0
    mismatched = _read(tmp_path / "stiff" / "result.csv")
    assert np.max(np.abs(mismatched["theta"] - matched["theta"])) > 2e-3  # another plant ...
    assert abs(mismatched["theta"][int(3.9 / Ta)] - 0.1) < 0.01  # ... still brought to the step


def test_demo_says_where_its_output_went(tmp_path: Path, capsys) -> None:
    assert main(["simulate", "demo", "--out", str(tmp_path)]) == 0
    assert str(tmp_path.resolve()) in capsys.readouterr().out
    for name in ("torque-without-extension", "torque-with-extension", "angle"):
        assert (tmp_path / name / "figure.png").read_bytes()[:8] == PNG_SIGNATURE


BAD_REFERENCES = {
    "missing column": ("t,Td\n0,0\n", 1, "Tcc_d"),
    "unknown column": ("t,Td,Tcc_d,Tx\n0,0,0,0\n", 1, "Tx"),
    "non-increasing t": ("t,Td,Tcc_d\n0,0,0\n0.036,0,0\n0.036,0.1,0\n", 4, "t"),
    "NaN": ("t,Td,Tcc_d\n0,0,0\n0.036,nan,0\n", 3, "Td"),
    "infinity": ("t,Td,Tcc_d\n0,0,0\n0.036,0,inf\n", 3, "Tcc_d"),
    "negative co-contraction": ("t,Td,Tcc_d\n0,0,-0.1\n", 2, "Tcc_d"),
    "not a number": ("t,Td,Tcc_d\n0,zero,0\n", 2, "Td"),
    "short row": ("t,Td,Tcc_d\n0,0\n", 2, ""),
    "no rows": ("t,Td,Tcc_d\n", 2, ""),
}


@pytest.mark.parametrize("case", sorted(BAD_REFERENCES))
def test_bad_torque_reference(case: str, tmp_path: Path, capsys) -> None:
    text, line, field = BAD_REFERENCES[case]
    path = tmp_path / "ref.csv"
    path.write_text(text)
    _assert_rejected(
        ["simulate", "torque-study", "--reference", str(path)],
        tmp_path,
        capsys,
        f"{path}:{line}",
        field,
    )


BAD_PARAMETERS = {
    "out of range": ({"a": 1.2}, "a"),
    "wrong sign": ({"theta_max2": 0.5}, "theta_max2"),
    "unknown": ({"Jm": 1.0}, "Jm"),
    "controller": ({"Tr": -0.3}, "Tr"),
    "implausible": ({"Km_J": 1e308}, "Km_J"),
    "another period": ({"Ta": 0.01}, "Ta"),
}


@pytest.mark.parametrize("case", sorted(BAD_PARAMETERS))
def test_bad_parameter_file(case: str, tmp_path: Path, capsys) -> None:
    change, field = BAD_PARAMETERS[case]
    path = tmp_path / "params.json"
    path.write_text(json.dumps(parameter_set_to_mapping(PRESETS["table-1a"]) | change, indent=2))
    line = next(
        i for i, text in enumerate(path.read_text().splitlines(), 1) if f'"{field}"' in text
    )
    _assert_rejected(
        ["simulate", "torque-study", "--params", str(path)],
        tmp_path,
        capsys,
        f"{path}:{line}",
        field,
    )


def test_invalid_json_names_the_line(tmp_path: Path, capsys) -> None:
    path = tmp_path / "params.json"
    path.write_text('{\n  "Km_J": 4.0,\n  "Rm_J": ,\n}\n')
    _assert_rejected(
        ["simulate", "torque-study", "--params", str(path)], tmp_path, capsys, f"{path}:3", ""
    )


@pytest.mark.parametrize("kind", ["missing", "directory", "binary"])
def test_unreadable_files(kind: str, tmp_path: Path, capsys) -> None:
    path = tmp_path / "ref.csv"
    if kind == "directory":
        path.mkdir()
    elif kind == "binary":
        path.write_bytes(b"\xff\xfe\x00t,Td")
    _assert_rejected(
        ["simulate", "torque-study", "--reference", str(path)], tmp_path, capsys, str(path), ""
    )
    _assert_rejected(
        ["simulate", "angle-study", "--params", str(path.with_suffix(".json"))],
        tmp_path,
        capsys,
        str(path.with_suffix(".json")),
        "",
    )


def test_unknown_preset(tmp_path: Path, capsys) -> None:
    _assert_rejected(
        ["simulate", "torque-study", "--params", "table-2"], tmp_path, capsys, "table-2", ""
    )


def test_angle_reference_outside_the_workspace(tmp_path: Path, capsys) -> None:
    path = tmp_path / "ref.csv"
    path.write_text("t,theta_ref\n0,0\n1,0.6\n")  # theta_max1 = 0.52 for Table I(a)
    _assert_rejected(
        ["simulate", "angle-study", "--reference", str(path)],
        tmp_path,
        capsys,
        f"{path}:3",
        "theta_ref",
    )


@pytest.mark.parametrize(
    ("flags", "field"),
    [
        (["torque-study", "--r-max", "-1"], "--r-max"),
        (["torque-study", "--r-max", "nan"], "--r-max"),
        (["angle-study", "--tcc", "-0.1"], "--tcc"),
        (["angle-study", "--tcc", "inf"], "--tcc"),
    ],
)
def test_bad_flags(flags: list[str], field: str, tmp_path: Path, capsys) -> None:
    _assert_rejected(["simulate", *flags], tmp_path, capsys, field, "")


def _assert_rejected(argv: list[str], tmp_path: Path, capsys, where: str, field: str) -> None:
    out = tmp_path / "never"
    assert main([*argv, "--out", str(out)]) == 2
    message = capsys.readouterr().err.strip()
    assert message.startswith("fes-station: error: ")
    assert len(message.splitlines()) == 1
    assert where in message
    if field:
        assert f"field '{field}'" in message
    assert not out.exists(), "nothing may be written on bad input"


@pytest.mark.parametrize("path", command_paths(build_parser()), ids=" ".join)
def test_every_command_has_help(path: tuple[str, ...], capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main([*path, "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith("usage: fes-station")
    assert len(text.splitlines()) >= 3


def test_console_script_runs() -> None:
    script = Path(sys.executable).with_name("fes-station")
    result = subprocess.run(
        [str(script), "simulate", "--help"], capture_output=True, text=True, check=False
    )
    assert result.returncode == 0
    assert "torque-study" in result.stdout


def test_presets_lists_every_shipped_subject(capsys) -> None:
    assert main(["simulate", "presets"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) >= 5
    names = [line.split()[0] for line in lines]
    for required in ("nominal", "strong_fatigue", "threshold_drift", "noisy_emg", "weak_posterior"):
        assert required in names
    for line, name in zip(lines, names, strict=True):
        assert len(line) > len(name) + 10  # a description follows the name
        assert load_subject_config(name).name == name
