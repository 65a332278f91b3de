"""The isotropic, collinear μ(I) rheology (Eq 41; Eq 27 with p = σ_zz)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from .base import CoefficientsMixin, as_friction, as_inertial_number, check_angle_deg, check_positive
from .errors import NoSteadyFlowError

__all__ = ["MuICoefficients", "MuIRheology"]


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
        check_angle_deg(owner, "theta1_deg", self.theta1_deg)
        check_angle_deg(owner, "theta2_deg", self.theta2_deg)
        check_positive(owner, "I0", self.I0)
        if not self.theta1_deg < self.theta2_deg:
            raise ValueError(
                f"{owner}: need theta1_deg < theta2_deg, got {self.theta1_deg!r} >= {self.theta2_deg!r}"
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

    def __post_init__(self):
        if not isinstance(self.coefficients, MuICoefficients):
            raise ValueError(
                f"MuIRheology: coefficients must be MuICoefficients, got {type(self.coefficients).__name__}"
            )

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
            Inertial number, finite and >= 0.

        Returns
        -------
        ndarray, shape (...)
        """
        I = as_inertial_number(I)
        c = self.coefficients
        return c.mu1 + (c.mu2 - c.mu1) * I / (c.I0 + I)

    def friction_derivative(self, I):
        """dμ/dI = (μ2 − μ1) I0/(I0 + I)², shape of ``I``."""
        I = as_inertial_number(I)
        c = self.coefficients
        return (c.mu2 - c.mu1) * c.I0 / (c.I0 + I) ** 2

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
            If μ contains NaN.
        """
        mu = as_friction(mu)
        mu_arrest, mu_max = self.friction_bounds
        if (mu >= mu_max).any():
            raise NoSteadyFlowError(no_steady_flow_message("mu(I)", mu_arrest, mu_max, float(mu.max())))
        flowing = mu > mu_arrest
        safe = np.where(flowing, mu, mu_arrest)
        return np.where(flowing, self.coefficients.I0 * (safe - mu_arrest) / (mu_max - safe), 0.0)

    def pressure(self, sigma_zz):
        """p = σ_zz (isotropic: β_p = 1), shape of ``sigma_zz``."""
        sigma_zz = np.asarray(sigma_zz, dtype=float)
        if not np.isfinite(sigma_zz).all():
            raise ValueError("sigma_zz must be finite (got NaN or inf)")
        return sigma_zz.copy()

    def stress(self, I, sigma_zz):
        """Cartesian stress σ = σ_zz 1 − μ(I) σ_zz (x z + z x) (Eq 27, p = σ_zz).

        Parameters
        ----------
        I, sigma_zz : array_like, broadcastable, shape (...)

        Returns
        -------
        ndarray, shape (..., 3, 3)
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
