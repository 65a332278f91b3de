"""Calibration of the non-local coefficients: it recovers the model that made the data."""

import dataclasses
import math

import numpy as np
import pytest

from rheology import AnisotropicRheology, MuICoefficients, MuIRheology, NonlocalCoefficients, NonlocalRheology
from solver import LinearVolumeFraction
from solver.fluidity_calibration import (
    PAPER_STOPPING_LAW,
    NonlocalCalibration,
    StoppingObservation,
    calibrate_nonlocal,
    fit_start,
    fit_stopping_law,
    synthetic_observation,
)

CLOSURE = LinearVolumeFraction(0.588, 0.15)
TRUE = NonlocalCoefficients(nonlocal_amplitude=0.6, base_fluidity_length=1.2)
LOCAL = AnisotropicRheology()


def _observation(model, theta, mass, label):
    return synthetic_observation(model, theta, mass, CLOSURE, n_elements=60, label=label)


def test_calibration_recovers_the_generating_coefficients():
    model = NonlocalRheology(LOCAL, TRUE)
    runs = [_observation(model, theta, mass, f"{theta}-{mass}") for theta, mass in ((24, 9.0), (26, 7.0), (26, 14.0))]
    stopping = [StoppingObservation(t, model.stopping_height(t), 0.1) for t in (24.0, 26.0)]
    # the data's own resolution for the fit's solves (the default 200 elements cost 3× more)
    fit = calibrate_nonlocal(runs, LOCAL, CLOSURE, stopping, n_elements=60,
                             initial=NonlocalCoefficients(nonlocal_amplitude=0.9, base_fluidity_length=0.5))
    # noise-free data made by the same solver: the optimum is the truth up to the solver's
    # tolerance, far below these bounds
    assert fit.coefficients.nonlocal_amplitude == pytest.approx(0.6, rel=1e-3)
    assert fit.coefficients.base_fluidity_length == pytest.approx(1.2, rel=1e-2)
    assert fit.rms < 1e-4
    assert all(abs(run.flow_rate_error) < 1e-3 and run.profile_error < 1e-3 for run in fit.runs)
    # ℓ_b fixed: A alone is fitted, and the misfit shows
    fixed = calibrate_nonlocal(runs, LOCAL, CLOSURE, stopping, n_elements=60, initial=TRUE,
                               fixed_base_fluidity_length=0.0)
    assert fixed.coefficients.base_fluidity_length == 0.0 and fixed.rms > 10 * fit.rms


def test_joint_fit_recovers_the_friction_law_and_the_nonlocal_coefficients():
    # data of a non-local model whose local friction law is not the one the fit starts from
    true_local = MuIRheology(MuICoefficients(theta1_deg=20.5, theta2_deg=35.0, I0=0.45))
    model = NonlocalRheology(true_local, TRUE)
    runs = [_observation(model, theta, mass, f"{theta}-{mass}")
            for theta, mass in ((22, 24.0), (25, 9.0), (28, 12.0))]
    start = MuIRheology(MuICoefficients(theta1_deg=20.2, theta2_deg=36.5, I0=0.5))
    fit = calibrate_nonlocal(runs, start, CLOSURE, n_elements=60, fit_friction=True,
                             initial=NonlocalCoefficients(nonlocal_amplitude=0.7, base_fluidity_length=1.0))
    found = fit.model.local.coefficients
    # noise-free data of the same solver: the truth, up to the solver's tolerance
    assert found.theta1_deg == pytest.approx(20.5, abs=1e-2)
    assert found.theta2_deg == pytest.approx(35.0, abs=5e-2)
    assert found.I0 == pytest.approx(0.45, rel=1e-2)
    assert fit.coefficients.nonlocal_amplitude == pytest.approx(0.6, rel=1e-2)
    assert fit.fitted_friction == MuIRheology.friction_coefficients
    assert set(fit.errors) == {"nonlocal_amplitude", "base_fluidity_length", "theta1_deg", "theta2_deg", "I0"}
    assert all(run.profile_error < 1e-3 for run in fit.runs)
    # the stored form gives back the fitted model, given the local model it started from
    again = NonlocalCalibration.from_dict(fit.to_dict(), start)
    assert again.model.local == fit.model.local and again.coefficients == fit.coefficients
    with pytest.raises(ValueError, match="other local coefficients"):
        NonlocalCalibration.from_dict(fit.to_dict(), true_local)
    # ... and the start of another fit from this one (chute calibrate --nonlocal-start)
    initial, local = fit_start({"nonlocal": fit.to_dict()}, start, fit_friction=True)
    assert initial == fit.coefficients and local == fit.model.local
    assert fit_start(fit.to_dict(), start, fit_friction=False) == (fit.coefficients, start)
    with pytest.raises(ValueError, match="around the 'mu-i' model, not 'anisotropic'"):
        fit_start(fit.to_dict(), LOCAL, fit_friction=True)


def test_calibration_refuses_bad_input():
    with pytest.raises(ValueError, match="no DEM runs"):
        calibrate_nonlocal([], LOCAL, CLOSURE)
    with pytest.raises(ValueError, match="closure must be"):
        calibrate_nonlocal([object()], LOCAL, 0.58)

    class Bare:  # a local model that does not name its friction coefficients
        name = "bare"

    with pytest.raises(ValueError, match="friction_coefficients"):
        calibrate_nonlocal([object()], Bare(), CLOSURE, fit_friction=True)


def test_eq2_fit_through_three_stopping_heights():
    law = PAPER_STOPPING_LAW
    heights = [StoppingObservation(t, float(law.height(t)), 0.2) for t in (22.0, 24.0, 26.0)]
    fit = fit_stopping_law(heights)
    np.testing.assert_allclose(fit.height([22.0, 24.0, 26.0]), [h.height for h in heights], rtol=1e-6)
    assert fit.height(17.0) == math.inf and fit.height(40.0) == 0.0
    with pytest.raises(ValueError, match="three"):
        fit_stopping_law(heights[:2])


def test_a_stored_fit_is_found_again_after_last_bit_differences_only():
    # the same calibration on another CPU differs in the last bits of the local coefficients
    # and of numpy's sums: the key must not; a real change of the problem must change it
    from solver.fluidity_calibration import fit_key

    model = NonlocalRheology(LOCAL, TRUE)
    runs = [_observation(model, 26, 7.0, "a"), _observation(model, 24, 9.0, "b")]
    key = fit_key(runs, LOCAL, CLOSURE, [])
    c = LOCAL.coefficients
    nudged = AnisotropicRheology(dataclasses.replace(c, theta1_star_deg=c.theta1_star_deg * (1 + 4e-16),
                                                     I0_star=float(np.nextafter(c.I0_star, 1.0))))
    moved_obs = [dataclasses.replace(runs[0], mass=runs[0].mass * (1 + 1e-15)), runs[1]]
    closure = LinearVolumeFraction(CLOSURE.nu_0 * (1 + 1e-15), CLOSURE.slope)
    assert fit_key(moved_obs, nudged, closure, []) == key
    changed = AnisotropicRheology(dataclasses.replace(c, theta1_star_deg=c.theta1_star_deg * (1 + 1e-4)))
    assert fit_key(runs, changed, CLOSURE, []) != key
    assert fit_key(runs[:1], LOCAL, CLOSURE, []) != key
    assert fit_key(runs, LOCAL, CLOSURE, [StoppingObservation(24.0, 3.0, 0.2)]) != key
    assert fit_key(runs, LOCAL, CLOSURE, [], stopping_weight=2.0) != key
    assert fit_key(runs, LOCAL, CLOSURE, [], initial=TRUE) != key  # another start


def test_a_run_the_fitted_model_cannot_solve_is_reported_not_raised(monkeypatch):
    # (with the weakening, the continuation through the fold can lose the flowing branch of a
    # run: solver.FlowingBranch raises RuntimeError; the fit counts such a run as missed)
    import json

    import solver.fluidity_calibration as fluidity_calibration

    model = NonlocalRheology(LOCAL, TRUE)
    runs = [_observation(model, theta, mass, f"{theta}-{mass}") for theta, mass in ((24, 9.0), (26, 7.0))]
    predicted = fluidity_calibration.predict_observation

    def lose_the_branch_of_the_26_degree_run(model, observation, closure, **kwargs):
        if observation.theta_deg == 26:
            raise RuntimeError("FlowingBranch at theta = 26 deg: the continuation lost the flowing branch")
        return predicted(model, observation, closure, **kwargs)

    monkeypatch.setattr(fluidity_calibration, "predict_observation", lose_the_branch_of_the_26_degree_run)
    fit = calibrate_nonlocal(runs, LOCAL, CLOSURE, n_elements=60, initial=TRUE, fixed_base_fluidity_length=1.2)
    flowing, missed = fit.runs
    assert flowing.status == "flowing" and math.isfinite(flowing.model_flow_rate)
    assert missed.status.startswith("no steady solution: FlowingBranch") and math.isnan(missed.model_flow_rate)
    assert "26-7.0: no steady solution" in fit.format_table()
    stored = json.loads(json.dumps(fit.to_dict(), allow_nan=False))  # strict JSON: None, not NaN
    again = NonlocalCalibration.from_dict(stored, LOCAL)
    assert math.isnan(again.runs[1].model_flow_rate)
    assert [run.to_dict() for run in again.runs] == [run.to_dict() for run in fit.runs]


def test_summary_weights_trade_the_profile_for_the_surface_velocity_and_the_flow_rate():
    # runs whose surface velocity and flow rate are 5 % above those of their own profiles: the
    # profiles alone give back the generating model, and weighting the runs' surface-velocity
    # (flow-rate) errors moves the optimum towards them at the profiles' expense
    model = NonlocalRheology(LOCAL, TRUE)
    exact = [_observation(model, theta, mass, f"{theta}-{mass}") for theta, mass in ((24, 9.0), (26, 14.0))]
    runs = [dataclasses.replace(r, surface_velocity=1.05 * r.surface_velocity, flow_rate=1.05 * r.flow_rate)
            for r in exact]

    def fit(**weights):
        return calibrate_nonlocal(runs, LOCAL, CLOSURE, n_elements=60, initial=TRUE, **weights)

    plain, by_surface, by_flow_rate = fit(), fit(surface_velocity_weight=10.0), fit(flow_rate_weight=10.0)
    assert plain.coefficients.nonlocal_amplitude == pytest.approx(0.6, rel=1e-3)
    for weighted, key in ((by_surface, "surface_velocity_error"), (by_flow_rate, "flow_rate_error")):
        error = [max(abs(getattr(r, key)) for r in f.runs) for f in (plain, weighted)]
        profile = [max(r.profile_error for r in f.runs) for f in (plain, weighted)]
        assert error[0] == pytest.approx(0.05 / 1.05, rel=1e-2)
        assert error[1] < 0.5 * error[0] and profile[1] > 10 * profile[0]


@pytest.mark.parametrize("name", ["surface_velocity_weight", "flow_rate_weight"])
def test_bad_summary_weights_are_refused(name):
    with pytest.raises(ValueError, match=f"{name} must be >= 0"):
        calibrate_nonlocal([object()], LOCAL, CLOSURE, **{name: -1.0})
