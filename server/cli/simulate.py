"""``fes-station simulate``: the paper's simulation studies (Sec. VI) from the shell."""

from __future__ import annotations

import argparse
import math
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING

from control_core.errors import ParameterError
from control_core.parameters import PRESETS

if TYPE_CHECKING:
    from control_core.linearizing import LinearizerOptions
    from control_core.parameters import ParameterSet, PlantParameters
    from control_core.references import Reference
    from control_core.studies import StudyResult
    from devices.simulated import SubjectConfig
    from server.simulation import ModelChoice

PRESET_HELP = f"a preset ({', '.join(sorted(PRESETS))}) or a JSON file of named fields"


def register(commands: argparse._SubParsersAction) -> None:
    group = commands.add_parser(
        "simulate", help="run simulation studies", description="Run simulation studies."
    )
    studies = group.add_subparsers(dest="study", required=True, metavar="STUDY")

    torque = studies.add_parser(
        "torque-study",
        help="linearizer on the nominal plant (paper, Figs. 5-6)",
        description="Td and Tcc_d drive the linearizing controller on the nominal plant of "
        "Sec. III, both starting at rest. Writes DIR/result.csv and DIR/figure.png.",
    )
    _add_common(torque)
    torque.add_argument(
        "--reference", type=Path, help="CSV with columns t,Td,Tcc_d (default: like Figs. 5-6)"
    )
    torque.add_argument(
        "--no-extension", action="store_true", help="only clip negative r (Fig. 5 baseline)"
    )
    torque.set_defaults(run=run_torque_command)

    angle = studies.add_parser(
        "angle-study",
        help="joint-angle controller on the linearizer (paper, Fig. 7)",
        description="The joint-angle controller of Sec. V on the linearizer (extension on) on "
        "the nominal plant. Writes DIR/result.csv and DIR/figure.png.",
    )
    _add_common(angle)
    angle.add_argument(
        "--plant-params",
        metavar="PRESET|FILE",
        help="parameters of the simulated plant, if not those the controller was designed on",
    )
    angle.add_argument(
        "--reference", type=Path, help="CSV with columns t,theta_ref (default: steps like Fig. 7)"
    )
    angle.add_argument(
        "--tcc", type=float, default=0.0, metavar="X", help="desired co-contraction Tcc_d (>= 0)"
    )
    angle.set_defaults(run=run_angle_command)

    session = studies.add_parser(
        "session",
        help="a closed-loop session on a virtual subject",
        description="Runs a session on the virtual subject with simulated devices and a "
        "virtual clock: by default lambda-range calibration and lambda-gain tuning of both "
        "muscles, a 60 s identification of the subject's model, then angle control of steps "
        "and a slow sine with a co-contraction change, controlled with the identified model. "
        "Writes DIR/result.csv (one row per tick), DIR/calibration.json, "
        "DIR/identification.json and figures.",
    )
    session.add_argument(
        "--subject",
        default="nominal",
        metavar="PRESET|FILE",
        help="a preset (see 'presets') or a TOML/JSON file",
    )
    session.add_argument("--protocol", type=Path, metavar="FILE", help="a protocol (JSON or TOML)")
    session.add_argument(
        "--duration",
        type=float,
        default=150.0,
        metavar="S",
        help="simulated seconds at most (default 150)",
    )
    session.add_argument(
        "--model",
        default="identified",
        metavar="identified|truth|table-1a|table-1b|FILE",
        help="what the controller uses: 'identified' (default: Table I(b) until the "
        "identification phase, then the model identified there), 'truth' (the virtual "
        "subject's own parameters), a preset, or a JSON file of named fields",
    )
    session.add_argument(
        "--eemg",
        choices=("raw", "feature"),
        default="raw",
        help="raw: synthesise and process every eEMG frame; feature: lambda-hat = lambda + noise",
    )
    session.add_argument("--seed", type=int, default=1, metavar="N", help="random seed (default 1)")
    session.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    session.set_defaults(run=run_session_command)

    presets = studies.add_parser(
        "presets",
        help="list the virtual subjects",
        description="The shipped virtual-subject presets, one per line: name, then what it "
        "stresses. Use a name (or a TOML/JSON file of the same fields) with --subject.",
    )
    presets.set_defaults(run=run_presets_command)

    demo = studies.add_parser(
        "demo",
        help="both studies with their defaults, with and without the extension",
        description="Runs the torque study with and without the extension and the angle "
        "study, and says where the results went.",
    )
    demo.add_argument("--out", type=Path, default=Path("var/demo"), metavar="DIR")
    demo.set_defaults(run=run_demo_command)


def _add_common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--params", default="table-1a", metavar="PRESET|FILE", help=PRESET_HELP)
    parser.add_argument(
        "--plant",
        choices=("euler", "continuous"),
        default="euler",
        help="arm model of the simulated plant (default: euler, the design model)",
    )
    parser.add_argument(
        "--r-max",
        type=float,
        default=1.0,
        metavar="X",
        help="upper bound of the recruitment references (default 1; 'inf' allowed)",
    )
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")


def _options(args: argparse.Namespace, *, extension: bool) -> LinearizerOptions:
    from control_core.linearizing import LinearizerOptions

    try:
        return LinearizerOptions(extension=extension, r_max=args.r_max)
    except ParameterError as error:
        raise ParameterError("--r-max", error.reason) from None


def run_torque_command(args: argparse.Namespace) -> int:
    from control_core.references import default_torque_reference, to_sample_grid
    from control_core.studies import TORQUE_STUDY_COLUMNS
    from server.figures import torque_study_figure
    from server.study_inputs import ColumnRule, load_parameter_set, read_reference_csv

    params = load_parameter_set(args.params)
    options = _options(args, extension=not args.no_extension)
    Ta = params.plant.Ta
    if args.reference is None:
        reference = default_torque_reference(Ta)
    else:
        t, signals = read_reference_csv(
            args.reference, [ColumnRule("Td"), ColumnRule("Tcc_d", minimum=0.0)]
        )
        reference = to_sample_grid(t, signals, Ta)
    result = _torque_study(params.plant, reference, options, args.plant)
    title = "extended linearizing controller" if options.extension else "without the extension"
    _write(args.out, result, TORQUE_STUDY_COLUMNS)
    torque_study_figure(result.columns, args.out / "figure.png", title=title, Ta=Ta)
    _report_torque(args.out, result)
    return 0


def _torque_study(
    plant: PlantParameters, reference: Reference, options: LinearizerOptions, arm: str
) -> StudyResult:
    from control_core.studies import run_torque_study

    return run_torque_study(
        plant,
        reference.t,
        reference.signals["Td"],
        reference.signals["Tcc_d"],
        options=options,
        arm=arm,
    )


def run_angle_command(args: argparse.Namespace) -> int:
    import numpy as np

    from control_core.references import default_angle_reference, to_sample_grid
    from control_core.studies import ANGLE_STUDY_COLUMNS
    from server.figures import angle_study_figure
    from server.study_inputs import ColumnRule, load_parameter_set, read_reference_csv

    params = load_parameter_set(args.params)
    plant = load_parameter_set(args.plant_params).plant if args.plant_params else params.plant
    options = _options(args, extension=True)
    if not (math.isfinite(args.tcc) and args.tcc >= 0.0):
        raise ParameterError(
            "--tcc", f"must be a finite co-contraction torque >= 0, got {args.tcc}"
        )
    Ta = params.plant.Ta
    if args.reference is None:
        reference = default_angle_reference(Ta)
    else:
        low = max(params.plant.theta_max2, plant.theta_max2)
        high = min(params.plant.theta_max1, plant.theta_max1)
        rule = ColumnRule("theta_ref", minimum=low, maximum=high, open_interval=True)
        t, signals = read_reference_csv(args.reference, [rule])
        reference = to_sample_grid(t, signals, Ta)
    result = _angle_study(params, plant, reference, options, args.plant, args.tcc)
    _write(args.out, result, ANGLE_STUDY_COLUMNS)
    angle_study_figure(result.columns, args.out / "figure.png", title="joint-angle control")
    columns = result.columns
    rms = float(np.sqrt(np.mean((columns["theta"] - columns["theta_nom"]) ** 2)))
    print(f"wrote {args.out / 'result.csv'} and {args.out / 'figure.png'}")
    print(f"RMS(theta - theta_nom) = {rms:.4f} rad over {len(columns['t'])} samples")
    return 0


def _angle_study(
    params: ParameterSet,
    plant: PlantParameters,
    reference: Reference,
    options: LinearizerOptions,
    arm: str,
    Tcc_d: float,
) -> StudyResult:
    from control_core.studies import run_angle_study

    return run_angle_study(
        params,
        plant,
        reference.t,
        reference.signals["theta_ref"],
        Tcc_d=Tcc_d,
        options=options,
        arm=arm,
    )


def run_session_command(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from control_core.signals import SAMPLE_PERIOD_S
    from server.input_error import InputError
    from server.session_output import write_session
    from server.simulation import run_session, session_protocol, tracking_rms
    from server.study_inputs import load_subject, read_protocol

    subject = load_subject(args.subject)
    if not (math.isfinite(args.duration) and args.duration > 0.0):
        raise ParameterError(
            "--duration", f"must be a positive number of seconds, got {args.duration}"
        )
    model = _model_choice(subject, args.model)
    mapping = read_protocol(args.protocol) if args.protocol is not None else None
    try:
        protocol = session_protocol(
            subject, mapping, args.duration, model=model.initial(), identify=True
        )
    except ParameterError as error:
        if args.protocol is None:
            raise
        raise InputError(args.protocol, error.reason, field=error.field) from None
    total = min(protocol.ticks, round(args.duration / SAMPLE_PERIOD_S))
    with tqdm(total=total, unit="tick", desc=f"session on {subject.name}", leave=False) as bar:
        result = run_session(
            subject,
            seed=args.seed,
            eemg_mode=args.eemg,
            protocol=protocol,
            duration_s=args.duration,
            model=model,
            progress=lambda n: bar.update(n - bar.n),
        )
    write_session(args.out, result)
    rms = tracking_rms(result)
    written = (
        "calibration.json, identification.json" if result.identifications else ("calibration.json")
    )
    print(f"wrote {args.out / 'result.csv'}, {written} and figures in {args.out}")
    for found in result.identifications:
        quality = found.result.quality
        print(
            f"identification: verdict {quality.verdict.value} ({quality.reason}); "
            + ("the controller used it" if found.applied else f"the controller used {model.name}")
        )
    print(
        f"{len(result.phases)} ticks ({len(result.phases) * SAMPLE_PERIOD_S:.1f} s simulated); "
        f"RMS(theta - theta_nom) in angle control = {rms:.4f} rad"
    )
    if result.failure:
        print(f"the protocol stopped early: {result.failure}")
        return 1
    return 0


def _model_choice(subject: SubjectConfig, name: str) -> ModelChoice:
    """``--model``: identified, truth, a preset or a parameter file."""
    from server.simulation import IDENTIFIED, TRUTH, model_choice
    from server.study_inputs import load_parameter_set

    if name in (IDENTIFIED, TRUTH, *PRESETS):
        return model_choice(subject, name)
    return model_choice(subject, name, load_parameter_set(name))


def run_presets_command(_args: argparse.Namespace) -> int:
    from devices.simulated import list_presets

    entries = list_presets()
    width = max(len(name) for name, _ in entries)
    for name, description in entries:
        print(f"{name:<{width}}  {description}")
    return 0


def run_demo_command(args: argparse.Namespace) -> int:
    from control_core.linearizing import LinearizerOptions
    from control_core.references import default_angle_reference, default_torque_reference
    from control_core.studies import ANGLE_STUDY_COLUMNS, TORQUE_STUDY_COLUMNS
    from server.figures import angle_study_figure, torque_study_figure

    params = PRESETS["table-1a"]
    Ta = params.plant.Ta
    torque_reference = default_torque_reference(Ta)
    for name, extension in (("torque-without-extension", False), ("torque-with-extension", True)):
        out = args.out / name
        result = _torque_study(
            params.plant, torque_reference, LinearizerOptions(extension=extension), "euler"
        )
        _write(out, result, TORQUE_STUDY_COLUMNS)
        title = "extended linearizing controller" if extension else "without the extension"
        torque_study_figure(result.columns, out / "figure.png", title=title, Ta=Ta)
        _report_torque(out, result)
    subject = PRESETS["table-1b"]
    out = args.out / "angle"
    result = _angle_study(
        subject, subject.plant, default_angle_reference(Ta), LinearizerOptions(), "continuous", 0.0
    )
    _write(out, result, ANGLE_STUDY_COLUMNS)
    angle_study_figure(result.columns, out / "figure.png", title="joint-angle control")
    print(f"wrote {out / 'result.csv'} and {out / 'figure.png'}")
    print(f"demo output is in {args.out.resolve()}")
    return 0


def _write(out: Path, result: StudyResult, names: tuple[str, ...]) -> None:
    import numpy as np

    out.mkdir(parents=True, exist_ok=True)
    table = np.column_stack([result.columns[name] for name in names])
    formats = ["%d", *(["%.17g"] * (len(names) - 1))]
    np.savetxt(
        out / "result.csv", table, fmt=formats, delimiter=",", header=",".join(names), comments=""
    )


def _report_torque(out: Path, result: StudyResult) -> None:
    import numpy as np

    columns = result.columns
    error = np.abs(columns["T"][2:] - columns["Td"][:-2])
    feasible = result.feasible[:-2]
    cases = ", ".join(f"{case} {count}" for case, count in sorted(Counter(result.cases).items()))
    print(f"wrote {out / 'result.csv'} and {out / 'figure.png'}")
    print(f"max |T(k+2) - Td(k)| = {error.max():.3g} overall", end="")
    if feasible.any():
        print(f", {error[feasible].max():.3g} where feasible", end="")
    print(f" ({feasible.mean():.1%} of samples feasible); cases: {cases}")
