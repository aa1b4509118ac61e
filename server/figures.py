"""Figures of the simulation studies in the layout of the paper's Figs. 5-7."""

from __future__ import annotations

from pathlib import Path

import matplotlib as mpl

mpl.use("Agg")  # files only: no display on a station server or in CI

import matplotlib.pyplot as plt
import numpy as np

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
