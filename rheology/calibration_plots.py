"""Figures of a calibration, after the paper's Figs 10–11 (matplotlib, Agg backend).

- :func:`plot_objective_variables` (Fig 10): Δφ, Λ12, s_D* and σ_zz/p against I;
- :func:`plot_friction_and_eigenvalues` (Fig 11): μ = −σ_xz/σ_zz and λ_i/p against I with
  the predictions of Eqs 42a–b, the μ(I) fit (Eq 41) and s_D* (Eq 40d);
- :func:`plot_density_and_normal_stresses`: ν(I) with the density closure, K = σ_xx/σ_zz and
  K_y = σ_yy/σ_zz with the model's Eq 44.

Bulk points are large markers, all other points small dots shaded by the relative height
ẑ = (z − z_base)/(z_surface − z_base); solid lines are our fits, dotted grey lines the paper's.
"""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from .anisotropic import AnisotropicRheology
from .atomic import atomic_path
from .calibration import PAPER_ANISOTROPIC, PAPER_MU_I, CalibrationResult
from .mu_i import MuIRheology

__all__ = [
    "plot_objective_variables",
    "plot_friction_and_eigenvalues",
    "plot_density_and_normal_stresses",
    "write_calibration_figures",
]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _I_range(result: CalibrationResult) -> tuple[float, float]:
    I = result.data["inertial_number"][result.data.bulk]
    return 0.0, float(min(1.0, 1.6 * np.nanmax(I)))


def _scatter(ax, result: CalibrationResult, key: str, scale: float = 1.0, column=None,
             label: str | None = "bulk"):
    data = result.data
    I = data["inertial_number"]
    y = data[key] if column is None else data[key][:, column]
    y = y * scale
    shown = data["valid"] & (data.relative_height > -0.2) & (data.relative_height < 1.2)
    other = shown & ~data.bulk
    ax.scatter(I[other], y[other], s=2, c=np.clip(data.relative_height[other], 0, 1),
               cmap="viridis", alpha=0.5, linewidths=0, rasterized=True)
    ax.scatter(I[data.bulk], y[data.bulk], s=12, c="k", marker="o", linewidths=0,
               label=label, rasterized=True)


def _curve(result: CalibrationResult, n: int = 200) -> np.ndarray:
    low, high = _I_range(result)
    return np.linspace(max(low, 1e-4), high, n)


def plot_objective_variables(result: CalibrationResult, ax=None):
    """Fig 10: the four objective stress variables against I with the fits of Eq 40.

    Returns the matplotlib Figure.
    """
    plt = _pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(9, 7), constrained_layout=True)
    I = _curve(result)
    ours = AnisotropicRheology(result.anisotropic)
    paper = AnisotropicRheology(PAPER_ANISOTROPIC)
    c = result.anisotropic
    panels = [
        (axes[0, 0], "lag_angle_deg", r"$\Delta\phi$ [deg]", np.degrees(ours.lag_angle(I)),
         np.degrees(paper.lag_angle(I)),
         f"Eq 40b: {c.delta_phi0_deg:.3g}° − {c.beta_phi_deg:.3g}° I"),
        (axes[0, 1], "eigenvalue_ratio", r"$\Lambda_{12}$", ours.eigenvalue_ratio(I),
         paper.eigenvalue_ratio(I), f"Eq 40c: {c.Lambda12_0:.3g} − {c.beta_12:.3g} I"),
        (axes[1, 0], "deviatoric_ratio", r"$s_D^\star$", ours.deviatoric_ratio(I),
         paper.deviatoric_ratio(I),
         f"Eq 40d: θ1*={c.theta1_star_deg:.3g}°, θ2*={c.theta2_star_deg:.3g}°, "
         f"I0*={c.I0_star:.3g}"),
        (axes[1, 1], "pressure_ratio", r"$\sigma_{zz}/p$", np.full_like(I, c.beta_p),
         np.full_like(I, PAPER_ANISOTROPIC.beta_p), f"Eq 40a: β_p = {c.beta_p:.4g}"),
    ]
    for ax, key, label, fit, paper_fit, text in panels:
        _scatter(ax, result, key)
        ax.plot(I, fit, "C3-", lw=2, label=text)
        ax.plot(I, paper_fit, ":", color="0.4", lw=1.5, label="paper")
        ax.set_xlabel("I")
        ax.set_ylabel(label)
        ax.set_xlim(*_I_range(result))
        bulk = result.data[key][result.data.bulk]
        spread = np.nanmax(bulk) - np.nanmin(bulk)
        middle = 0.5 * (np.nanmax(bulk) + np.nanmin(bulk))
        half = max(1.5 * spread, 0.05 * abs(middle), 1e-3)
        ax.set_ylim(middle - half, middle + half)
        ax.legend(fontsize=7, loc="best")
    fig.suptitle(f"Objective stress variables vs I (w = {result.width:g}; "
                 "large: bulk, dots: base/surface shaded by height)", fontsize=9)
    return fig


def plot_friction_and_eigenvalues(result: CalibrationResult):
    """Fig 11: μ and λ_i/p against I with the model predictions (Eqs 41, 42a–b, 40d)."""
    plt = _pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4.2), constrained_layout=True)
    I = _curve(result)
    ours = AnisotropicRheology(result.anisotropic)
    ours_mu = MuIRheology(result.mu_i)
    paper_mu = MuIRheology(PAPER_MU_I)
    _scatter(left, result, "friction")
    left.plot(I, ours.friction(I), "C3-", lw=2, label="anisotropic, Eq 42b (fit)")
    left.plot(I, ours_mu.friction(I), "C0:", lw=2, label="μ(I), Eq 41 (fit)")
    left.plot(I, ours.deviatoric_ratio(I), "C2--", lw=1.5, label="s_D*, Eq 40d (fit)")
    left.plot(I, paper_mu.friction(I), ":", color="0.4", lw=1.2, label="μ(I), paper")
    left.set_xlabel("I")
    left.set_ylabel(r"$\mu = -\sigma_{xz}/\sigma_{zz}$")
    left.set_xlim(*_I_range(result))
    bulk = result.data["friction"][result.data.bulk]
    left.set_ylim(0.8 * np.nanmin(bulk), 1.2 * np.nanmax(bulk))
    left.legend(fontsize=7)
    lam = ours.eigenvalues(I, 1.0)
    paper_lam = AnisotropicRheology(PAPER_ANISOTROPIC).eigenvalues(I, 1.0)
    for k in range(3):
        _scatter(right, result, "eigenvalues_over_p", column=k, label="bulk" if k == 0 else None)
        right.plot(I, lam[:, k], f"C{k + 3}-", lw=2, label=f"λ{k + 1}/p, Eq 42a (fit)")
        right.plot(I, paper_lam[:, k], ":", color="0.4", lw=1.2)
    right.set_xlabel("I")
    right.set_ylabel(r"$\lambda_i/p$")
    right.set_xlim(*_I_range(result))
    right.set_ylim(-0.7, 0.8)
    right.legend(fontsize=7)
    fig.suptitle(f"Friction and deviatoric eigenvalues vs I (w = {result.width:g}; dotted: paper)",
                 fontsize=9)
    return fig


def plot_density_and_normal_stresses(result: CalibrationResult):
    """ν(I) with the fitted closure, and K, K_y with the anisotropic model's prediction."""
    plt = _pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4.2), constrained_layout=True)
    I = _curve(result)
    _scatter(left, result, "volume_fraction")
    left.plot(I, result.density(I), "C3-", lw=2,
              label=f"ν = {result.density.nu_0:.4g} − {result.density.slope:.3g} I")
    left.set_xlabel("I")
    left.set_ylabel(r"$\nu$")
    left.set_xlim(*_I_range(result))
    bulk = result.data["volume_fraction"][result.data.bulk]
    left.set_ylim(np.nanmin(bulk) - 0.05, np.nanmax(bulk) + 0.05)
    left.legend(fontsize=7)
    ours = AnisotropicRheology(result.anisotropic)
    paper = AnisotropicRheology(PAPER_ANISOTROPIC)
    _scatter(right, result, "K")
    _scatter(right, result, "K_y", label=None)
    right.plot(I, ours.stress_ratio_xx(I), "C3-", lw=2, label="K = σxx/σzz (fit, Eq 44)")
    right.plot(I, ours.stress_ratio_yy(I), "C0-", lw=2, label="K_y = σyy/σzz (fit)")
    right.plot(I, paper.stress_ratio_xx(I), ":", color="0.4", lw=1.2, label="paper")
    right.plot(I, paper.stress_ratio_yy(I), ":", color="0.4", lw=1.2)
    right.set_xlabel("I")
    right.set_ylabel("normal stress ratios")
    right.set_xlim(*_I_range(result))
    right.set_ylim(0.6, 1.2)
    right.legend(fontsize=7)
    return fig


def write_calibration_figures(result: CalibrationResult, directory: str | os.PathLike,
                              formats: Sequence[str] = ("png",)) -> list[str]:
    """Write the three calibration figures into ``directory`` (created if needed).

    Returns the list of written paths.
    """
    plt = _pyplot()
    os.makedirs(directory, exist_ok=True)
    written = []
    for name, function in (("calibration_objective_variables", plot_objective_variables),
                           ("calibration_friction_eigenvalues", plot_friction_and_eigenvalues),
                           ("calibration_density_normal_stresses",
                            plot_density_and_normal_stresses)):
        fig = function(result)
        for fmt in formats:
            path = os.path.join(os.fspath(directory), f"{name}.{fmt}")
            with atomic_path(path, suffix=f".{fmt}") as tmp:
                fig.savefig(tmp, dpi=110, format=fmt)
            written.append(path)
        plt.close(fig)
    return written
