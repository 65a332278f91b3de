"""Stopping-height protocol: exact deposit volume fractions, the bracket, a layer that stops."""

import math

import numpy as np
import pytest

from dem_reference.chute import ChuteParams
from dem_reference.stopping import (
    StoppingHeight,
    StoppingOutcome,
    StoppingTask,
    bracket_stopping_height,
    deposit_surface,
    run_stopping_task,
    slab_volume_fraction,
)

RHO_P = 6.0 / math.pi


def test_slab_volume_fraction_is_exact():
    rng = np.random.default_rng(1)
    box = (3.0, 2.0)
    positions = np.column_stack([rng.uniform(0, 3, 40), rng.uniform(0, 2, 40), rng.uniform(0.5, 4.5, 40)])
    edges = np.linspace(-0.3, 5.3, 57)
    nu = slab_volume_fraction(positions, box, 1.0, edges)
    # ∫ν dz = N 𝒱/A: sums of cap volumes that telescope to whole spheres (round-off only)
    assert np.sum(nu * np.diff(edges)) == pytest.approx(40 * math.pi / 6 / 6.0, rel=1e-12)
    # one sphere centred on a slab edge: each half holds π/12 of volume
    half = slab_volume_fraction(np.array([[0.0, 0.0, 1.0]]), (1.0, 1.0), 1.0, np.array([0.0, 1.0, 2.0]))
    np.testing.assert_allclose(half, [math.pi / 12, math.pi / 12], rtol=1e-14)
    # a cap of height a = 0.25 of a unit-diameter sphere: π a² (3R − a)/3
    cap = slab_volume_fraction(np.array([[0.0, 0.0, 0.0]]), (1.0, 1.0), 1.0, np.array([0.25, 1.0]))
    assert cap[0] * 0.75 == pytest.approx(math.pi * 0.25**2 * (1.5 - 0.25) / 3, rel=1e-14)
    with pytest.raises(ValueError, match="strictly increasing"):
        slab_volume_fraction(positions, box, 1.0, np.array([1.0, 0.5]))


def test_deposit_surface_of_a_simple_cubic_stack():
    # 4 layers of a simple cubic packing (ν = π/6) from z = 0.5 to 3.5: the surface is where ν
    # falls to half its plateau, between the top layer's centre and its top
    g = np.arange(4) + 0.5
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    positions = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
    zs = deposit_surface(positions, (4.0, 4.0))
    assert 3.5 < zs < 4.0


def _outcome(n, flowing, seed=0, theta=24.0, surface=None):
    mass = n / 50.0
    return StoppingOutcome(f"n{n}s{seed}", theta, n, seed, flowing, 800.0, mass,
                           None if flowing else (surface or mass / (RHO_P * 0.6)), 0.0, "", "")


def test_bracket_between_the_thickest_arrested_and_thinnest_flowing_layer():
    outcomes = [_outcome(200, False), _outcome(250, False), _outcome(300, True), _outcome(350, True)]
    h = bracket_stopping_height(outcomes)
    assert h.deposit_volume_fraction == pytest.approx(0.6)
    h_of = lambda n: n / 50.0 / (RHO_P * 0.6)
    assert (h.height_low, h.height_high) == pytest.approx((h_of(250), h_of(300)))
    assert h.height == pytest.approx(0.5 * (h_of(250) + h_of(300))) and not h.overlap
    assert h.mass_per_area == pytest.approx(RHO_P * 0.6 * h.height)
    assert StoppingHeight.from_dict(h.to_dict()) == h
    # mixed outcomes at 250 and 300: the bracket spans them, from the thickest N where every
    # seed stopped to the thinnest from which on every seed flowed
    mixed = outcomes + [_outcome(300, False, seed=1), _outcome(250, True, seed=1)]
    h2 = bracket_stopping_height(mixed)
    assert h2.overlap and (h2.height_low, h2.height_high) == pytest.approx((h_of(200), h_of(350)))
    # one N with both outcomes, the thinnest tried: from it to the next N (never half-width 0)
    single = [_outcome(640, False), _outcome(640, True, seed=1), _outcome(720, True), _outcome(720, True, seed=1)]
    h3 = bracket_stopping_height(single)
    assert h3.overlap and (h3.height_low, h3.height_high) == pytest.approx((h_of(640), h_of(720)))
    # a thicker N with a stopped seed above all-flowing ones: the flowing zone starts above it
    late = outcomes + [_outcome(400, False, seed=1), _outcome(450, True)]
    h4 = bracket_stopping_height(late)
    assert h4.overlap and (h4.height_low, h4.height_high) == pytest.approx((h_of(250), h_of(450)))


def test_bracket_needs_both_outcomes_and_one_inclination():
    with pytest.raises(ValueError, match="no flowing layer"):
        bracket_stopping_height([_outcome(200, False)])
    with pytest.raises(ValueError, match="no arrested layer"):
        bracket_stopping_height([_outcome(200, True)])
    with pytest.raises(ValueError, match="one inclination"):
        bracket_stopping_height([_outcome(200, True), _outcome(200, False, theta=26.0)])


def test_a_thin_layer_below_the_stopping_angle_arrests(tmp_path):
    params = ChuteParams(theta_deg=12.0, n_flow=40, box=(4.0, 4.0), seed=3, max_time=60.0,
                         averaging_time=5.0, n_threads=1)
    outcome = run_stopping_task(StoppingTask(params, "layer", str(tmp_path), velocity_scale=None))
    assert not outcome.flowing and outcome.status == "arrested" and outcome.end_time < 60.0
    assert outcome.mass_per_area == pytest.approx(40 / 16.0)
    # ν of a deposit a few layers thick lies between loose random and dense packings
    assert 0.45 < outcome.mass_per_area / (RHO_P * outcome.deposit_surface) < 0.7
    assert (tmp_path / "layer" / "outcome.json").is_file()


def test_a_layer_still_accelerating_at_max_time_is_flowing(tmp_path):
    # far above θ_acc the layer speeds up until max_time: it keeps flowing, whatever its drift
    params = ChuteParams(theta_deg=40.0, n_flow=40, box=(4.0, 4.0), seed=3, max_time=15.0,
                         averaging_time=5.0, n_threads=1)
    outcome = run_stopping_task(StoppingTask(params, "layer", str(tmp_path), velocity_scale=None))
    assert outcome.flowing and outcome.status == "accelerating" and outcome.deposit_surface is None
    assert outcome.final_mean_velocity > 1.0


def test_compare_datasets_measures_differences_in_units_of_their_errors(tmp_path):
    import shutil

    from dem_reference.reference import compare_datasets, reference_directory, reference_files
    from rheology import Profiles

    # five runs spanning the dataset's inertial numbers: enough for the calibrations
    names = ("reference_theta21_n2000", "reference_theta23_n2000", "reference_theta26", "reference_theta27.5",
             "reference_theta28")
    original, copy = tmp_path / "a", tmp_path / "b"
    original.mkdir()
    copy.mkdir()
    for path in reference_files(reference_directory()):
        if path.stem in names:
            shutil.copy(path, original / path.name)
            shutil.copy(path, copy / path.name)
    same = compare_datasets(original, copy)
    assert same.worst() == 0.0 and not same.missing and len(same.runs) == len(names)
    # the copy's 28° window velocity shifted by twice the combined error
    shifted = copy / "reference_theta28.h5"
    profiles = Profiles.read(shifted)
    row = next(r for r in same.runs if r["name"] == "reference_theta28")
    for key in ("stationarity_u_first_half", "stationarity_u_second_half"):
        profiles.provenance[key] = float(profiles.provenance[key]) + 2.0 * row["error"]
    profiles.write(shifted)
    check = compare_datasets(original, copy)
    moved = next(r for r in check.runs if r["name"] == "reference_theta28")
    assert moved["sigma"] == pytest.approx(2.0, rel=1e-9)
    assert all(r["sigma"] == 0.0 for r in check.runs if r["name"] != "reference_theta28")
    (copy / "reference_theta21_n2000.h5").unlink()
    assert compare_datasets(original, copy).missing == ("reference_theta21_n2000.h5",)
