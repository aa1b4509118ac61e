"""Identification of the Table I model from a simulated record: the nominal plant (continuous
or Euler arm) with a known parameter set is excited with a seeded PRBS on r_λ (muscle 1 alone,
muscle 2 alone, both), measured with seeded noise, and identified; each estimate must lie within
the stated tolerance of the truth, and poor records must give ``redo`` with the reason."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from control_core.identification import (
    PARAMETER_FIELDS,
    IdentificationResult,
    Verdict,
    identify_model,
    velocity_from_angle,
)
from control_core.identification.arm_fit import UNMODELLED_FIELDS
from control_core.identification.quality import NRMSE_GOOD, judge
from control_core.parameters import PRESETS, PlantParameters
from control_core.plant import NominalPlant
from tests.control_core.identification_records import SEGMENT_S, simulated_record

TABLE_1B = PRESETS["table-1b"].plant
PERTURBED = replace(
    TABLE_1B,
    Km_J=TABLE_1B.Km_J * 1.25,
    Rm_J=TABLE_1B.Rm_J * 0.75,
    ks1_J=TABLE_1B.ks1_J * 1.25,
    ks2_J=TABLE_1B.ks2_J * 1.25,
    theta_max1=TABLE_1B.theta_max1 * 0.8,
    a=0.75,
    b1=0.7,
    b2=0.55,
)
"""Table I(b) with every gain and pole moved by about 25 % (the gains) or 0.1 (the poles)."""

# Tolerances (relative unless absolute): the mechanics and the torque at rest are well
# determined, ks_i and θmax_i one by one less so (θmax_i lies far outside the excited angles,
# so only f_i near them, ks_i·(θmax_i − θ), is sharp).
MECHANICS_TOLERANCE = 0.03
TORQUE_AT_REST_TOLERANCE = 0.03
FACTOR_TOLERANCE = 0.08
POLE_TOLERANCE_A = 0.02
POLE_TOLERANCE_B = 0.01


def _assert_recovers(result: IdentificationResult, truth: PlantParameters) -> None:
    est = result.estimates
    for name in ("Km_J", "Rm_J"):
        assert est[name] == pytest.approx(getattr(truth, name), rel=MECHANICS_TOLERANCE), name
    for i, (ks, theta_max) in enumerate(
        ((truth.ks1_J, truth.theta_max1), (truth.ks2_J, truth.theta_max2)), start=1
    ):
        torque_at_rest = est[f"ks{i}_J"] * est[f"theta_max{i}"]
        assert torque_at_rest == pytest.approx(ks * theta_max, rel=TORQUE_AT_REST_TOLERANCE)
        assert est[f"ks{i}_J"] == pytest.approx(ks, rel=FACTOR_TOLERANCE)
        assert est[f"theta_max{i}"] == pytest.approx(theta_max, rel=FACTOR_TOLERANCE)
    assert est["a"] == pytest.approx(truth.a, abs=POLE_TOLERANCE_A)
    assert est["b1"] == pytest.approx(truth.b1, abs=POLE_TOLERANCE_B)
    assert est["b2"] == pytest.approx(truth.b2, abs=POLE_TOLERANCE_B)
    assert result.parameters is not None
    assert result.quality.nrmse is not None
    assert result.quality.nrmse < NRMSE_GOOD
    assert result.quality.verdict is Verdict.GOOD, result.quality.reason


@pytest.fixture(scope="module")
def table_1b_result() -> IdentificationResult:
    return identify_model(simulated_record(TABLE_1B))


def test_table_1b_is_recovered_from_a_continuous_arm(table_1b_result: IdentificationResult) -> None:
    _assert_recovers(table_1b_result, TABLE_1B)


def test_a_perturbed_subject_is_recovered() -> None:
    _assert_recovers(identify_model(simulated_record(PERTURBED, seed=11)), PERTURBED)


def test_the_euler_plant_is_recovered_from_the_angle_alone() -> None:
    """θ̇ derived by eq. (20) read backwards; the Euler arm is then the record's own model."""
    record = simulated_record(PERTURBED, arm="euler", seed=3, measured_velocity=False)
    _assert_recovers(identify_model(record, arm_model="euler"), PERTURBED)


def test_the_standard_errors_cover_the_errors(table_1b_result: IdentificationResult) -> None:
    """Each estimate lies within 3 of its standard errors of the truth (the covariance is
    inflated for the correlation of the residuals, so it is not optimistic)."""
    errors = table_1b_result.quality.standard_errors
    for name in ("Km_J", "Rm_J", "ks1_J", "theta_max1", "ks2_J", "theta_max2", "a"):
        deviation = abs(table_1b_result.estimates[name] - getattr(TABLE_1B, name))
        assert errors[name] > 0.0, name
        assert deviation <= 3.0 * errors[name], name


def test_the_held_out_traces_are_the_last_rows(table_1b_result: IdentificationResult) -> None:
    quality = table_1b_result.quality
    assert quality.n_fit + quality.n_validation == round(3 * SEGMENT_S / TABLE_1B.Ta)
    assert table_1b_result.validation_start == quality.n_fit
    assert table_1b_result.validation_theta.size == quality.n_validation
    assert table_1b_result.validation_simulated.size == quality.n_validation


def test_the_document_has_the_parameter_file_fields(table_1b_result: IdentificationResult) -> None:
    document = table_1b_result.to_dict()
    assert list(document) == [*PARAMETER_FIELDS, "quality", "unmodelled"]
    assert list(document["unmodelled"]) == list(UNMODELLED_FIELDS)
    assert document["Km_J"] == table_1b_result.estimates["Km_J"]
    assert document["quality"]["verdict"] == "good"
    assert 0.0 < document["quality"]["nrmse"] < NRMSE_GOOD
    low, high = document["quality"]["angle_range_rad"]
    fitted = table_1b_result.quality.n_fit
    record = simulated_record(TABLE_1B)
    assert (low, high) == (record.theta[:fitted].min(), record.theta[:fitted].max())
    assert low < -0.4  # the excitation swings the arm well out both ways
    assert high > 0.2


def test_invalid_lambda_rows_are_bridged_by_the_loop_model() -> None:
    record = simulated_record(TABLE_1B, seed=5)
    rng = np.random.default_rng(2)
    lost = rng.random(record.n_samples) < 0.05
    gappy = replace(record, lambda_hat1=np.where(lost, np.nan, record.lambda_hat1))
    _assert_recovers(identify_model(gappy), TABLE_1B)


def test_a_short_record_is_redo() -> None:
    result = identify_model(simulated_record(TABLE_1B, segment_s=8.0))
    assert result.quality.verdict is Verdict.REDO
    assert "too short (24.0 s < 30 s)" in result.quality.reason
    assert result.parameters is None
    assert result.to_dict()["Km_J"] is None


def test_a_record_without_muscle_2_is_redo() -> None:
    result = identify_model(simulated_record(TABLE_1B, segments=("1", "1")))
    assert result.quality.verdict is Verdict.REDO
    assert result.quality.reason.startswith("muscle 2 was not excited")
    assert result.parameters is None


def test_a_record_without_valid_lambda_of_muscle_1_is_redo() -> None:
    record = simulated_record(TABLE_1B)
    lost = replace(record, lambda_hat1=np.full(record.n_samples, np.nan))
    result = identify_model(lost)
    assert result.quality.verdict is Verdict.REDO
    assert result.quality.reason == (
        "the λ-loop of muscle 1 cannot be fitted: needs at least 3 valid samples"
    )


def test_an_implausible_estimate_is_redo_naming_the_parameter() -> None:
    """A subject stiffer than the plausible range (Km/J ≤ 44.2 1/s²) is identified as such."""
    stiff = replace(TABLE_1B, Km_J=60.0, Rm_J=12.0, ks1_J=12.0, ks2_J=8.0)
    result = identify_model(simulated_record(stiff, seed=13))
    # A stiff arm moves less under the same excitation: a looser tolerance than the others.
    assert result.estimates["Km_J"] == pytest.approx(60.0, rel=0.1)
    assert result.quality.verdict is Verdict.REDO
    assert result.quality.reason.startswith("implausible estimate: Km_J")
    assert result.parameters is None


def test_the_velocity_from_the_angle_is_the_euler_state() -> None:
    plant = NominalPlant(TABLE_1B, arm="euler")
    theta, theta_dot = [], []
    for k in range(50):
        theta.append(plant.arm.theta)
        theta_dot.append(plant.arm.theta_dot)
        plant.step(0.5 if k < 20 else 0.0, 0.0)
    derived = velocity_from_angle(np.asarray(theta), TABLE_1B.Ta)
    np.testing.assert_allclose(derived[:-1], theta_dot[:-1], atol=1e-12)


GOOD_ERRORS = {"Km_J": 0.02, "ks2_J": 0.05}
GOOD_LOOPS = {"b1": 0.95, "b2": 0.9}


@pytest.mark.parametrize(
    ("nrmse", "errors", "loops", "verdict", "reason"),
    [
        (0.05, GOOD_ERRORS, GOOD_LOOPS, Verdict.GOOD, "NRMSE 0.050 ≤ 0.15"),
        (0.2, GOOD_ERRORS, GOOD_LOOPS, Verdict.USABLE, "not good: NRMSE 0.200 > 0.15"),
        (0.05, {"Km_J": 0.02, "ks2_J": 0.2}, GOOD_LOOPS, Verdict.USABLE, "ks2_J standard error 20"),
        (0.05, GOOD_ERRORS, {"b1": 0.95, "b2": 0.6}, Verdict.USABLE, "λ-loop of b2 r² 0.60"),
        (0.4, GOOD_ERRORS, GOOD_LOOPS, Verdict.REDO, "misses the held-out angle (NRMSE 0.400"),
        (0.05, {"Km_J": 0.4, "ks2_J": 0.05}, GOOD_LOOPS, Verdict.REDO, "Km_J is poorly determined"),
        (0.05, GOOD_ERRORS, {"b1": 0.3, "b2": 0.9}, Verdict.REDO, "λ-loop of b1 is not first"),
    ],
)
def test_the_verdict_thresholds(
    nrmse: float,
    errors: dict[str, float],
    loops: dict[str, float],
    verdict: Verdict,
    reason: str,
) -> None:
    got, why = judge(nrmse, errors, loops)
    assert got is verdict
    assert reason in why


def test_a_theta_max_held_on_its_bound_is_at_best_usable() -> None:
    got, why = judge(0.05, GOOD_ERRORS, GOOD_LOOPS, ("theta_max2",))
    assert got is Verdict.USABLE
    assert why == "not good: theta_max2 held at the bound of its plausible range"
