"""``chute compare`` on one run, the choice of coefficients, a list of models, and figures
that leave the user's matplotlib state alone."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from rheology import AnisotropicRheology
from rheology.calibration import CalibrationError, synthetic_profiles
from solver import solve_steady
from solver.cli import main
from solver.compare import (LOCAL_MODELS, ContinuumModel, compare, plot_flow_rule,
                            plot_stopping_heights, plot_summary, write_report)

N_ELEMENTS = 60


def _shipped(name):
    from dem_reference.reference import reference_files

    try:
        (path,) = [path for path in reference_files() if path.stem == name]
    except FileNotFoundError as error:  # a checkout without the dataset says so
        pytest.skip(f"shipped reference dataset absent: {error}")
    return path


@pytest.fixture(scope="module")
def one_run():
    path = _shipped("reference_theta24_n1200")
    return path, compare([path], n_elements=N_ELEMENTS)


def test_single_run_uses_the_paper_coefficients_without_calibrating(one_run):
    _, comparison = one_run
    assert comparison.calibration is None
    assert "One run" in comparison.note and "paper" in comparison.note
    assert comparison.model_labels == ["non-local (paper)", "anisotropic (paper)", "mu(I) (paper)"]
    (item,) = comparison.inclinations
    assert item.theta_deg == 24.0
    for model in item.models:
        assert model.profile.status == "flowing"
        # the run's own bulk ν closes the continuum: same mass per area as the DEM
        assert model.profile.mass == pytest.approx(item.dem.mass, rel=1e-9)
        np.testing.assert_allclose(model.profile.volume_fraction,
                                   item.dem.bulk_volume_fraction, rtol=1e-14)
        # paper models at 24°: bulk I within a few per cent of the DEM's 0.135
        assert abs(item.relative_error(model, "bulk_inertial_number")) < 0.05


def test_chute_compare_on_one_file(one_run, tmp_path, capsys):
    path, _ = one_run
    out = tmp_path / "out"
    assert main(["compare", str(path), "--output", str(out), "--elements", str(N_ELEMENTS)]) == 0
    printed = capsys.readouterr().out
    assert "One run" in printed and "anisotropic (paper)" in printed
    report = (out / "report.md").read_text()
    assert "One run" in report and "## flow rate" in report
    assert not (out / "calibration.json").exists()  # nothing was calibrated
    names = sorted(os.listdir(out))
    assert names == [f"compare_{path.stem}.png", "compare_summary.png", "comparison.json", "report.md"]
    data = json.loads((out / "comparison.json").read_text())
    assert data["calibration"] is None and len(data["inclinations"]) == 1


def test_chute_compare_models_option_compares_only_those(one_run, tmp_path, capsys):
    path, _ = one_run
    out = tmp_path / "out"
    assert main(["compare", str(path), "--output", str(out), "--elements", str(N_ELEMENTS),
                 "--models", "mu(I)"]) == 0
    capsys.readouterr()
    data = json.loads((out / "comparison.json").read_text())
    (item,) = data["inclinations"]
    assert list(item["models"]) == ["mu(I) (paper)"]
    assert "--models 'mu(I)'" in (out / "report.md").read_text()  # the command, shell-quoted


def test_unknown_model_is_refused_in_one_line(one_run, tmp_path, capsys):
    path, _ = one_run
    with pytest.raises(SystemExit) as exit_:
        main(["compare", str(path), "--output", str(tmp_path / "unused"), "--models", "bagnold"])
    assert exit_.value.code == 2
    assert "invalid choice: 'bagnold'" in capsys.readouterr().err
    assert not (tmp_path / "unused").exists()


def test_calibrated_coefficients_on_one_run_are_refused_in_one_line(one_run, capsys, tmp_path):
    path, _ = one_run
    out = tmp_path / "unused"
    code = main(["compare", str(path), "--coefficients", "calibrated", "--output", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1
    assert "at least 2 distinct inclinations" in err
    assert not out.exists()


def test_runs_that_cannot_be_calibrated_fall_back_to_the_paper_with_the_reason():
    # two inclinations: the three-parameter friction laws are not determined
    model = AnisotropicRheology()
    runs = [synthetic_profiles(model, theta, noise=0.0) for theta in (24.0, 26.0)]
    with pytest.raises(CalibrationError):
        compare(runs, coefficients="both", n_elements=N_ELEMENTS)
    comparison = compare(runs, n_elements=N_ELEMENTS)
    assert comparison.calibration is None
    assert comparison.note.startswith("Compared with the paper's coefficients only: the runs "
                                      "cannot be calibrated (")
    assert len(comparison.inclinations) == 2


def test_unknown_coefficients_choice_is_refused():
    with pytest.raises(ValueError, match="coefficients must be one of"):
        compare([synthetic_profiles(AnisotropicRheology(), 24.0)], coefficients="fitted")


def test_a_model_is_one_entry():
    # a third model: the anisotropic one without its anisotropy, the paper's coefficients
    # only, with its own solver (here solve_steady, counting its calls)
    calls = []

    def solve(problem):
        calls.append(problem.theta_deg)
        return solve_steady(problem)

    coefficients = dataclasses.replace(AnisotropicRheology().coefficients, beta_p=1.0,
                                       beta_phi_deg=0.0, delta_phi0_deg=0.0, beta_12=0.0,
                                       Lambda12_0=0.0)
    collinear = ContinuumModel("collinear", lambda: AnisotropicRheology(coefficients), None,
                               solve=solve, colour="C2")
    runs = [synthetic_profiles(AnisotropicRheology(), theta, noise=0.002, seed=i)
            for i, theta in enumerate((22.0, 24.0, 26.0, 28.0))]
    comparison = compare(runs, n_elements=N_ELEMENTS, models=LOCAL_MODELS + (collinear,))
    assert comparison.model_labels == [
        "anisotropic (calibrated)", "mu(I) (calibrated)",
        "anisotropic (paper)", "mu(I) (paper)", "collinear (paper)"]
    assert sorted(set(calls)) == [22.0, 24.0, 26.0, 28.0]  # its own solver (solves until the mass is held)
    for item in comparison.inclinations:
        assert item.models[-1].profile is not None
    figure = plot_summary(comparison)
    legend = figure.legends[0]
    assert "collinear (paper)" in [text.get_text() for text in legend.get_texts()]


def test_summary_figure_plots_runs_as_markers_against_the_inertial_number():
    model = AnisotropicRheology()
    runs = [synthetic_profiles(model, theta, noise=0.002, seed=i)
            for i, theta in enumerate((22.0, 24.0, 26.0, 28.0))]
    comparison = compare(runs, n_elements=N_ELEMENTS, models=LOCAL_MODELS)
    figure = plot_summary(comparison)
    friction, flow_rate, surface = figure.axes[:3]
    I_dem = [item.dem.summary["bulk_inertial_number"] for item in comparison.inclinations]
    for ax in (flow_rate, surface):
        for line in ax.get_lines()[1:]:  # after the line at model/DEM = 1
            assert line.get_linestyle() == "None"  # runs of different depth are not joined
            assert line.get_marker() not in (None, "None", "")
            np.testing.assert_allclose(line.get_xdata(), I_dem, atol=0.01)
    # the friction panel: model curves over a grid of I, DEM runs as markers
    curves = [line for line in friction.get_lines() if line.get_linestyle() != "None"]
    assert len(curves) == len(comparison.variants) and all(len(c.get_xdata()) > 50 for c in curves)
    dem = [line for line in friction.get_lines() if line.get_linestyle() == "None"]
    np.testing.assert_allclose(dem[0].get_ydata(),
                               np.tan(np.radians([22.0, 24.0, 26.0, 28.0])))
    assert sorted(text.get_text() for text in friction.texts) == ["22°", "24°", "26°", "28°"]
    # a second run at 24° (another depth) adds a marker, not a second label on top of the first
    deeper = synthetic_profiles(model, 24.0, height=30.0, noise=0.002, seed=9)
    friction = plot_summary(compare([*runs, deeper], n_elements=N_ELEMENTS, models=LOCAL_MODELS)).axes[0]
    assert sorted(text.get_text() for text in friction.texts) == ["22°", "24°", "26°", "28°"]


def test_figures_leave_the_users_backend_and_pyplot_alone(tmp_path):
    # in a fresh interpreter: a user with the SVG backend, pyplot never imported
    script = textwrap.dedent(f"""
        import sys, matplotlib
        matplotlib.use("svg")
        from rheology import AnisotropicRheology
        from rheology.calibration import synthetic_profiles
        from solver.compare import LOCAL_MODELS, compare, write_report
        from solver.commands import profiles_figure
        from solver import ChuteProblem, solve_steady
        runs = [synthetic_profiles(AnisotropicRheology(), t, noise=0.002, seed=i)
                for i, t in enumerate((22.0, 24.0, 26.0, 28.0))]
        written = write_report(compare(runs, n_elements=40, models=LOCAL_MODELS), {str(tmp_path)!r})
        profiles_figure([solve_steady(ChuteProblem(24, 10, AnisotropicRheology()))])
        assert matplotlib.get_backend() == "svg", matplotlib.get_backend()
        assert "matplotlib.pyplot" not in sys.modules
        print(sum(p.endswith(".png") for p in written))
    """)
    completed = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                               check=False)
    assert completed.returncode == 0, completed.stderr
    assert int(completed.stdout) == 1 + 4 + 3  # summary, one per run, three of calibration


def test_calibration_figures_have_a_colour_bar_for_the_height_colours(tmp_path):
    from rheology.calibration import calibrate
    from rheology.calibration_plots import (plot_density_and_normal_stresses,
                                            plot_friction_and_eigenvalues,
                                            plot_objective_variables)

    model = AnisotropicRheology()
    result = calibrate([synthetic_profiles(model, theta, noise=0.002, seed=i)
                        for i, theta in enumerate((21.0, 23.0, 25.0, 27.0))])
    for plot in (plot_objective_variables, plot_friction_and_eigenvalues,
                 plot_density_and_normal_stresses):
        figure = plot(result)
        labels = [ax.get_ylabel() for ax in figure.axes]
        assert any(label.startswith("relative height") for label in labels), plot.__name__
        # readable when projected: no text below 10 pt
        sizes = [text.get_fontsize() for ax in figure.axes
                 for text in [ax.xaxis.label, ax.yaxis.label, *ax.get_xticklabels()]]
        assert min(sizes) >= 10, (plot.__name__, min(sizes))
    assert math.isfinite(result.anisotropic.beta_p)


def test_stopping_heights_give_h_over_h_stop_the_flow_rule_and_the_stopping_figure(tmp_path):
    from solver.compare import flow_rule_curves
    from solver.fluidity_calibration import PAPER_STOPPING_LAW, StoppingObservation

    runs = [synthetic_profiles(AnisotropicRheology(), theta, noise=0.002, seed=i)
            for i, theta in enumerate((22.0, 24.0, 26.0, 28.0))]
    stopping = [StoppingObservation(t, float(PAPER_STOPPING_LAW.height(t)), 0.2,
                                    6.0 / math.pi * 0.58 * float(PAPER_STOPPING_LAW.height(t)))
                for t in (22.0, 24.0, 26.0)]
    mu_i = tuple(m for m in LOCAL_MODELS if m.name == "mu(I)")  # one model: ~100 solves per curve set
    comparison = compare(runs, n_elements=N_ELEMENTS, models=mu_i, stopping=stopping)
    for item in comparison.inclinations:
        h_stop = comparison.stopping_height(item.theta_deg)
        measured = [s.height for s in stopping if s.theta_deg == item.theta_deg]
        # measured where there is a bracket, else Eq 2 fitted through the brackets
        assert h_stop == (measured[0] if measured else pytest.approx(PAPER_STOPPING_LAW.height(28.0), rel=1e-3))
    assert "nan" not in comparison.format_table()
    curves = flow_rule_curves(comparison, n_elements=30)
    assert sorted(curves) == [22.0, 24.0, 26.0]
    for per_variant in curves.values():
        assert set(per_variant) == {v.label for v in comparison.variants if v.source == "calibrated"} != set()
        for ratio, froude in per_variant.values():
            # a local rheology flows at every thickness, faster when thicker (Bagnold: Fr ∝ h)
            assert len(ratio) == len(froude) >= 5
            assert np.all(np.diff(ratio) > 0) and np.all(np.diff(froude) > 0)
    flow_rule = plot_flow_rule(comparison, curves)
    dem_points = [line for line in flow_rule.axes[0].get_lines() if line.get_marker() == "o"]
    expected = sorted(item.dem.surface_height / comparison.stopping_height(item.theta_deg)
                      for item in comparison.inclinations)
    np.testing.assert_allclose(sorted(float(line.get_xdata()[0]) for line in dem_points), expected)
    stopping_figure = plot_stopping_heights(comparison)
    (bracket,) = [c for c in stopping_figure.axes[0].containers]  # the DEM error bars
    np.testing.assert_allclose(np.asarray(bracket.lines[0].get_ydata(), dtype=float),
                               [s.height for s in stopping])
