"""``fes-station devices``: emulate and check end to end, bad input, --help."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from devices import emulator_registry
from devices.emulator_registry import EMULATORS, ROLES, start_emulators, stop_emulators
from fes_station.cli import build_parser, main


def test_emulate_all_prints_one_line_per_emulator(capsys) -> None:
    assert main(["devices", "emulate", "--all", "--duration", "1"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == len(EMULATORS)
    for line in lines:
        role, name, port = line.split(" ")
        assert ROLES[name] == role
        assert port.startswith("/dev/")


def test_emulate_stops_on_sigterm() -> None:
    process = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys; from fes_station.cli import main; sys.exit(main())",
            "devices",
            "emulate",
            "razor",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert process.stdout is not None
        line = process.stdout.readline()  # printed once the emulator serves its pty
        assert line.startswith("imu razor /dev/")
        process.terminate()
        assert process.wait(timeout=5) == 0
    finally:
        process.kill()
        process.wait()


def test_emulate_all_with_a_subject_starts_one_emulator_per_role(capsys) -> None:
    argv = ["devices", "emulate", "--all", "--subject", "nominal", "--seed", "2"]
    assert main([*argv, "--duration", "0.5"]) == 0
    captured = capsys.readouterr()
    lines = [line.split(" ") for line in captured.out.splitlines()]
    assert sorted(role for role, _, _ in lines) == ["angle_encoder", "emg", "imu", "stimulator"]
    assert ["stimulator", "rehastim2"] in [line[:2] for line in lines]
    assert "note: rehastim1 skipped: the subject follows rehastim2" in captured.err


def test_emulate_publishes_stable_links_to_its_ports_and_removes_them_on_exit(
    tmp_path: Path, capsys
) -> None:
    ports = tmp_path / "ports"
    argv = ["devices", "emulate", "razor", "emg", "--duration", "0.5", "--link-dir", str(ports)]
    assert main(argv) == 0
    lines = [line.split(" ") for line in capsys.readouterr().out.splitlines()]
    assert [line[:3] for line in lines] == [
        ["imu", "razor", str(ports / "imu")],
        ["emg", "emg", str(ports / "emg")],
    ]
    assert all(pty.startswith("/dev/") for *_, pty in lines)
    assert list(ports.iterdir()) == []  # the links went with the emulators


def test_a_link_dir_that_is_a_file_is_one_line_and_exit_2(tmp_path: Path, capsys) -> None:
    in_the_way = tmp_path / "ports"
    in_the_way.write_text("")
    assert main(["devices", "emulate", "razor", "--link-dir", str(in_the_way)]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith(f"fes-station: error: --link-dir: {in_the_way}: cannot create it")


def test_emulate_help_says_how_a_station_file_survives_a_restart(capsys) -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["devices", "emulate", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--link-dir DIR" in text
    assert "still works after the emulators restart" in text


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["devices", "emulate", "--all", "--subject", "nobody"], "unknown preset 'nobody'"),
        (
            ["devices", "emulate", "rehastim1", "rehastim2", "--subject", "nominal"],
            "--subject follows one stimulator",
        ),
        (["devices", "emulate"], "or give --all"),
        (["devices", "emulate", "--all", "razor"], "or give --all"),
        (["devices", "emulate", "foo"], "unknown emulator 'foo'"),
        (["devices", "emulate", "razor", "--duration", "0"], "--duration must be > 0"),
        (["devices", "check", "missing.toml"], "cannot read"),
        (["devices", "check", "x.toml", "--timeout", "0"], "--timeout must be > 0"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(argv: list[str], message: str, capsys) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert message in err[0]


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_check_against_running_emulators_exits_0(tmp_path: Path, capsys) -> None:
    running = start_emulators(["rehastim2", "emg", "razor", "angle"], seed=2)
    ports = {item.role: item.port for item in running}
    try:
        config = _write(
            tmp_path / "station.toml",
            f"""
[stimulator]
driver = "sciencemode2"
port = "{ports["stimulator"]}"
[emg]
driver = "framed-emg:generic-emg-int24-2ch-4k"
port = "{ports["emg"]}"
[imu]
driver = "razor"
port = "{ports["imu"]}"
[angle_encoder]
driver = "framed-angle:generic-angle-encoder-int16-200hz"
port = "{ports["angle_encoder"]}"
""",
        )
        assert main(["devices", "check", str(config)]) == 0
    finally:
        stop_emulators(running)
    out = capsys.readouterr().out.splitlines()
    assert out == [
        f"stimulator: ready (sciencemode2 on {ports['stimulator']})",
        f"emg: ready (framed-emg:generic-emg-int24-2ch-4k on {ports['emg']})",
        f"imu: ready (razor on {ports['imu']})",
        f"angle_encoder: ready (framed-angle:generic-angle-encoder-int16-200hz on "
        f"{ports['angle_encoder']})",
    ]


def test_check_a_silent_and_a_missing_port_exits_1(tmp_path: Path, capsys) -> None:
    master, slave = os.openpty()  # a port that exists but where nothing answers
    silent = os.ttyname(slave)
    try:
        config = _write(
            tmp_path / "station.toml",
            f"""
[imu]
driver = "razor"
port = "{silent}"
[angle_encoder]
driver = "framed-angle:generic-angle-encoder-int16-200hz"
port = "/dev/does-not-exist"
""",
        )
        assert main(["devices", "check", str(config), "--timeout", "0.5"]) == 1
    finally:
        os.close(master)
        os.close(slave)
    captured = capsys.readouterr()
    assert captured.err.splitlines() == [
        f"imu: absent: no answer on {silent} within 0.5 s — is the Razor connected and powered?",
        captured.err.splitlines()[1],
    ]
    assert captured.err.splitlines()[1].startswith(
        "angle_encoder: absent: Cannot open /dev/does-not-exist"
    )
    assert "stimulator: simulated" in captured.out


@pytest.mark.parametrize("argv", [["devices"], ["devices", "emulate"], ["devices", "check"]])
def test_every_devices_command_has_help(argv: list[str], capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args([*argv, "--help"])
    assert exit_info.value.code == 0
    assert "usage: fes-station devices" in capsys.readouterr().out


def test_emulate_runs_the_stimulus_clock_off_the_hosts_with_clock_ppm(capsys, monkeypatch) -> None:
    recorded: list[object] = []

    def recording_start(names, **kwargs):
        recorded.append(kwargs["options"])
        return start_emulators(names, **kwargs)

    monkeypatch.setattr(emulator_registry, "start_emulators", recording_start)
    argv = ["devices", "emulate", "rehastim2", "emg", "razor", "--clock-ppm", "-150"]
    assert main([*argv, "--duration", "0.2"]) == 0
    assert len(capsys.readouterr().out.splitlines()) == 3
    # The stimulator and the EMG amplifier (the stimulus clock) drift; the IMU does not.
    assert recorded == [{"rehastim2": {"clock_ppm": -150.0}, "emg": {"clock_ppm": -150.0}}]


@pytest.mark.parametrize("ppm", ["1001", "-5000", "nan"])
def test_emulate_refuses_an_impossible_clock_ppm(capsys, ppm: str) -> None:
    assert main(["devices", "emulate", "emg", "--clock-ppm", ppm, "--duration", "0.1"]) == 2
    assert "--clock-ppm must be within ±1000" in capsys.readouterr().err
