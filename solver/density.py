"""Density closures: the volume fraction ν as a function of the inertial number.

The bulk density is ρ = ρ_p ν with the particle density ρ_p = 6/π (d = m = 1). The solver
keeps ρ(z) and the lithostatic normal stress σ_zz(z) = ∫_z^h ρ g cos θ dz' (Eq 36) consistent:
when ν depends on I it iterates (Picard) between the velocity and the density, see
``docs/solver.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

__all__ = ["PARTICLE_DENSITY", "ConstantVolumeFraction", "LinearVolumeFraction"]

#: Particle density ρ_p = m/𝒱 = 6/π in units d = m = 1.
PARTICLE_DENSITY = 6.0 / math.pi


def _check_number(owner: str, name: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{owner}: {name} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{owner}: {name} must be finite, got {value!r}")


@dataclass(frozen=True)
class ConstantVolumeFraction:
    """Constant volume fraction ν(I) = ν̄.

    Parameters
    ----------
    volume_fraction : float
        ν̄ in (0, 1). Default 0.58, a typical dense-flow value (the paper's reference flow at
        θ = 28° has ν̄ ≈ 0.53, Sec. V C, Fig. 7).
    """

    volume_fraction: float = 0.58
    depends_on_inertial_number: ClassVar[bool] = False

    def __post_init__(self) -> None:
        _check_number("ConstantVolumeFraction", "volume_fraction", self.volume_fraction)
        if not 0.0 < self.volume_fraction < 1.0:
            raise ValueError(
                "ConstantVolumeFraction: volume_fraction must lie in (0, 1), "
                f"got {self.volume_fraction!r}"
            )

    def __call__(self, inertial_number) -> np.ndarray:
        """ν at the given inertial numbers (any shape), here the constant ν̄."""
        return np.full(np.shape(inertial_number), float(self.volume_fraction))


@dataclass(frozen=True)
class LinearVolumeFraction:
    """Linear dilatancy closure ν(I) = ν₀ − a I.

    Parameters
    ----------
    nu_0 : float
        Volume fraction at arrest ν₀, in (0, 1).
    slope : float
        Dilatancy slope a ≥ 0 (ν decreases as the flow becomes more inertial).

    Raises
    ------
    ValueError
        From ``__call__`` if ν(I) leaves (0, 1) for the inertial numbers of the flow.
    """

    nu_0: float
    slope: float
    depends_on_inertial_number: ClassVar[bool] = True

    def __post_init__(self) -> None:
        _check_number("LinearVolumeFraction", "nu_0", self.nu_0)
        _check_number("LinearVolumeFraction", "slope", self.slope)
        if not 0.0 < self.nu_0 < 1.0:
            raise ValueError(f"LinearVolumeFraction: nu_0 must lie in (0, 1), got {self.nu_0!r}")
        if self.slope < 0.0:
            raise ValueError(f"LinearVolumeFraction: slope must be >= 0, got {self.slope!r}")

    def __call__(self, inertial_number) -> np.ndarray:
        """ν(I) = ν₀ − a I, same shape as ``inertial_number``."""
        I = np.asarray(inertial_number, dtype=float)
        nu = self.nu_0 - self.slope * I
        if nu.size and not (np.all(nu > 0.0) and np.all(nu < 1.0)):
            bad = float(np.max(I))
            raise ValueError(
                f"LinearVolumeFraction(nu_0={self.nu_0}, slope={self.slope}): volume fraction "
                f"leaves (0, 1) at I = {bad:g} (nu = {self.nu_0 - self.slope * bad:g})"
            )
        return nu
