"""The isotropic, collinear μ(I) rheology (Eq 41; Eq 27 with p = σ_zz)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from .base import (
    CoefficientsMixin,
    as_friction,
    as_inertial_number,
    as_normal_stress,
    check_coefficients_type,
    check_friction_law,
)
from .errors import NoSteadyFlowError

__all__ = [
    "MuICoefficients",
    "MuIRheology",
    "require_steady_flow",
    "saturating_friction",
    "saturating_friction_derivative",
]


@dataclass(frozen=True)
class MuICoefficients(CoefficientsMixin):
    """Coefficients of μ(I) = tan θ1 + (tan θ2 − tan θ1) I/(I0 + I) (Eq 41).

    Defaults are the paper's fit (Sec. VI B): θ1 = 19.67°, θ2 = 39.89°, I0 = 0.617.

    Parameters
    ----------
    theta1_deg : float
        Arrest angle θ1 in degrees, 0 < θ1 < θ2.
    theta2_deg : float
        Limiting angle θ2 in degrees, θ1 < θ2 < 90.
    I0 : float
        Inertial-number scale, > 0.
    """

    theta1_deg: float = 19.67
    theta2_deg: float = 39.89
    I0: float = 0.617

    def __post_init__(self):
        owner = type(self).__name__
        check_friction_law(
            owner, "theta1_deg", self.theta1_deg, "theta2_deg", self.theta2_deg, "I0", self.I0
        )

    @property
    def mu1(self) -> float:
        """tan θ1, the arrest friction."""
        return math.tan(math.radians(self.theta1_deg))

    @property
    def mu2(self) -> float:
        """tan θ2, the friction approached as I → ∞."""
        return math.tan(math.radians(self.theta2_deg))


def no_steady_flow_message(model: str, mu_arrest: float, mu_max: float, worst: float) -> str:
    """One-line message naming the admissible range in μ and in degrees."""
    return (
        f"no steady flow for the {model} rheology at mu = {worst:.6g} "
        f"(theta = {math.degrees(math.atan(worst)):.4g} deg): steady flow needs "
        f"{mu_arrest:.6g} < mu < {mu_max:.6g}, i.e. "
        f"{math.degrees(math.atan(mu_arrest)):.4f} deg < theta < "
        f"{math.degrees(math.atan(mu_max)):.4f} deg"
    )


def saturating_friction(I: np.ndarray, mu1: float, mu2: float, I0: float) -> np.ndarray:
    """μ1 + (μ2 − μ1) I/(I0 + I): Eq 41, and s_D*(I) of Eq 40d with the starred coefficients.

    ``I`` is a validated float array of inertial numbers, shape (...); same shape returned.
    """
    return mu1 + (mu2 - mu1) * I / (I0 + I)


def saturating_friction_derivative(I: np.ndarray, mu1: float, mu2: float, I0: float) -> np.ndarray:
    """d/dI of :func:`saturating_friction`: (μ2 − μ1) I0/(I0 + I)², shape of ``I``."""
    # two divisions: (I0 + I)² overflows for I > 1e154, its quotient does not
    return (mu2 - mu1) * (I0 / (I0 + I)) / (I0 + I)


def require_steady_flow(model: str, mu: np.ndarray, mu_arrest: float, mu_max: float) -> None:
    """Raise :class:`NoSteadyFlowError` if any friction ``mu`` is >= ``mu_max``."""
    if (mu >= mu_max).any():
        raise NoSteadyFlowError(no_steady_flow_message(model, mu_arrest, mu_max, float(mu.max())))


@dataclass(frozen=True)
class MuIRheology:
    """Isotropic, collinear μ(I) rheology (Jop et al.; paper Eq 41).

    Stress (Eq 27 with p = σ_zz): σ = σ_zz 1 − μ(I) σ_zz (x z + z x), i.e. equal normal
    stresses and σ_xz = −μ σ_zz, so K = K_y = 1 and N1 = N2 = 0.

    Parameters
    ----------
    coefficients : MuICoefficients
        Defaults to the paper's fit.
    """

    coefficients: MuICoefficients = field(default_factory=MuICoefficients)
    name: ClassVar[str] = "mu-i"
    #: The coefficients of the friction law μ(I) (θ1, θ2, I0): what a joint non-local fit
    #: refits (``solver.fluidity_calibration.calibrate_nonlocal(fit_friction=True)``).
    friction_coefficients: ClassVar[tuple[str, str, str]] = ("theta1_deg", "theta2_deg", "I0")

    def __post_init__(self):
        check_coefficients_type("MuIRheology", self.coefficients, MuICoefficients)

    @property
    def friction_bounds(self) -> tuple[float, float]:
        """``(tan θ1, tan θ2)``: steady flow for tan θ1 < μ < tan θ2."""
        return (self.coefficients.mu1, self.coefficients.mu2)

    @property
    def max_inertial_number(self) -> float:
        """End of the flowing branch: μ(I) increases for all I, so ∞."""
        return math.inf

    def friction(self, I):
        """μ(I) = μ1 + (μ2 − μ1) I/(I0 + I), Eq 41.

        Parameters
        ----------
        I : array_like, shape (...)
            Inertial number, finite and >= 0 (``ValueError`` otherwise).

        Returns
        -------
        ndarray, shape (...)
            Increasing from tan θ1 at I = 0 towards its finite limit tan θ2 as I → ∞ (reached
            to round-off for I ≳ 1e16).
        """
        c = self.coefficients
        return saturating_friction(as_inertial_number(I), c.mu1, c.mu2, c.I0)

    def friction_derivative(self, I):
        """dμ/dI = (μ2 − μ1) I0/(I0 + I)², shape of ``I``."""
        c = self.coefficients
        return saturating_friction_derivative(as_inertial_number(I), c.mu1, c.mu2, c.I0)

    def inertial_number(self, mu):
        """Closed-form inverse of Eq 41: I = I0 (μ − μ1)/(μ2 − μ).

        Parameters
        ----------
        mu : array_like, shape (...)
            Friction tan θ.

        Returns
        -------
        ndarray, shape (...)
            0 where μ <= tan θ1 (arrested).

        Raises
        ------
        NoSteadyFlowError
            If any μ >= tan θ2.
        ValueError
            If μ contains NaN (or is no number).
        """
        mu = as_friction(mu)
        mu_arrest, mu_max = self.friction_bounds
        require_steady_flow("mu(I)", mu, mu_arrest, mu_max)
        flowing = mu > mu_arrest
        safe = np.where(flowing, mu, mu_arrest)
        return np.where(flowing, self.coefficients.I0 * (safe - mu_arrest) / (mu_max - safe), 0.0)

    def pressure(self, sigma_zz):
        """p = σ_zz (isotropic: β_p = 1), shape of ``sigma_zz`` (> 0)."""
        return as_normal_stress(sigma_zz).copy()

    def pressure_ratio(self, I):
        """σ_zz/p = 1 (isotropic), shape of ``I``."""
        return np.ones_like(as_inertial_number(I))

    def stress(self, I, sigma_zz):
        """Cartesian stress σ = σ_zz 1 − μ(I) σ_zz (x z + z x) (Eq 27, p = σ_zz).

        Parameters
        ----------
        I : array_like, shape (...)
            Inertial number, finite and >= 0.
        sigma_zz : array_like, broadcastable with ``I``
            Normal stress σ_zz > 0 (compression positive).

        Returns
        -------
        ndarray, shape (..., 3, 3)
            Its zz component is ``sigma_zz`` and −σ_xz/σ_zz is ``friction(I)``, exactly.
        """
        mu = self.friction(I)
        p = self.pressure(sigma_zz)
        mu, p = np.broadcast_arrays(mu, p)
        out = np.zeros(mu.shape + (3, 3))
        out[..., 0, 0] = out[..., 1, 1] = out[..., 2, 2] = p
        out[..., 0, 2] = out[..., 2, 0] = -mu * p
        return out

    def stress_ratio_xx(self, I):
        """K = σ_xx/σ_zz = 1 (isotropic), shape of ``I``."""
        return np.ones_like(as_inertial_number(I))

    def stress_ratio_yy(self, I):
        """K_y = σ_yy/σ_zz = 1 (isotropic), shape of ``I``."""
        return np.ones_like(as_inertial_number(I))

    def normal_stress_differences(self, I):
        """(N1, N2) = (0, 0), each of the shape of ``I``."""
        I = as_inertial_number(I)
        return np.zeros_like(I), np.zeros_like(I)
