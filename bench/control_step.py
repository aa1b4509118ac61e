"""Timing of the control core: one linearizer + joint-angle-controller step, and the torque study.

Prints the median and p99 of one control step (joint-angle controller, then linearizer, as in
each tick of the angle study), the same for the plant step alone as a baseline measured in the
same run, and the simulated seconds per wall second of the default torque study.

    .venv/bin/python bench/control_step.py [--ticks N] [--repeats R]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from tqdm import tqdm

from control_core.joint_angle import make_angle_controller
from control_core.linearizing import LinearizingController
from control_core.parameters import PRESETS
from control_core.plant import NominalPlant
from control_core.references import default_angle_reference, default_torque_reference
from control_core.studies import run_torque_study


def _percentiles(samples_ns: list[int]) -> tuple[float, float]:
    array = np.asarray(samples_ns, dtype=float) / 1e3
    return float(np.median(array)), float(np.percentile(array, 99))


def time_control_steps(ticks: int) -> tuple[list[int], list[int]]:
    """Per-tick cost of (angle controller + linearizer) and of the plant step (baseline)."""
    subject = PRESETS["table-1b"]
    plant = NominalPlant(subject.plant, arm="continuous")
    linearizer = LinearizingController(subject.plant)
    controller = make_angle_controller(subject.plant, subject.controller)
    reference = default_angle_reference(subject.plant.Ta).signals["theta_ref"]
    control_ns: list[int] = []
    plant_ns: list[int] = []
    achieved = None
    clock = time.perf_counter_ns
    for k in tqdm(range(ticks), desc="control steps", unit="tick", leave=False):
        now = plant.sample()
        start = clock()
        command = controller.step(float(reference[k % len(reference)]), now.theta, achieved)
        out = linearizer.step(command.Td, 0.0, now.theta, now.theta_dot)
        middle = clock()
        plant.step(out.r1, out.r2)
        end = clock()
        achieved = out.T_achievable
        control_ns.append(middle - start)
        plant_ns.append(end - middle)
    return control_ns, plant_ns


def time_torque_study(repeats: int) -> float:
    """Simulated seconds per wall second of the default torque study (best of ``repeats``)."""
    params = PRESETS["table-1a"].plant
    reference = default_torque_reference(params.Ta)
    signals = reference.signals
    simulated_s = len(reference) * params.Ta
    best = float("inf")
    for _ in tqdm(range(repeats), desc="torque study", unit="run", leave=False):
        start = time.perf_counter()
        run_torque_study(params, reference.t, signals["Td"], signals["Tcc_d"])
        best = min(best, time.perf_counter() - start)
    return simulated_s / best


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--ticks", type=int, default=50_000, help="control steps to time")
    parser.add_argument("--repeats", type=int, default=20, help="runs of the torque study")
    args = parser.parse_args()
    control_ns, plant_ns = time_control_steps(args.ticks)
    control_median, control_p99 = _percentiles(control_ns)
    plant_median, plant_p99 = _percentiles(plant_ns)
    speed = time_torque_study(args.repeats)
    print(f"control step (angle controller + linearizer), {args.ticks} ticks:")
    print(f"  median {control_median:7.2f} us   p99 {control_p99:7.2f} us")
    print("baseline: nominal plant step (continuous arm), same run:")
    print(f"  median {plant_median:7.2f} us   p99 {plant_p99:7.2f} us")
    print(f"  control / plant median ratio {control_median / plant_median:5.2f}")
    print(f"budget: Ta = 36 ms; the control step uses {control_p99 / 36_000:.3%} of it at p99")
    print(
        f"torque study (default profile, table-1a, best of {args.repeats} runs): "
        f"{speed:,.0f} simulated s per wall s"
    )


if __name__ == "__main__":
    main()
