"""Figures of the simulation studies in the layout of the paper's Figs. 5-7."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib as mpl

mpl.use("Agg")  # files only: no display on a station server or in CI

import matplotlib.pyplot as plt
import numpy as np

if TYPE_CHECKING:  # figures draw results; they do not run sessions
    from server.simulation import SessionResult

_DPI = 130


def _save(fig: plt.Figure, path: Path) -> None:
    fig.savefig(path, dpi=_DPI)
    plt.close(fig)  # figures are made in loops: free each one


def _finish(axes: plt.Axes, ylabel: str) -> None:
    """Label, legend outside on the right (it never hides a curve), light grid."""
    axes.set_ylabel(ylabel)
    axes.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0))
    axes.grid(alpha=0.3)


def torque_study_figure(
    columns: dict[str, np.ndarray], path: Path, *, title: str, Ta: float
) -> None:
    """Figs. 5/6: desired vs actual torques above, actuation variables below.

    T(k+2) answers Td(k), so the desired torques are also drawn shifted by two samples: where
    the linearizer is exact, T lies on that dashed line.
    """
    t = columns["t"]
    fig, (top, bottom) = plt.subplots(2, 1, sharex=True, figsize=(9.0, 6.0), layout="constrained")
    top.plot(t, columns["Td"], color="tab:blue", lw=1.0, label=r"$T_d$")
    top.plot(t + 2 * Ta, columns["Td"], color="tab:blue", lw=0.8, ls=":", label=r"$T_d(k-2)$")
    top.plot(t, columns["T"], color="tab:red", lw=1.2, label=r"$T$")
    top.plot(t, columns["Tcc_d"], color="tab:green", lw=1.0, label=r"$T_{cc,d}$")
    top.plot(t, columns["Tcc"], color="tab:orange", lw=1.2, label=r"$T_{cc}$")
    _finish(top, "normalised torques [1/s²]")
    top.set_title(title)

    bottom.plot(t, columns["r_lambda1"], color="tab:purple", lw=1.2, label=r"$r_{\lambda 1}$")
    bottom.plot(t, columns["r_lambda2"], color="tab:brown", lw=1.2, label=r"$r_{\lambda 2}$")
    bottom.plot(
        t, columns["r_lambda1_demand"], color="tab:purple", lw=0.8, ls="--", label="demanded 1"
    )
    bottom.plot(
        t, columns["r_lambda2_demand"], color="tab:brown", lw=0.8, ls="--", label="demanded 2"
    )
    bottom.axhline(0.0, color="black", lw=0.6)
    _finish(bottom, "actuation variables")
    bottom.set_xlabel("time [s]")
    _save(fig, path)


def angle_study_figure(columns: dict[str, np.ndarray], path: Path, *, title: str) -> None:
    """Fig. 7: joint angle with reference and nominal response; torques; actuation variables."""
    t = columns["t"]
    fig, (angle, torque, actuation) = plt.subplots(
        3, 1, sharex=True, figsize=(9.0, 7.5), layout="constrained"
    )
    angle.plot(t, columns["theta_ref"], color="black", lw=0.8, ls="--", label=r"$\vartheta_{ref}$")
    angle.plot(t, columns["theta_nom"], color="tab:green", lw=1.2, label=r"$\vartheta_{nom}$")
    angle.plot(t, columns["theta"], color="tab:red", lw=1.2, label=r"$\vartheta$")
    _finish(angle, "joint angle [rad]")
    angle.set_title(title)

    torque.plot(t, columns["Td"], color="tab:blue", lw=1.0, label=r"$T_d$")
    torque.plot(t, columns["T"], color="tab:red", lw=1.0, label=r"$T$")
    torque.plot(t, columns["Tcc"], color="tab:orange", lw=1.0, label=r"$T_{cc}$")
    _finish(torque, "normalised torques [1/s²]")

    actuation.plot(t, columns["r_lambda1"], color="tab:purple", lw=1.0, label=r"$r_{\lambda 1}$")
    actuation.plot(t, columns["r_lambda2"], color="tab:brown", lw=1.0, label=r"$r_{\lambda 2}$")
    _finish(actuation, "actuation variables")
    actuation.set_xlabel("time [s]")
    _save(fig, path)


_PHASE_COLOURS = {
    "lambda_range_calibration": "#fde2c4",
    "lambda_gain_tuning": "#fff3b0",
    "angle_control": "#ffffff",
    "torque_control": "#e4f1e1",
    "rest": "#e6e6e6",
}


def _shade_phases(axes: plt.Axes, t: np.ndarray, phases: list[str]) -> None:
    """Background colour per phase, so the eye finds calibration, control and rest."""
    start = 0
    for i in range(1, len(phases) + 1):
        if i == len(phases) or phases[i] != phases[start]:
            end = t[i] if i < len(t) else t[-1]
            axes.axvspan(t[start], end, color=_PHASE_COLOURS.get(phases[start], "white"), lw=0)
            start = i


def session_figures(result: SessionResult, out: Path) -> None:
    """angle.png, lambda.png, stimulation.png and recruitment.png of a simulated session."""
    columns, phases = result.columns, result.phases
    t = columns["t"]

    fig, (angle, torque) = plt.subplots(
        2, 1, sharex=True, figsize=(10.0, 6.5), layout="constrained"
    )
    for axes in (angle, torque):
        _shade_phases(axes, t, phases)
    angle.plot(t, columns["theta_ref"], color="black", lw=0.8, ls="--", label=r"$\vartheta_{ref}$")
    angle.plot(t, columns["theta_nom"], color="tab:green", lw=1.2, label=r"$\vartheta_{nom}$")
    angle.plot(t, columns["theta"], color="tab:red", lw=1.0, label=r"$\vartheta$")
    angle.set_title(f"angle tracking: subject '{result.subject.name}'")
    _finish(angle, "joint angle [rad]")
    torque.plot(t, columns["Td"], color="tab:blue", lw=0.8, label=r"$T_d$")
    torque.plot(t, columns["true_T"], color="tab:red", lw=0.8, label=r"$T$ (subject)")
    torque.plot(t, columns["Tcc_d"], color="tab:green", lw=1.0, label=r"$T_{cc,d}$")
    torque.plot(t, columns["true_Tcc"], color="tab:orange", lw=0.8, label=r"$T_{cc}$ (subject)")
    _finish(torque, "torques [1/s²]")
    torque.set_xlabel("time [s]")
    _save(fig, out / "angle.png")

    fig, axes_pair = plt.subplots(2, 1, sharex=True, figsize=(10.0, 6.5), layout="constrained")
    for muscle, axes in zip((1, 2), axes_pair, strict=True):
        _shade_phases(axes, t, phases)
        axes.plot(t, columns[f"r_lambda{muscle}"], color="black", lw=0.8, label=r"$r_\lambda$")
        axes.plot(
            t, columns[f"lambda_hat{muscle}"], color="tab:blue", lw=0.8, label=r"$\hat\lambda$"
        )
        axes.plot(
            t,
            columns[f"true_lambda{muscle}"],
            color="tab:red",
            lw=0.8,
            ls=":",
            label=r"$\lambda$ (subject)",
        )
        axes.plot(
            t, columns[f"fitness{muscle}"], color="tab:gray", lw=0.8, label="fitness (subject)"
        )
        axes.set_title(f"lambda tracking, muscle {muscle}")
        _finish(axes, "recruitment")
    axes_pair[1].set_xlabel("time [s]")
    _save(fig, out / "lambda.png")

    fig, (intensity, width) = plt.subplots(
        2, 1, sharex=True, figsize=(10.0, 6.0), layout="constrained"
    )
    for axes in (intensity, width):
        _shade_phases(axes, t, phases)
    intensity.plot(t, columns["v1"], color="tab:purple", lw=0.8, label="$v_1$")
    intensity.plot(t, columns["v2"], color="tab:brown", lw=0.8, label="$v_2$")
    intensity.set_title("stimulation")
    _finish(intensity, "intensity v")
    width.plot(t, columns["stim_pulse_width_us1"], color="tab:purple", lw=0.8, label="channel 1")
    width.plot(t, columns["stim_pulse_width_us2"], color="tab:brown", lw=0.8, label="channel 2")
    _finish(width, "pulse width sent [µs]")
    width.set_xlabel("time [s]")
    _save(fig, out / "stimulation.png")

    fig, axes_pair = plt.subplots(1, 2, figsize=(10.0, 4.2), layout="constrained")
    for muscle, axes in zip((1, 2), axes_pair, strict=True):
        calibration = result.results.muscle(muscle).lambda_range
        axes.set_title(f"recruitment curve, muscle {muscle}")
        axes.set_xlabel("intensity v")
        if calibration is None:
            axes.text(0.5, 0.5, "no calibration", ha="center", transform=axes.transAxes)
            continue
        v = np.asarray(calibration.v)
        feature = np.asarray([np.nan if f is None else f for f in calibration.feature])
        axes.plot(
            v,
            [calibration.normalise(f) for f in feature],
            ".",
            ms=3,
            color="tab:gray",
            label="measured",
        )
        grid = np.linspace(0.0, max(1.0, float(v.max())), 300)
        axes.plot(
            grid, calibration.curve.values(grid), color="tab:red", lw=1.5, label="fitted rc(v)"
        )
        axes.axvline(calibration.curve.threshold, color="tab:red", lw=0.6, ls=":")
        axes.axvline(calibration.curve.saturation, color="tab:red", lw=0.6, ls=":")
        axes.set_ylabel("normalised recruitment")
        axes.legend(fontsize="small", loc="upper left")
        axes.grid(alpha=0.3)
    _save(fig, out / "recruitment.png")
