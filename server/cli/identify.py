"""``fes-station identify RECORDING.csv|--session ID --out DIR``: the Table I model of a recorded
session.

Reads the session export's CSV (or, with ``--session``, the same rows of the session's recording
in the station's database: server.services.session_identification), identifies the model on its
closed-loop rows (control_core.identification; server.identification_output), writes
DIR/identification.json (``Km_J, Rm_J, theta_max1, theta_max2, ks1_J, ks2_J, a, b1, b2`` and
``quality``) and DIR/identification.png (measured and simulated θ on the held-out rows), and
prints the verdict. Exit status 0 for a ``good`` or ``usable`` identification, 1 for ``redo``.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from server.cli.database import add_database_options

if TYPE_CHECKING:
    from server.identification_output import SelectedRows

EXIT_OK = 0
EXIT_REDO = 1


def register(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "identify",
        help="identify the subject's model (Table I) from a recorded session",
        description="Identifies Km/J, Rm/J, theta_max_i, ks_i/J, a and b_i from a session's "
        "CSV export (its longest run of closed-loop rows): fit on the first part, judged by "
        "the free-run angle on the rest. Writes DIR/identification.json and "
        "DIR/identification.png; exits 1 when the verdict is 'redo'. Saves nothing in the "
        "database (POST /api/v1/sessions/{id}/identification does).",
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument(
        "recording", type=Path, nargs="?", metavar="RECORDING.csv", help="session CSV"
    )
    source.add_argument(
        "--session", type=int, metavar="ID", help="an ended session in the station's database"
    )
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    parser.add_argument("--start", type=float, metavar="S", help="ignore rows before t = S")
    parser.add_argument("--end", type=float, metavar="S", help="ignore rows after t = S")
    parser.add_argument(
        "--fit-fraction",
        type=float,
        default=0.7,
        metavar="F",
        help="share of the rows fitted; the rest judges the fit (default 0.7)",
    )
    parser.add_argument(
        "--arm",
        choices=("continuous", "euler"),
        default="continuous",
        help="arm model simulated: continuous (a subject) or euler (the Euler nominal plant)",
    )
    add_database_options(parser)
    parser.set_defaults(run=run_identify_command)


def run_identify_command(args: argparse.Namespace) -> int:
    from control_core.identification import Verdict, identify_model
    from server.identification_output import (
        PHASE_COLUMN,
        read_recording_csv,
        select_rows,
        write_identification,
    )

    selected: SelectedRows
    if args.session is None:
        columns = read_recording_csv(args.recording)
        selected = select_rows(
            args.recording,
            columns,
            start_s=args.start,
            end_s=args.end,
            phases=columns.get(PHASE_COLUMN),
        )
        source = str(args.recording)
    else:
        selected = _session_rows(args)
        source = f"session {args.session}"
    result = identify_model(selected.record, fit_fraction=args.fit_fraction, arm_model=args.arm)
    json_path, figure_path = write_identification(args.out, result, selected, source)
    quality = result.quality
    print(f"wrote {json_path}" + ("" if figure_path is None else f" and {figure_path}"))
    print(f"verdict: {quality.verdict.value} — {quality.reason}")
    return EXIT_REDO if quality.verdict is Verdict.REDO else EXIT_OK


def _session_rows(args: argparse.Namespace) -> SelectedRows:
    """The rows of ``--session`` in the station's database (a ParameterError on ``--session``
    for an unknown, open or unrecorded session)."""
    from control_core.errors import ParameterError
    from server.cli.database import station_database
    from server.db.errors import NotFoundError
    from server.services.errors import StateConflictError
    from server.services.session_identification import session_rows

    try:
        with station_database(args) as db:
            return session_rows(db, args.session, start_s=args.start, end_s=args.end).selected
    except (NotFoundError, StateConflictError) as error:
        raise ParameterError("--session", str(error)) from None
