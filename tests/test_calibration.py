"""Calibration (rheology.calibration): recovery of known coefficients and bad input."""

from __future__ import annotations

import dataclasses
import json
import math

import h5py
import numpy as np
import pytest

from rheology import AnisotropicCoefficients, AnisotropicRheology, MuICoefficients, MuIRheology, NonlocalCoefficients
from rheology.calibration import (
    PAPER_ANISOTROPIC,
    BulkSelection,
    CalibrationError,
    DensityFit,
    calibrate,
    profile_points,
    surface_height,
    synthetic_profiles,
)
from rheology.profiles import Profiles, ProfilesFormatError, ProfileSet

THETAS = (21.0, 22.0, 23.0, 24.0, 25.0, 26.0, 27.0, 28.0)
DENSITY = DensityFit(0.60, 0.20)
#: Coefficients different from the paper's, so that recovery is not a starting-guess artefact.
TRUE_ANISOTROPIC = AnisotropicCoefficients(
    beta_p=1.05, beta_phi_deg=6.0, delta_phi0_deg=0.5, beta_12=0.2, Lambda12_0=-0.15,
    theta1_star_deg=21.5, theta2_star_deg=40.0, I0_star=0.45)
TRUE_MU_I = MuICoefficients(theta1_deg=20.5, theta2_deg=37.0, I0=0.5)


def _profiles(model, noise, seed0=0, thetas=THETAS, **kwargs):
    return [synthetic_profiles(model, theta, density=DENSITY, noise=noise, seed=seed0 + i,
                               **kwargs) for i, theta in enumerate(thetas)]


def _true_pressure_ratio(model):
    """σ_zz/p of the noise-free synthetic tensors in the bulk (Eq 31 over-determines β_p)."""
    clean = calibrate(_profiles(model, noise=0.0))
    return float(np.mean(clean.data["pressure_ratio"][clean.data.fitted]))


def _assert_within(result, name, truth, n_sigma=3.0):
    value = (getattr(result.anisotropic, name) if hasattr(result.anisotropic, name)
             else getattr(result.mu_i, name) if hasattr(result.mu_i, name)
             else getattr(result.density, name))
    error = result.errors[name]
    assert error > 0 and math.isfinite(error), (name, error)
    assert abs(value - truth) < n_sigma * error, f"{name}: fit {value} ± {error}, true {truth}"


def test_anisotropic_coefficients_recovered_within_uncertainty():
    model = AnisotropicRheology(TRUE_ANISOTROPIC)
    result = calibrate(_profiles(model, noise=0.01, seed0=10))
    for name, truth in TRUE_ANISOTROPIC.to_dict().items():
        if name == "beta_p":
            truth = _true_pressure_ratio(model)
        _assert_within(result, name, truth)
    _assert_within(result, "nu_0", DENSITY.nu_0)
    _assert_within(result, "slope", DENSITY.slope)
    assert result.undetermined == ()  # I = 0.04-0.36 determines the friction laws


def test_narrow_inertial_number_range_flags_the_friction_law():
    # I = 0.25-0.36 only (like the shipped DEM data) and noisy: the curvature of Eq 41 is lost
    model = MuIRheology(TRUE_MU_I)
    result = calibrate(_profiles(model, noise=0.03, seed0=110, thetas=(27.0, 28.0, 29.0)))
    assert set(result.undetermined) & {"theta1_deg", "theta2_deg", "I0"}
    assert "(undetermined)" in result.format_table()


def test_mu_i_coefficients_recovered_and_isotropic_descriptors_vanish():
    model = MuIRheology(TRUE_MU_I)
    result = calibrate(_profiles(model, noise=0.01, seed0=30))
    for name, truth in TRUE_MU_I.to_dict().items():
        _assert_within(result, name, truth)
    # the isotropic model's stress is collinear (Δφ = 0), plane (Λ12 = 0) and p = σ_zz
    for name, truth in (("delta_phi0_deg", 0.0), ("beta_phi_deg", 0.0), ("Lambda12_0", 0.0),
                        ("beta_12", 0.0), ("beta_p", 1.0)):
        _assert_within(result, name, truth)


def test_noise_free_profiles_give_the_exact_coefficients():
    model = MuIRheology(TRUE_MU_I)
    result = calibrate(_profiles(model, noise=0.0))
    for name, truth in TRUE_MU_I.to_dict().items():
        assert getattr(result.mu_i, name) == pytest.approx(truth, rel=1e-7)
    assert result.density.nu_0 == pytest.approx(DENSITY.nu_0, rel=1e-9)
    assert result.density.slope == pytest.approx(DENSITY.slope, rel=1e-7)
    assert result.fits["friction"].rms < 1e-10


def test_standard_errors_scale_with_noise():
    model = AnisotropicRheology(TRUE_ANISOTROPIC)
    small = calibrate(_profiles(model, noise=0.002, seed0=50))
    large = calibrate(_profiles(model, noise=0.02, seed0=50))
    for name in ("theta1_star_deg", "Lambda12_0", "beta_phi_deg", "nu_0"):
        ratio = large.errors[name] / small.errors[name]
        assert 5.0 < ratio < 20.0, (name, ratio)  # ∝ noise: ratio 10


def test_bulk_selection_excludes_base_and_surface_layers():
    model = AnisotropicRheology(TRUE_ANISOTROPIC)
    selection = BulkSelection(base_margin=0.0, surface_margin=0.0)
    width = 0.05  # the height window then reaches into the boundary layers
    result = calibrate(_profiles(model, noise=0.0, width=width), width=width,
                       selection=selection)
    data = result.data
    # the synthetic I drops near the base and rises near the surface: the 10% rule removes it
    for index, source in enumerate(result.sources):
        mine = data.source == index
        bulk_I = data["inertial_number"][mine & data.bulk]
        # (the slacks: the rounding of the ratio, ≲ 2 eps, and of heights ≤ 25, ≲ eps·25)
        assert np.all(np.abs(bulk_I / source.bulk_inertial_number - 1) <= 0.10 + 1e-12)
        excluded = mine & data.candidate & ~data.bulk
        assert excluded.any()  # the boundary layers were in the height window
        assert np.all(np.abs(data["inertial_number"][excluded] / source.bulk_inertial_number - 1)
                      > 0.10)
        z_bulk = data["z"][mine & data.bulk]
        assert z_bulk.min() >= 2 * width - 1e-12  # kernel range 2w
        assert z_bulk.max() <= source.surface_height - 2 * width + 1e-12
        fitted_z = data["z"][mine & data.fitted]
        assert np.all(np.diff(fitted_z) >= 1.0 - 1e-9)  # thinned to spacing max(1, 2w)


def test_surface_height_of_a_linear_ramp():
    z = np.linspace(0.0, 12.0, 241)
    nu = np.where(z < 9.0, 0.58, np.clip(0.58 * (11.0 - z) / 2.0, 0.0, None))
    # plateau 0.58; half of it at z = 10
    assert surface_height(z, nu) == pytest.approx(10.0, abs=1e-9)
    assert surface_height(z, nu, fraction=0.25) == pytest.approx(10.5, abs=1e-9)


def test_file_round_trip_gives_the_same_calibration(tmp_path):
    model = AnisotropicRheology(TRUE_ANISOTROPIC)
    profiles = _profiles(model, noise=0.01, seed0=70)
    paths = []
    for i, p in enumerate(profiles):
        path = tmp_path / f"p{i}.h5"
        p.write(path)
        paths.append(path)
    from_memory = calibrate(profiles)
    from_files = calibrate(paths)
    assert from_files.anisotropic == from_memory.anisotropic
    assert from_files.mu_i == from_memory.mu_i
    decoded = json.loads(from_files.to_json())
    assert decoded["anisotropic"] == from_memory.anisotropic.to_dict()
    assert decoded["sources"][0]["label"] == "p0.h5"
    assert "±" in from_files.format_table()


# ---------------------------------------------------------------------------------- bad input


def test_no_bulk_points():
    model = MuIRheology()
    shallow = _profiles(model, noise=0.0, height=6.0)
    with pytest.raises(CalibrationError, match="no bulk points"):
        calibrate(shallow)


def test_single_inclination_refused_for_multi_parameter_fits():
    model = MuIRheology()
    with pytest.raises(CalibrationError, match="distinct inclinations"):
        calibrate(_profiles(model, noise=0.01, thetas=(24.0,)))
    with pytest.raises(CalibrationError, match="distinct inclinations"):
        calibrate(_profiles(model, noise=0.01, thetas=(24.0, 26.0)))  # 3-parameter fits


@pytest.mark.parametrize("status", ["accelerating", "arrested"])
def test_non_steady_runs_refused(status):
    model = MuIRheology()
    profiles = _profiles(model, noise=0.0)
    profiles[2] = synthetic_profiles(model, 23.0, status=status)
    with pytest.raises(CalibrationError, match=f"status is '{status}'"):
        calibrate(profiles)


def test_missing_status_refused_unless_allowed():
    model = MuIRheology()
    profiles = _profiles(model, noise=0.0)
    bare = Profiles(list(profiles[0]), provenance={"theta_deg": 21.0})
    with pytest.raises(CalibrationError, match="no 'status'"):
        calibrate([bare] + profiles[1:])
    calibrate([bare] + profiles[1:], require_steady=False)


def test_missing_width_and_missing_field(tmp_path):
    model = MuIRheology()
    profiles = _profiles(model, noise=0.0)
    with pytest.raises(CalibrationError, match="no profile set of width w = 0.05"):
        calibrate(profiles, width=0.05)
    # a file whose profile set lacks the stress
    path = tmp_path / "broken.h5"
    profiles[0].write(path)
    with h5py.File(path, "a") as f:
        del f["w_1"]["stress"]
    with pytest.raises(ProfilesFormatError, match="stress"):
        calibrate([path] + profiles[1:])
    with pytest.raises(FileNotFoundError):
        calibrate([tmp_path / "absent.h5"])


def test_missing_calibration_field_in_a_set_is_named():
    fields = {"z": np.linspace(0, 1, 5), "volume_fraction": np.ones(5) * 0.5,
              "velocity": np.zeros((5, 3)), "stress": np.tile(np.eye(3), (5, 1, 1)),
              "shear_rate": np.ones(5), "inertial_number": np.ones(5)}
    ps = ProfileSet(fields, width=1.0)
    object.__getattribute__(ps, "fields").pop("shear_rate")  # simulate a foreign writer
    with pytest.raises(CalibrationError, match="shear_rate"):
        profile_points(ps)


@pytest.mark.parametrize("kwargs, message", [
    ({"base_margin": -1.0}, "base_margin"),
    ({"inertial_tolerance": 1.5}, "inertial_tolerance"),
    ({"surface_fraction": 0.0}, "surface_fraction"),
    ({"spacing": 0.0}, "spacing"),
])
def test_bulk_selection_validation(kwargs, message):
    with pytest.raises(ValueError, match=message):
        BulkSelection(**kwargs)


def test_other_bad_arguments():
    with pytest.raises(CalibrationError, match="no profiles"):
        calibrate([])
    with pytest.raises(CalibrationError, match="width"):
        calibrate(_profiles(MuIRheology(), 0.0), width=-1.0)
    with pytest.raises(CalibrationError, match="Profiles object or a path"):
        calibrate([42])


def _written_profiles(tmp_path) -> list[str]:
    """Profile files of the anisotropic model with TRUE_ANISOTROPIC (1 % noise), their paths."""
    paths = []
    for i, profiles in enumerate(_profiles(AnisotropicRheology(TRUE_ANISOTROPIC), noise=0.01, seed0=90)):
        paths.append(str(tmp_path / f"run{i}.h5"))
        profiles.write(paths[-1])
    return paths


def _record_nonlocal_fits(monkeypatch, record) -> list:
    """Replace ``calibrate_nonlocal`` by a stub that appends ``record(local, options)`` of each
    call to the returned list and returns what ``chute calibrate`` uses of a fit."""
    import solver.fluidity_calibration as fluidity_calibration

    asked = []

    class Fit:
        def format_table(self):
            return "fit"

        def to_dict(self):
            return {}

    def fake_calibrate_nonlocal(observations, local, closure, stopping, **options):
        asked.append(record(local, options))
        return Fit()

    monkeypatch.setattr(fluidity_calibration, "calibrate_nonlocal", fake_calibrate_nonlocal)
    return asked


def test_chute_calibrate_command(tmp_path, capsys):
    from solver.cli import main

    paths = _written_profiles(tmp_path)
    out = tmp_path / "out"
    assert main(["calibrate", *paths, "--output", str(out), "--local-only"]) == 0
    printed = capsys.readouterr().out
    assert "theta1_star_deg" in printed and "±" in printed
    stored = json.loads((out / "calibration.json").read_text())
    assert AnisotropicCoefficients.from_dict(stored["anisotropic"]) == calibrate(paths).anisotropic
    assert (out / "calibration_objective_variables.png").exists()
    # a single inclination: one clear line, exit code 2
    assert main(["calibrate", paths[0], "--output", str(out), "--no-figures"]) == 2
    assert "distinct inclinations" in capsys.readouterr().err


def test_chute_calibrate_fits_the_friction_law_with_the_nonlocal_coefficients_unless_told(tmp_path, capsys,
                                                                                         monkeypatch):
    from solver.cli import main

    paths = _written_profiles(tmp_path)
    asked = _record_nonlocal_fits(monkeypatch,
                                  lambda local, options: (options["fit_friction"], local.coefficients))
    for flags in ([], ["--fixed-friction"], ["--nonlocal-around", "paper"]):
        assert main(["calibrate", *paths, "--output", str(tmp_path / "out"), "--no-figures", *flags]) == 0
    capsys.readouterr()
    assert [fit_friction for fit_friction, _ in asked] == [True, False, False]
    bulk = calibrate(paths).anisotropic
    assert asked[0][1] == bulk and asked[1][1] == bulk and asked[2][1] == PAPER_ANISOTROPIC


def test_chute_calibrate_starts_the_nonlocal_fit_from_an_earlier_one(tmp_path, capsys, monkeypatch):
    from solver.cli import main

    paths = _written_profiles(tmp_path)
    asked = _record_nonlocal_fits(monkeypatch,
                                  lambda local, options: (options.get("initial"), local.coefficients))
    earlier = NonlocalCoefficients(nonlocal_amplitude=2.5, base_fluidity_length=0.3, conduction_strength=0.05)
    friction = {"theta1_star_deg": 21.0, "theta2_star_deg": 39.0, "I0_star": 0.55}
    start_file = tmp_path / "earlier.json"
    bulk = calibrate(paths).anisotropic
    start_file.write_text(json.dumps({"nonlocal": {"coefficients": earlier.to_dict(), "local": "anisotropic",
                                                   "local_coefficients": {**bulk.to_dict(), **friction}}}))
    outputs = []
    for k, flags in enumerate(([], ["--nonlocal-start", str(start_file)],
                               ["--nonlocal-start", str(start_file), "--fixed-friction"])):
        outputs.append(tmp_path / f"out{k}")
        assert main(["calibrate", *paths, "--output", str(outputs[-1]), "--no-figures", *flags]) == 0
    capsys.readouterr()
    (default, _), (started, started_local), (fixed, fixed_local) = asked
    assert default is None and started == earlier and fixed == earlier
    # the friction law starts from the earlier fit's where it is fitted; the normal-stress
    # coefficients stay those of this bulk calibration
    assert started_local == dataclasses.replace(bulk, **friction) and fixed_local == bulk
    stored = [json.loads((out / "calibration.json").read_text())["nonlocal"] for out in outputs]
    assert "initial" not in stored[0] and stored[1]["initial"] == earlier.to_dict()
    assert len({s["key"] for s in stored}) == 3  # another start, another fit


@pytest.mark.parametrize("content, message", [
    ("{not json", "not JSON"),
    ('{"anisotropic": {}}', "no non-local fit"),
    ('{"nonlocal": {"coefficients": {"nonlocal_amplitude": -1}}}', "missing key"),
    ('{"nonlocal": {"coefficients": ' + json.dumps(NonlocalCoefficients().to_dict())
     + ', "local": "mu-i", "local_coefficients": {}}}', "around the 'mu-i' model"),
])
def test_chute_calibrate_refuses_a_bad_start_before_fitting(tmp_path, capsys, monkeypatch, content, message):
    import rheology.calibration
    from solver.cli import main

    paths = _written_profiles(tmp_path)
    bad = tmp_path / "start.json"
    bad.write_text(content)

    def no_fit(*args, **kwargs):
        raise AssertionError("fitted before the start was checked")

    monkeypatch.setattr(rheology.calibration, "calibrate", no_fit)
    assert main(["calibrate", *paths, "--output", str(tmp_path / "out"), "--nonlocal-start", str(bad)]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_chute_calibrate_refuses_a_start_without_a_nonlocal_fit(tmp_path, capsys):
    from solver.cli import main

    paths = _written_profiles(tmp_path)
    start = tmp_path / "start.json"
    start.write_text(json.dumps({"nonlocal": {"coefficients": NonlocalCoefficients().to_dict()}}))
    assert main(["calibrate", *paths, "--output", str(tmp_path / "out"), "--local-only",
                 "--nonlocal-start", str(start)]) == 2
    assert "--local-only leaves out" in capsys.readouterr().err


def test_chute_calibrate_fits_weakening_and_decay_when_it_fits_stopping_heights_unless_told(tmp_path, capsys,
                                                                                             monkeypatch):
    import solver.fluidity_calibration as fluidity_calibration
    from dem_reference.reference import STOPPING_FILE, reference_directory
    from solver.cli import main

    stopping_file = reference_directory() / STOPPING_FILE
    if not stopping_file.is_file():
        pytest.skip("the shipped stopping heights are absent")
    paths = _written_profiles(tmp_path)
    asked = _record_nonlocal_fits(monkeypatch, lambda local, options: (
        options["fit_weakening"], options["fit_cooperativity_decay"], options["fit_conduction"]))
    stopping = ["--stopping", str(stopping_file)]
    # (weakening, cooperativity decay, conduction) fitted: conduction only when asked for
    cases = {(): (False, False, False), ("--weakening",): (True, False, False),
             ("--cooperativity-decay",): (False, True, False),
             tuple(stopping): (True, True, False), (*stopping, "--no-weakening"): (False, True, False),
             (*stopping, "--no-cooperativity-decay"): (True, False, False),
             (*stopping, "--stopping-weight", "0"): (False, False, False),
             (*stopping, "--conduction"): (True, True, True)}
    for flags in cases:
        assert main(["calibrate", *paths, "--output", str(tmp_path / "out"), "--no-figures", *flags]) == 0
    capsys.readouterr()
    assert asked == list(cases.values())
    assert fluidity_calibration.weakening_by_default([]) is False
    assert fluidity_calibration.cooperativity_decay_by_default([]) is False
