"""Regularised shear stress τ(γ̇) = μ(I) σ_zz γ̇/√(γ̇² + ε²) and its tangent ∂τ/∂γ̇.

The μ(I) law has a yield stress: τ → μ(0) σ_zz > 0 as γ̇ → 0⁺, so the effective viscosity
η = μ σ_zz/γ̇ is unbounded. We regularise with the factor γ̇/√(γ̇² + ε²) (a smooth sign
function, as in the Bercovier–Engelman regularisation of Bingham fluids): τ is odd, smooth
and strictly increasing in γ̇, its tangent is bounded by σ_zz (μ(0)/ε + c μ'), and for
|γ̇| ≫ ε it differs from μ(I) σ_zz by a relative O(ε²/γ̇²). The inertial number is always
I = |γ̇| d √(ρ_p/p) with p = ``rheology.pressure(σ_zz)`` (Eq 1, Eq 40a).
"""

from __future__ import annotations

import numpy as np

from .density import PARTICLE_DENSITY

__all__ = ["inertial_number", "regularised_shear_stress"]


def inertial_number(rheology, shear_rate, sigma_zz) -> np.ndarray:
    """I = |γ̇| d √(ρ_p/p), p = rheology.pressure(σ_zz) > 0 (Eq 1); shape of the inputs."""
    pressure = np.asarray(rheology.pressure(sigma_zz), dtype=float)
    return np.abs(shear_rate) * np.sqrt(PARTICLE_DENSITY / pressure)


def _checked(values, what: str, rheology, I) -> np.ndarray:
    values = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(values)):
        bad = np.asarray(I)[~np.isfinite(values)]
        raise ValueError(
            f"rheology {getattr(rheology, 'name', rheology)!r} returned a non-finite {what} "
            f"at I = {float(bad.flat[0]):g} (of {bad.size} points)"
        )
    return values


def regularised_shear_stress(rheology, shear_rate, sigma_zz, epsilon, max_inertial_number=np.inf):
    """Regularised shear stress and its derivative with respect to the shear rate.

    Parameters
    ----------
    rheology : rheology.Rheology
    shear_rate : ndarray
        γ̇ = ∂u/∂z, any shape.
    sigma_zz : ndarray
        Normal stress σ_zz > 0, broadcastable to ``shear_rate``.
    epsilon : float
        Regularisation shear rate ε > 0.
    max_inertial_number : float
        I is capped here (where the friction of a model stops being monotone); beyond the
        cap τ still grows through the √(γ̇² + ε²) factor only.

    Returns
    -------
    shear_stress, tangent, inertial_number : ndarray
        τ = −σ_xz, ∂τ/∂γ̇ > 0 and I, all of the broadcast shape.
    """
    gamma = np.asarray(shear_rate, dtype=float)
    sigma = np.asarray(sigma_zz, dtype=float)
    scale = np.sqrt(PARTICLE_DENSITY / np.asarray(rheology.pressure(sigma), dtype=float))
    magnitude = np.abs(gamma)
    I = scale * magnitude
    capped = I > max_inertial_number
    I_eval = np.where(capped, max_inertial_number, I)
    mu = _checked(rheology.friction(I_eval), "friction", rheology, I_eval)
    dmu = _checked(rheology.friction_derivative(I_eval), "friction derivative", rheology, I_eval)
    dmu = np.where(capped, 0.0, dmu)
    root = np.sqrt(gamma * gamma + epsilon * epsilon)
    shear_stress = mu * sigma * gamma / root
    tangent = sigma * (dmu * scale * magnitude / root + mu * epsilon * epsilon / root**3)
    return shear_stress, tangent, I
