"""``fes-station serve``: the station's API and clinician UI on simulated or real devices."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "serve",
        help="run the station's API and clinician UI",
        description="Run the REST/WebSocket API and the viser clinician UI of this station "
        "until SIGINT or SIGTERM (which stop stimulation first). The database is migrated on "
        "start. Devices are all simulated unless --devices names a station file.",
    )
    parser.add_argument("--host", help="interface to bind the API to (default 127.0.0.1)")
    parser.add_argument("--port", type=int, help="port of the API (default 8000)")
    parser.add_argument(
        "--ui-host", help="interface to bind the clinician UI to (default 127.0.0.1)"
    )
    parser.add_argument("--ui-port", type=int, help="port of the clinician UI (default 8080)")
    parser.add_argument(
        "--data-dir", type=Path, help="data directory (default: FES_DATA_DIR, else ./var)"
    )
    parser.add_argument(
        "--database-url",
        help="SQLAlchemy URL of the database (default: FES_DATABASE_URL, else data-dir's SQLite)",
    )
    parser.add_argument(
        "--devices", type=Path, metavar="CONFIG", help="station TOML file (default: simulated)"
    )
    parser.set_defaults(run=run_serve_command)


_OPTION_OF = {"http_port": "--port", "viser_port": "--ui-port"}


def run_serve_command(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from control_core.errors import ParameterError
    from devices.interfaces import DeviceError
    from devices.station import DEFAULT_CONFIG, StationConfigError, load_station_config
    from fes_station.serve import serve
    from server.cli.devices import EXIT_DEVICE_FAILED
    from server.input_error import InputError
    from server.private_files import make_files_private
    from server.settings import settings_from_cli

    # Before the settings, which may create the data directory: everything the station writes
    # (the database and its journal, exports) is its account's alone.
    make_files_private()
    try:
        settings = settings_from_cli(
            {
                "host": args.host,
                "ui_host": args.ui_host,
                "http_port": args.port,
                "viser_port": args.ui_port,
                "data_dir": args.data_dir,
                "database_url": args.database_url,
            }
        )
    except ValidationError as error:
        first = error.errors()[0]
        field = ".".join(str(part) for part in first["loc"]) or "settings"
        option = _OPTION_OF.get(field, f"--{field.replace('_', '-')}")
        raise ParameterError(option, first["msg"]) from None
    try:
        devices = DEFAULT_CONFIG if args.devices is None else load_station_config(args.devices)
    except StationConfigError as error:
        raise InputError(args.devices, str(error)) from None
    try:
        return serve(settings, devices)
    except DeviceError as error:  # a device that cannot start: its one line, as devices check
        print(f"fes-station: error: {error}", file=sys.stderr)
        return EXIT_DEVICE_FAILED
