"""``fes-station identify RECORDING.csv --out DIR``: the Table I model of a recorded session.

Reads the session export's CSV, identifies the model on its closed-loop rows
(control_core.identification; server.identification_output), writes DIR/identification.json
(``Km_J, Rm_J, theta_max1, theta_max2, ks1_J, ks2_J, a, b1, b2`` and ``quality``) and
DIR/identification.png (measured and simulated θ on the held-out rows), and prints the verdict.
Exit status 0 for a ``good`` or ``usable`` identification, 1 for ``redo``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

EXIT_OK = 0
EXIT_REDO = 1


def register(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "identify",
        help="identify the subject's model (Table I) from a recorded session",
        description="Identifies Km/J, Rm/J, theta_max_i, ks_i/J, a and b_i from a session's "
        "CSV export (its longest run of closed-loop rows): fit on the first part, judged by "
        "the free-run angle on the rest. Writes DIR/identification.json and "
        "DIR/identification.png; exits 1 when the verdict is 'redo'.",
    )
    parser.add_argument("recording", type=Path, metavar="RECORDING.csv", help="session CSV")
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
    parser.set_defaults(run=run_identify_command)


def run_identify_command(args: argparse.Namespace) -> int:
    from control_core.identification import Verdict, identify_model
    from server.identification_output import (
        read_recording_csv,
        select_rows,
        write_identification,
    )

    columns = read_recording_csv(args.recording)
    selected = select_rows(args.recording, columns, start_s=args.start, end_s=args.end)
    result = identify_model(selected.record, fit_fraction=args.fit_fraction, arm_model=args.arm)
    json_path, figure_path = write_identification(args.out, result, selected, str(args.recording))
    quality = result.quality
    print(f"wrote {json_path}" + ("" if figure_path is None else f" and {figure_path}"))
    print(f"verdict: {quality.verdict.value} — {quality.reason}")
    return EXIT_REDO if quality.verdict is Verdict.REDO else EXIT_OK
