"""``fes-station serve`` in a subprocess on free loopback ports, as a person starts it."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx

from server.settings import DATABASE_FILENAME
from tests.server.loopback import free_port
from tests.waiting import wait_until

START_DEADLINE_S = 60.0
"""Bound on serve printing its pages and answering its health check: a few seconds, tens on
a loaded host (the e2e test of the emulated station saw more than 30 s at load 9)."""

FES_STATION = [
    sys.executable, "-c", "import sys; from fes_station.cli import main; sys.exit(main())",
]  # fmt: skip
"""The ``fes-station`` command, run by this interpreter (whatever is on the PATH)."""


@dataclass
class Served:
    """A running ``fes-station serve`` process and what it printed."""

    process: subprocess.Popen[str]
    api_port: int
    ui_port: int
    data_dir: Path
    lines: list[str]

    @property
    def database_url(self) -> str:
        return f"sqlite:///{self.data_dir / DATABASE_FILENAME}"

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.api_port}"

    def printed(self, text: str) -> bool:
        return any(line.startswith(text) for line in self.lines)


@contextmanager
def serving(tmp_path: Path, station_id: str, devices: Path | None = None) -> Iterator[Served]:
    """``fes-station serve`` on free ports with its data in ``tmp_path / "var"`` (and the
    station file ``devices``, default: simulated), answering its health check; killed if left
    running."""
    api_port, ui_port = free_port(), free_port()
    data_dir = tmp_path / "var"
    command = [
        *FES_STATION,
        "serve", "--port", str(api_port), "--ui-port", str(ui_port), "--data-dir", str(data_dir),
    ]  # fmt: skip
    if devices is not None:
        command += ["--devices", str(devices)]
    env = {**os.environ, "FES_STATION_ID": station_id}
    process = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
    )
    served = Served(process, api_port, ui_port, data_dir, [])

    def read_stdout() -> None:
        assert process.stdout is not None
        served.lines.extend(process.stdout)

    threading.Thread(target=read_stdout, daemon=True).start()
    try:
        wait_until(lambda: served.printed("Clinician UI:"), START_DEADLINE_S, what="serve to start")

        def answers() -> bool:
            try:
                return httpx.get(f"{served.base_url}/api/v1/health").status_code == 200
            except httpx.TransportError:
                return False  # uvicorn is still binding

        wait_until(answers, START_DEADLINE_S, what="the health check")
        yield served
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
