"""The command line starts at once: its parser and every ``--help`` load none of the heavy
modules a command uses (those are imported when the command runs), and ``serve`` answers its
health check before it imports the API, the database's migrations or its devices."""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from fes_station.cli import build_parser, command_paths
from tests import budgets
from tests.server.loopback import free_port
from tests.waiting import wait_until

#: Top-level packages the parser must not load: each costs from 0.1 s to seconds to import.
HEAVY_PACKAGES = ("scipy", "matplotlib", "viser", "fastapi", "sqlalchemy", "uvicorn", "numpy")
FES_STATION = Path(sys.executable).with_name("fes-station")

# Builds the parser, asks every command for --help (output discarded), then prints the
# heavy modules and emulator modules that are loaded by then.
_PROBE = """
import contextlib, io, json, sys
from fes_station.cli import build_parser, command_paths
heavy = set(sys.argv[1:])
for path in command_paths(build_parser()):
    with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):
        build_parser().parse_args([*path, "--help"])
print(json.dumps(sorted(
    name for name in sys.modules
    if name.split(".")[0] in heavy
    or (name.startswith("devices.") and name.endswith("emulator"))
)))
"""


def _loaded_after_every_help(preamble: str = "") -> list[str]:
    result = subprocess.run(
        [sys.executable, "-c", preamble + _PROBE, *HEAVY_PACKAGES],
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(result.stdout)


def test_parser_and_every_help_load_no_heavy_module() -> None:
    assert _loaded_after_every_help() == []


def test_the_probe_sees_a_heavy_import() -> None:
    loaded = _loaded_after_every_help("import sqlalchemy.orm, devices.framed.angle_emulator\n")
    assert "sqlalchemy.orm" in loaded
    assert "numpy" in loaded  # the angle encoder's emulator computes with it
    assert "devices.framed.angle_emulator" in loaded


#: What serve imports only once it listens: the API, the ORM and Alembic, the device stack.
SERVE_LATER_PACKAGES = ("fastapi", "starlette", "alembic", "numpy", "scipy", "viser", "matplotlib")

# Runs `fes-station serve` up to the call that starts the server, then prints the heavy modules
# loaded by then (the serve command's own imports, its settings and its station file).
_SERVE_PROBE = """
import json, sys
import fes_station.serve
from fes_station.cli import main
heavy = set(sys.argv[2:])
def loaded(*_args, **_kwargs):
    print(json.dumps(sorted(
        name for name in sys.modules
        if name.split(".")[0] in heavy or name == "sqlalchemy.orm"
        or (name.startswith("devices.") and name.endswith(("emulator", "rig")))
    )))
    return 0
fes_station.serve.serve = loaded
sys.exit(main(["serve", "--data-dir", sys.argv[1]]))
"""


def test_serve_imports_no_api_migration_or_device_stack_before_it_listens(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-c", _SERVE_PROBE, str(tmp_path / "var"), *SERVE_LATER_PACKAGES],
        capture_output=True,
        text=True,
        check=True,
    )
    assert json.loads(result.stdout) == []


@pytest.mark.timing
@pytest.mark.parametrize("path", command_paths(build_parser()), ids=" ".join)
def test_help_answers_within_budget(path: tuple[str, ...]) -> None:
    def once() -> float:
        start = time.perf_counter()
        subprocess.run([str(FES_STATION), *path, "--help"], capture_output=True, check=True)
        return time.perf_counter() - start

    assert statistics.median(once() for _ in range(3)) <= budgets.HELP_REPLY_S


SERVE_DEADLINE_S = 60.0
"""Bound on waiting for a start that misses the budget, so the failure says by how much."""


def _serve_answer_s(data_dir: Path) -> float:
    """Seconds from starting ``fes-station serve`` until ``/health`` answers (any status)."""
    api_port, ui_port = free_port(), free_port()
    command = [
        str(FES_STATION), "serve", "--port", str(api_port), "--ui-port", str(ui_port),
        "--data-dir", str(data_dir),
    ]  # fmt: skip
    start = time.perf_counter()
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:

        def answers() -> bool:
            try:
                httpx.get(f"http://127.0.0.1:{api_port}/api/v1/health", timeout=1.0)
            except httpx.TransportError:
                return False  # not listening yet
            return True

        wait_until(answers, SERVE_DEADLINE_S, what="serve to answer /health")
        return time.perf_counter() - start
    finally:
        process.terminate()
        process.wait(SERVE_DEADLINE_S)


@pytest.mark.timing
def test_serve_answers_health_within_budget(tmp_path: Path) -> None:
    answers_s = [_serve_answer_s(tmp_path / f"var{run}") for run in range(3)]
    assert statistics.median(answers_s) <= budgets.SERVE_HEALTH_ANSWER_S, answers_s
