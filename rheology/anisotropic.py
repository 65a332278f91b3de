"""The anisotropic, non-collinear rheology of Weinhart et al. (2013), Eqs 40–44.

The stress is the tensor of Eq 31 with the objective descriptors of Eq 40 as functions of the
inertial number: Δφ(I) = Δφ0 − β_φ I, Λ12(I) = Λ12⁰ − β12 I and
s_D*(I) = tan θ1* + (tan θ2* − tan θ1*) I/(I0* + I), scaled to the given σ_zz. Every
Cartesian quantity (μ, K, K_y, N1, N2) is computed from the components of that one tensor, so
they are mutually consistent. Eq 31 fixes σ_zz/p as well; Eq 40a's constant β_p (``pressure``,
which defines I) is a fit of it, exact to 0.07–0.65 % for the paper's coefficients at
0 ≤ I ≤ 0.36 (``pressure_ratio``; ``docs/theory.md``, derivation 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import ClassVar

import numpy as np
from scipy.optimize import brentq

from .base import (
    CoefficientsMixin,
    as_friction,
    as_inertial_number,
    as_normal_stress,
    check_coefficients_type,
    check_finite,
    check_friction_law,
    check_positive,
)
from .mu_i import require_steady_flow, saturating_friction, saturating_friction_derivative

__all__ = ["AnisotropicCoefficients", "AnisotropicRheology"]

#: Upper end of the I range scanned for the maximum of μ(I) when nothing breaks down earlier.
SCAN_I_MAX = 1e6


@dataclass(frozen=True)
class AnisotropicCoefficients(CoefficientsMixin):
    """Coefficients of the anisotropic model, Eq 40 (defaults: the paper's fit, Sec. VI B).

    The paper quotes Δφ0 = 0.15 and β_φ = 4.07 in degrees: Δφ(I) = 0.15° − 4.07° I, which is
    −1.27° at I = 0.35, matching Fig 9 ("slightly below 45°"). Internally angles are radians.

    Parameters
    ----------
    beta_p : float
        σ_zz/p (Eq 40a), > 0.
    beta_phi_deg : float
        Slope β_φ of the lag angle in degrees per unit I (Eq 40b).
    delta_phi0_deg : float
        Lag angle Δφ0 at I = 0 in degrees (Eq 40b), |Δφ0| < 45°.
    beta_12 : float
        Slope β12 of the eigenvalue ratio (Eq 40c).
    Lambda12_0 : float
        Eigenvalue ratio Λ12⁰ at I = 0 (Eq 40c), in (−2, 1) so that λ1 is the largest eigenvalue.
    theta1_star_deg, theta2_star_deg : float
        Angles of s_D* (Eq 40d) in degrees, 0 < θ1* < θ2* < 90.
    I0_star : float
        Inertial-number scale of s_D* (Eq 40d), > 0.
    """

    beta_p: float = 1.05
    beta_phi_deg: float = 4.07
    delta_phi0_deg: float = 0.15
    beta_12: float = 0.10
    Lambda12_0: float = -0.20
    theta1_star_deg: float = 20.72
    theta2_star_deg: float = 41.48
    I0_star: float = 0.568

    def __post_init__(self):
        owner = type(self).__name__
        check_positive(owner, "beta_p", self.beta_p)
        check_finite(owner, "beta_phi_deg", self.beta_phi_deg)
        check_finite(owner, "delta_phi0_deg", self.delta_phi0_deg)
        check_finite(owner, "beta_12", self.beta_12)
        check_finite(owner, "Lambda12_0", self.Lambda12_0)
        check_friction_law(
            owner,
            "theta1_star_deg", self.theta1_star_deg,
            "theta2_star_deg", self.theta2_star_deg,
            "I0_star", self.I0_star,
        )
        if not abs(self.delta_phi0_deg) < 45.0:
            raise ValueError(f"{owner}: delta_phi0_deg must lie in (-45, 45), got {self.delta_phi0_deg!r}")
        if not -2.0 < self.Lambda12_0 < 1.0:
            raise ValueError(
                f"{owner}: Lambda12_0 must lie in (-2, 1) (lambda1 the largest eigenvalue), "
                f"got {self.Lambda12_0!r}"
            )

    @property
    def mu1_star(self) -> float:
        """tan θ1*."""
        return math.tan(math.radians(self.theta1_star_deg))

    @property
    def mu2_star(self) -> float:
        """tan θ2*."""
        return math.tan(math.radians(self.theta2_star_deg))


@dataclass(frozen=True)
class AnisotropicRheology:
    """Anisotropic, non-collinear rheology (Eqs 31, 40, 42–44). No arguments: the paper's model.

    Parameters
    ----------
    coefficients : AnisotropicCoefficients
        Defaults to the paper's fit.

    Notes
    -----
    With linear Δφ(I) and Λ12(I), Eq 42b is not monotone for all I (μ → 0 as Δφ → −45°).
    The flowing branch is 0 <= I < ``max_inertial_number``, the first maximum of μ(I) found by
    scanning dμ/dI on a geometric grid up to the first breakdown point (|Δφ| = 45° or
    Λ12 = −2, or I = 1e6) and refining with ``brentq``; ``friction_bounds[1]`` is μ there.
    If β_φ = β12 = 0 μ(I) is monotone and mu_max is its I → ∞ limit (Eq 42b with
    s_D* = tan θ2*). ``inertial_number`` inverts on this branch only.
    """

    coefficients: AnisotropicCoefficients = field(default_factory=AnisotropicCoefficients)
    name: ClassVar[str] = "anisotropic"
    #: The coefficients of s_D*(I) (Eq 40d: θ1*, θ2*, I0*), which with Λ12 and Δφ set the
    #: friction (Eq 42b): what a joint non-local fit refits
    #: (``solver.fluidity_calibration.calibrate_nonlocal(fit_friction=True)``).
    friction_coefficients: ClassVar[tuple[str, str, str]] = ("theta1_star_deg", "theta2_star_deg", "I0_star")

    def __post_init__(self):
        check_coefficients_type("AnisotropicRheology", self.coefficients, AnisotropicCoefficients)
        _ = self._branch  # fail early if the coefficients admit no steady flow

    @cached_property
    def breakdown_inertial_number(self) -> float:
        """End of the model's range: the smallest I at which Eq 31 stops being a shear stress
        (Δφ(I) reaches ±45°, where μ = 0, or Λ12(I) reaches −2, where λ1 stops being the
        largest eigenvalue); ∞ if never. 11.09 for the paper's coefficients. Functions of I
        raise ``ValueError`` beyond it."""
        c = self.coefficients
        ends = [math.inf]
        if c.beta_phi_deg != 0:
            target = -45.0 if c.beta_phi_deg > 0 else 45.0
            ends.append((c.delta_phi0_deg - target) / c.beta_phi_deg)
        if c.beta_12 > 0:
            ends.append((c.Lambda12_0 + 2) / c.beta_12)
        return float(min(ends))

    def _valid(self, I) -> np.ndarray:
        """Validated inertial numbers in the model's range [0, ``breakdown_inertial_number``]."""
        I = as_inertial_number(I)
        if I.size and float(I.max()) > self.breakdown_inertial_number:
            raise ValueError(
                f"inertial number I = {float(I.max()):g} is beyond the range of the anisotropic "
                f"model: at I = {self.breakdown_inertial_number:.6g} |lag angle| reaches 45 deg "
                "or Lambda12 reaches -2 (Eqs 40b-c), beyond which Eq 31 is no shear stress; its "
                f"flowing branch ends at I = {self.max_inertial_number:.6g}"
            )
        return I

    # --- the objective descriptors, Eq 40 ------------------------------------------------

    def _lag(self, I):
        c = self.coefficients
        return np.radians(c.delta_phi0_deg - c.beta_phi_deg * I)

    def _ratio(self, I):
        c = self.coefficients
        return c.Lambda12_0 - c.beta_12 * I

    def _sD(self, I):
        c = self.coefficients
        return saturating_friction(I, c.mu1_star, c.mu2_star, c.I0_star)

    def lag_angle(self, I):
        """Δφ(I) = Δφ0 − β_φ I in radians (Eq 40b), shape of ``I``."""
        return self._lag(self._valid(I))

    def eigenvalue_ratio(self, I):
        """Λ12(I) = Λ12⁰ − β12 I (Eq 40c), shape of ``I``."""
        return self._ratio(self._valid(I))

    def deviatoric_ratio(self, I):
        """s_D*(I) = tan θ1* + (tan θ2* − tan θ1*) I/(I0* + I) (Eq 40d), shape of ``I``."""
        return self._sD(self._valid(I))

    def pressure(self, sigma_zz):
        """p = σ_zz/β_p (Eq 40a), shape of ``sigma_zz`` (> 0).

        This p defines the inertial number (Eq 1). The mean stress of ``stress(I, σ_zz)`` is
        σ_zz/``pressure_ratio(I)``, within 0.07–0.65 % of it for the paper's coefficients at
        0 ≤ I ≤ 0.36.
        """
        return as_normal_stress(sigma_zz) / self.coefficients.beta_p

    def pressure_ratio(self, I):
        """σ_zz/p of the tensor of Eq 31, 3/(K + K_y + 1), shape of ``I``.

        Eq 40a models it by the constant β_p; for the paper's coefficients it is 1.0432 at
        I = 0, 1.0501 at I = 0.2 and 1.0492 at I = 0.36.
        """
        _, _, zz, _ = self._components(self._valid(I))
        return zz

    def eigenvalues(self, I, p):
        """Deviatoric eigenvalues (λ1, λ2, λ3) of Eq 42a.

        λ1 = s_D* p/√(1 + Λ12 + Λ12²), λ2 = Λ12 λ1, λ3 = −(1 + Λ12) λ1 (λ2 belongs to y).

        Parameters
        ----------
        I, p : array_like, broadcastable, shape (...)

        Returns
        -------
        ndarray, shape (..., 3)
        """
        I = self._valid(I)
        p = as_normal_stress(p, "p")
        ratio = self._ratio(I)
        lambda1 = self._sD(I) * p / np.sqrt(1 + ratio + ratio**2)
        return np.stack(np.broadcast_arrays(lambda1, ratio * lambda1, -(1 + ratio) * lambda1), axis=-1)

    # --- Cartesian components of Eq 31, scaled by p ---------------------------------------

    def _components(self, I):
        """(σ_xx, σ_yy, σ_zz, σ_xz)/p of Eq 31 (φ_ε = π/4)."""
        ratio = self._ratio(I)
        two_lag = 2 * self._lag(I)
        scale = self._sD(I) / np.sqrt(1 + ratio + ratio**2)  # λ1/p
        planar = 1 + ratio / 2
        xx = 1 + scale * (-planar * np.sin(two_lag) - ratio / 2)
        zz = 1 + scale * (planar * np.sin(two_lag) - ratio / 2)
        yy = 1 + scale * ratio
        xz = -scale * planar * np.cos(two_lag)
        return xx, yy, zz, xz

    def _friction(self, I):
        _, _, zz, xz = self._components(I)
        return -xz / zz

    def friction(self, I):
        """Cartesian friction μ = −σ_xz/σ_zz of the tensor of Eq 31, i.e. Eq 42b.

        Parameters
        ----------
        I : array_like, shape (...)
            Inertial number, finite and >= 0. Values beyond ``max_inertial_number`` are
            evaluated but lie on the non-physical, decreasing branch; values beyond the
            breakdown of Eqs 40b–c (Δφ = ±45° or Λ12 = −2; I = 11.09 for the paper's
            coefficients) raise ``ValueError``, as for every function of I of this model.

        Returns
        -------
        ndarray, shape (...)
        """
        return self._friction(self._valid(I))

    def _friction_derivative(self, I):
        c = self.coefficients
        s = self._sD(I)
        ds = saturating_friction_derivative(I, c.mu1_star, c.mu2_star, c.I0_star)
        ratio = self._ratio(I)
        dratio = -c.beta_12
        two_lag = 2 * self._lag(I)
        dtwo_lag = -2 * math.radians(c.beta_phi_deg)
        root = np.sqrt(1 + ratio + ratio**2)
        droot = (1 + 2 * ratio) * dratio / (2 * root)
        sin, cos = np.sin(two_lag), np.cos(two_lag)
        # μ = N/M with N = s(Λ+2) cos 2Δφ, M = 2√Q + s(Λ+2) sin 2Δφ − sΛ (Eq 42b rearranged).
        g = s * (ratio + 2)
        dg = ds * (ratio + 2) + s * dratio
        numerator = g * cos
        dnumerator = dg * cos - g * sin * dtwo_lag
        denominator = 2 * root + g * sin - s * ratio
        ddenominator = 2 * droot + dg * sin + g * cos * dtwo_lag - ds * ratio - s * dratio
        return (dnumerator * denominator - numerator * ddenominator) / denominator**2

    def friction_derivative(self, I):
        """Analytic dμ/dI of Eq 42b, shape of ``I``."""
        return self._friction_derivative(self._valid(I))

    def small_inertia_friction(self) -> float:
        """tan θ1 predicted by Eq 43 (the limit Δφ → 0, I → 0 of Eq 42b).

        tan θ1 ≈ −(1 + Λ12⁰/2) / (Λ12⁰/2 − √(1 + Λ12⁰ + Λ12⁰²)/tan θ1*).
        """
        c = self.coefficients
        L = c.Lambda12_0
        return -(1 + L / 2) / (L / 2 - math.sqrt(1 + L + L**2) / c.mu1_star)

    def stress_ratio_xx(self, I):
        """K = σ_xx/σ_zz = 1 − 2 tan(2Δφ) μ (Eq 44 with the sign derived from Eq 31), shape of ``I``."""
        xx, _, zz, _ = self._components(self._valid(I))
        return xx / zz

    def stress_ratio_yy(self, I):
        """K_y = σ_yy/σ_zz of the tensor of Eq 31, shape of ``I``."""
        _, yy, zz, _ = self._components(self._valid(I))
        return yy / zz

    def normal_stress_differences(self, I):
        """(N1, N2) = ((σ_xx − σ_zz)/p, (σ_zz − σ_yy)/p) (Sec. I C), each of the shape of ``I``."""
        xx, yy, zz, _ = self._components(self._valid(I))
        return xx - zz, zz - yy

    def stress(self, I, sigma_zz):
        """Cartesian stress of Eq 31 (φ_ε = π/4) scaled to the given σ_zz.

        σ = σ_zz [[K, 0, −μ], [0, K_y, 0], [−μ, 0, 1]] with K, K_y and μ the component ratios
        of Eq 31 (``stress_ratio_xx``, ``stress_ratio_yy``, ``friction``). Exact: the zz
        component is ``sigma_zz``; −σ_xz/σ_zz is ``friction(I)`` (Eq 42b); the objective
        descriptors of the tensor are Δφ(I), Λ12(I), s_D*(I) (Eqs 40b–d, independent of its
        scale); K is Eq 44 (sign corrected). Approximate: the mean stress tr σ/3 is
        σ_zz/``pressure_ratio(I)``, which Eq 40a models as σ_zz/β_p (``pressure``) to
        0.07–0.65 % for the paper's coefficients at 0 ≤ I ≤ 0.36; the model over-determines
        σ_zz/p (``docs/theory.md``, derivation 3).

        Parameters
        ----------
        I : array_like, shape (...)
            Inertial number (see ``friction``).
        sigma_zz : array_like, broadcastable with ``I``
            Normal stress σ_zz > 0 (compression positive).

        Returns
        -------
        ndarray, shape (..., 3, 3)
        """
        I = self._valid(I)
        sigma = as_normal_stress(sigma_zz)
        xx, yy, zz, xz = self._components(I)
        sigma, K, K_y, shear = np.broadcast_arrays(sigma, xx / zz, yy / zz, xz / zz)
        out = np.zeros(sigma.shape + (3, 3))
        out[..., 0, 0] = sigma * K
        out[..., 1, 1] = sigma * K_y
        out[..., 2, 2] = sigma
        out[..., 0, 2] = out[..., 2, 0] = sigma * shear
        return out

    # --- the flowing branch and its inversion ---------------------------------------------

    def _scan_end(self) -> float:
        """``breakdown_inertial_number``, or SCAN_I_MAX if the model never breaks down."""
        return min(SCAN_I_MAX, self.breakdown_inertial_number)

    @cached_property
    def _branch(self) -> tuple[float, float]:
        """(I_max, mu_max) of the flowing branch; see the class notes."""
        c = self.coefficients
        end = self._scan_end()
        grid = np.concatenate([[0.0], np.geomspace(min(1e-6, end / 10), end, 4000)])
        derivative = self._friction_derivative(grid)
        _, _, zz, _ = self._components(grid)
        if not derivative[0] > 0:
            raise ValueError(
                f"AnisotropicRheology: mu(I) does not increase from I = 0 "
                f"(dmu/dI(0) = {derivative[0]:.3g}) for {c}; no steady flow range"
            )
        falling = np.nonzero(derivative <= 0)[0]
        if falling.size:
            k = falling[0]
            I_max = brentq(self._friction_derivative, grid[k - 1], grid[k], xtol=1e-14, rtol=1e-14)
            branch_zz = zz[:k]
        elif c.beta_phi_deg == 0 and c.beta_12 == 0:
            I_max = math.inf
            branch_zz = zz
        else:
            I_max = end  # monotone on the whole scanned range: take μ(end) as the limit
            branch_zz = zz
        if not (branch_zz > 0).all():
            raise ValueError(f"AnisotropicRheology: sigma_zz/p <= 0 on the flowing branch for {c}")
        if math.isinf(I_max):
            ratio = c.Lambda12_0
            two_lag = 2 * math.radians(c.delta_phi0_deg)
            scale = c.mu2_star / math.sqrt(1 + ratio + ratio**2)
            planar = 1 + ratio / 2
            mu_max = scale * planar * math.cos(two_lag) / (
                1 + scale * (planar * math.sin(two_lag) - ratio / 2)
            )
        else:
            mu_max = float(self._friction(np.float64(I_max)))
        return float(I_max), float(mu_max)

    @property
    def max_inertial_number(self) -> float:
        """End of the flowing branch (where μ(I) has its first maximum; ∞ if monotone)."""
        return self._branch[0]

    @property
    def friction_bounds(self) -> tuple[float, float]:
        """``(mu_arrest, mu_max)`` = (μ(0), sup of μ on the flowing branch)."""
        return (float(self._friction(np.float64(0.0))), self._branch[1])

    def inertial_number(self, mu):
        """Invert Eq 42b on the flowing branch (vectorised bracketed root finding).

        Parameters
        ----------
        mu : array_like, shape (...)
            Friction tan θ.

        Returns
        -------
        ndarray, shape (...)
            0 where μ <= mu_arrest (arrested).

        Raises
        ------
        NoSteadyFlowError
            If any μ >= mu_max.
        ValueError
            If μ contains NaN (or is no number).
        """
        mu = as_friction(mu)
        mu_arrest, mu_max = self.friction_bounds
        require_steady_flow("anisotropic", mu, mu_arrest, mu_max)
        flowing = mu > mu_arrest
        result = np.zeros(mu.shape)
        if not flowing.any():
            return result
        target = mu[flowing]
        I_max = self.max_inertial_number
        upper = SCAN_I_MAX if math.isinf(I_max) else I_max
        result[flowing] = _find_roots(lambda I, m: self._friction(I) - m, upper, target)
        return result


def _find_roots(function, upper: float, target: np.ndarray) -> np.ndarray:
    """Roots of ``function(I, target) = 0`` in [0, upper], elementwise (increasing function)."""
    try:
        from scipy.optimize.elementwise import find_root
    except ImportError:  # scipy < 1.15: one brentq per element
        return np.array([brentq(function, 0.0, upper, args=(m,), xtol=1e-15) for m in target])
    result = find_root(function, (np.zeros_like(target), np.full_like(target, upper)), args=(target,))
    if not np.all(result.success):
        raise RuntimeError("inertial_number: root finding failed to converge")
    return result.x
