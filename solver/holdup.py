"""Steady flow of a layer of given mass holdup (mass per unit base area).

A DEM run fixes the mass per unit base area M = N m/(l_x l_y), not the height of a continuum
layer; with a density closure ν(I) the height h of the layer that holds M depends on the flow.
:func:`solve_steady_for_mass` finds h with ∫_0^h ρ dz = M for any rheology: for a local model
I and ν are uniform and h = M/(ρ_p ν(I_θ)) at once; for a non-local one I(z) varies and the
fixed point h ← h M/M(h) converges in a few solves (M(h) is nearly proportional to h).
"""

from __future__ import annotations

import dataclasses
import math

from .density import PARTICLE_DENSITY
from .discretisation import GRAVITY
from .problem import ChuteProblem
from .steady import solve_steady

__all__ = ["solve_steady_for_mass", "MASS_TOLERANCE"]

#: Relative tolerance on the mass holdup.
MASS_TOLERANCE = 1e-10
MAX_MASS_ITERATIONS = 30


def _mass(profile) -> float:
    # σ_zz(0) = g cos θ ∫_0^h ρ dz exactly (the discrete lithostatic balance)
    return float(profile.sigma_zz[0]) / (GRAVITY * math.cos(math.radians(profile.theta_deg)))


def solve_steady_for_mass(problem: ChuteProblem, mass: float, solve=solve_steady,
                          height_guess: float | None = None):
    """``solve`` (default :func:`solver.solve_steady`) of ``problem`` with its height replaced
    by the one that holds the mass per unit base area ``mass`` (m d⁻²); ``height_guess``
    (e.g. the height of a similar solve) saves solves.

    Returns
    -------
    FlowProfile
        Its ``height`` is the layer's height; ∫ρ dz = ``mass`` to 1e-10.

    Raises
    ------
    ValueError
        If ``mass`` is not a finite number > 0.
    RuntimeError
        If the height iteration does not converge.
    """
    if isinstance(mass, bool) or not isinstance(mass, (int, float)) or not math.isfinite(mass) or mass <= 0:
        raise ValueError(f"solve_steady_for_mass: mass must be a finite number > 0, got {mass!r}")
    rheology = problem.rheology
    mu = math.tan(problem.theta)
    mu_arrest, mu_max = rheology.friction_bounds
    homogeneous = getattr(rheology, "homogeneous_inertial_number", rheology.inertial_number)  # F6
    I_theta = float(homogeneous(mu)) if mu_arrest < mu < mu_max else 0.0
    height = mass / (PARTICLE_DENSITY * float(problem.density(I_theta)))
    if height_guess is not None and math.isfinite(height_guess) and height_guess > 0:
        height = float(height_guess)
    previous = None  # (height, mass error) of the last solve, for secant steps
    for _ in range(MAX_MASS_ITERATIONS):
        profile = solve(dataclasses.replace(problem, height=height))
        held = _mass(profile)
        error = held - mass
        if abs(error) <= MASS_TOLERANCE * mass:
            return profile
        if previous is None or previous[1] == error:
            update = height * mass / held  # M(h) ≈ ρ̄ h: the first step
        else:
            update = height - error * (height - previous[0]) / (error - previous[1])
        previous = (height, error)
        height = update if update > 0 else 0.5 * height
    raise RuntimeError(f"solve_steady_for_mass: the height holding mass {mass:g} did not converge "
                       f"in {MAX_MASS_ITERATIONS} solves (last relative error {error / mass:.3e})")
