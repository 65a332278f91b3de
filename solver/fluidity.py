"""Chute flow with the non-local fluidity rheology (``rheology.NonlocalRheology``).

The fluidity g lives on the same mesh and P1/P2 space as the velocity. Its weak form
(``rheology.fluidity``, F1, F4; test functions w, w(0) = 0 if ℓ_b = 0):

    ∫ t₀ ∂g/∂t w + ∫ A² d² g' w' + (A² d²/ℓ_b) g(0) w(0) − ∫ [(μ − μ_s) g − c(μ, p) g²] w = 0,

the zero-flux surface condition being natural. In **steady** uniform flow the momentum balance
fixes μ = tan θ everywhere, so g solves this semilinear problem alone; then γ̇ = μ g and the
velocity follows by integration (nodally exact: ∫ u' v' = ∫ γ̇ v'). Whether the layer flows is
decided first, from the principal eigenvalue λ₁ of the discrete A² d² (−∂²/∂z²) with the
boundary conditions: the trivial solution g = 0 is the only non-negative one when
λ₁ ≥ tan θ − μ_s (the layer is thinner than h_stop, F5), otherwise Newton from the local branch
g_loc (a supersolution, so the iterates decrease monotonically to the positive solution) finds
the flowing state. With friction weakening (F6) or cooperativity decay (F7) rest and flow may
coexist below h_start: Newton
starts from the homogeneous flow g*, and where it fails or collapses to rest near the fold of
the flowing branch, ``solver.arrest.FlowingBranch`` decides (arrested below the fold) and
gives the start. **Transient** flow couples the fluidity to the momentum balance,
ρ ∂u/∂t = ∂τ/∂z + ρ g sin θ with τ = p γ̇/(g + ε) (ε the problem's regularisation: a layer
with no fluidity creeps at γ̇ = μ ε, like the local solver's), solved by backward Euler with a
monolithic Newton iteration on (u, g).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sparse
import scipy.sparse.linalg as sparse_linalg
from skfem import asm, condense, solve

from rheology.fluidity import NonlocalRheology

from . import forms
from .density import PARTICLE_DENSITY
from .discretisation import GRAVITY, ChuteDiscretisation, sampled_inertial_number, sampled_profile
from .problem import ChuteProblem

__all__ = ["FluidityDiscretisation", "FluidityCollapse", "solve_steady_nonlocal", "MAX_DENSITY_INERTIAL_NUMBER"]

#: The density closure ν(I) is evaluated at min(I, this, the local model's I_max): near the
#: free surface I = μ g d √(ρ_p/p) grows without bound as p → 0, far beyond the dense range
#: the closures describe.
MAX_DENSITY_INERTIAL_NUMBER = 1.0
#: Newton on g stops when ‖R‖ ≤ this × the size of the terms that cancel in R (|K||g| and the
#: reaction's parts), a few hundred times their round-off (eps per term), or when its
#: correction is below ``FLUIDITY_STEP_TOLERANCE`` × max g (quadratic convergence ends there).
FLUIDITY_TOLERANCE = 1e-13
FLUIDITY_STEP_TOLERANCE = 1e-14
MAX_FLUIDITY_ITERATIONS = 100
DENSITY_TOLERANCE = 1e-12
#: With a density closure, iterations go on past MAX_FLUIDITY_ITERATIONS, up to this many, while
#: the residual stays within this fraction of its scale and only the density is still settling.
MAX_DENSITY_ITERATIONS = 5000
DENSITY_COUPLED_TOLERANCE = 1e-9


class FluidityDiscretisation:
    """The fluidity operators on a :class:`~solver.discretisation.ChuteDiscretisation`.

    Parameters
    ----------
    discretisation : ChuteDiscretisation
        Its problem's rheology must be a :class:`rheology.NonlocalRheology`.

    Attributes
    ----------
    stiffness : sparse matrix, shape (n_dofs, n_dofs)
        A² d² ∫ g' w' plus the Robin term (A² d²/ℓ_b) at the base DOF (ℓ_b > 0).
    mass : sparse matrix, shape (n_dofs, n_dofs)
        ∫ g w.
    free_dofs : ndarray of int
        All DOFs, or all but the base one when ℓ_b = 0 (g(0) = 0).
    """

    def __init__(self, discretisation: ChuteDiscretisation):
        model = discretisation.problem.rheology
        if not isinstance(model, NonlocalRheology):
            raise ValueError("FluidityDiscretisation needs a problem with a NonlocalRheology, "
                             f"got {type(model).__name__}")
        self.discretisation = discretisation
        self.model = model
        c = model.coefficients
        self.diffusivity = c.nonlocal_amplitude ** 2  # A² d², d = 1
        basis = discretisation.basis
        shape = discretisation.z_quadrature.shape
        stiffness = asm(forms.weighted_laplace, basis, weight=np.full(shape, self.diffusivity))
        self.dirichlet = c.base_fluidity_length == 0.0
        base = discretisation.base_dof
        if not self.dirichlet:
            robin = np.zeros(discretisation.n_dofs)
            robin[base] = self.diffusivity / c.base_fluidity_length
            stiffness = stiffness + sparse.diags(robin)
        self.stiffness = stiffness.tocsr()
        self.mass = asm(forms.weighted_mass, basis, weight=np.ones(shape)).tocsr()
        self.velocity_stiffness = asm(forms.weighted_laplace, basis, weight=np.ones(shape))
        dofs = np.arange(discretisation.n_dofs)
        self.free_dofs = dofs[dofs != base] if self.dirichlet else dofs

    def principal_eigenvalue(self) -> float:
        """λ₁ of K φ = λ M φ on the free DOFs (smallest; the layer flows iff λ₁ < tan θ − μ_s).

        K is symmetric positive definite (the base condition pins or damps g), so shift-invert
        about 0 finds λ₁ from one sparse factorisation.
        """
        free = self.free_dofs
        K = self.stiffness[free][:, free].tocsc()
        M = self.mass[free][:, free].tocsc()
        value = sparse_linalg.eigsh(K, k=1, M=M, sigma=0.0, which="LM", return_eigenvectors=False)
        return float(value[0])

    def steady_residual(self, g, mu, pressure_quadrature):
        """Residual of the steady fluidity equation at uniform friction ``mu``, the reaction's
        derivative in g and the reaction (``NonlocalRheology.fluidity_source``, F1 and F6), the
        last two at the quadrature points."""
        gq = np.asarray(self.discretisation.basis.interpolate(g))
        r, dr, _ = self.model.fluidity_source(mu, gq, pressure_quadrature, mu_derivative=False)
        residual = self.stiffness @ g - asm(forms.source, self.discretisation.basis, source=r)
        return residual, dr, r

    def steady(self, mu: float, pressure_quadrature, g0, source_quadrature=None,
               pressure_update=None) -> tuple[np.ndarray, int]:
        """Positive steady fluidity at uniform friction ``mu`` by Newton from ``g0``.

        ``g0`` should be a supersolution (the homogeneous flow g*, ``homogeneous_fluidity``, is one). ``source_quadrature``
        adds ∫ s w to the right-hand side (s at the quadrature points; manufactured solutions).
        ``pressure_update(g) -> (pressure_quadrature, change)``, if given, is called after every
        Newton step (a density that depends on the flow): the iteration ends when the residual
        has converged and the returned change is below ``DENSITY_TOLERANCE``.
        Returns (g, iterations).

        Raises
        ------
        RuntimeError
            If the iteration does not converge, or converges to g = 0.
        """
        basis = self.discretisation.basis
        free = self.free_dofs
        g = np.array(g0, dtype=float)
        if self.dirichlet:
            g[self.discretisation.base_dof] = 0.0
        magnitude = abs(self.stiffness)
        extra = 0.0 if source_quadrature is None else asm(forms.source, basis, source=source_quadrature)
        change = 0.0
        # the density coupling converges linearly, slowly near the fold of a weakening model
        limit = MAX_FLUIDITY_ITERATIONS if pressure_update is None else MAX_DENSITY_ITERATIONS
        for iteration in range(limit + 1):
            residual, dr, _ = self.steady_residual(g, mu, pressure_quadrature)
            residual = residual - extra
            # the size of the terms that cancel in R: its round-off floor is ~ eps × this
            terms = self.model.fluidity_source_scale(mu, np.asarray(basis.interpolate(g)), pressure_quadrature)
            if source_quadrature is not None:
                terms = terms + np.abs(source_quadrature)
            scale = (np.linalg.norm((magnitude @ np.abs(g))[free])
                     + np.linalg.norm(asm(forms.source, basis, source=terms)[free]))
            norm = float(np.linalg.norm(residual[free]))
            settled = change < DENSITY_TOLERANCE
            if norm <= FLUIDITY_TOLERANCE * max(scale, 1e-300) and settled:
                break
            if iteration == limit or (iteration >= MAX_FLUIDITY_ITERATIONS
                                      and norm > DENSITY_COUPLED_TOLERANCE * max(scale, 1e-300)):
                raise RuntimeError(f"the fluidity iteration did not converge in {iteration} "
                                   f"iterations (residual {norm:.3e}, density change {change:.3e}); "
                                   "try more elements")
            jacobian = self.stiffness - asm(forms.weighted_mass, basis, weight=dr)
            if self.dirichlet:
                step = solve(*condense(jacobian, -residual, D=np.array([self.discretisation.base_dof]),
                                       x=np.zeros_like(g)))
            else:
                step = solve(jacobian, -residual)
            g = np.maximum(g + step, 0.0)  # projected Newton: the fluidity is never negative
            if pressure_update is not None:
                pressure_quadrature, change = pressure_update(g)
            if (np.max(np.abs(step)) <= FLUIDITY_STEP_TOLERANCE * np.max(g)
                    and change < DENSITY_TOLERANCE):
                iteration += 1
                break
        if not np.max(g) > 0.0:
            raise FluidityCollapse("the fluidity iteration converged to g = 0, the arrested state, "
                                   "from a flowing start")
        return g, iteration


class FluidityCollapse(RuntimeError):
    """The steady fluidity iteration from a flowing start ended at g = 0 (no flowing branch)."""


def _density_inertial_number(model: NonlocalRheology, I):
    return np.minimum(I, min(MAX_DENSITY_INERTIAL_NUMBER, model.max_inertial_number))


def solve_steady_nonlocal(problem: ChuteProblem):
    """Steady uniform flow of ``problem`` with a :class:`rheology.NonlocalRheology`.

    See the module docstring. With a density closure ν(I) the density is updated from the
    fluidity after every Newton step until max |Δν| < 1e-12, ν evaluated at min(I, 1, I_max).

    Returns
    -------
    FlowProfile
        With ``fluidity`` g(z); ``status == "arrested"`` (u = g = 0, static stress) when
        tan θ ≤ μ_s or the layer is thinner than the stopping height.

    Raises
    ------
    NoSteadyFlowError
        If tan θ ≥ μ_max of the local model.
    RuntimeError
        If an iteration does not converge.
    """
    from .steady import check_steady_flow_exists

    model = problem.rheology
    flowing = check_steady_flow_exists(model, problem.theta_deg)
    discretisation = ChuteDiscretisation(problem)
    fluidity = FluidityDiscretisation(discretisation)
    theta = problem.theta
    mu = math.tan(theta)
    if flowing and model.has_closed_form_stopping_height:
        flowing = fluidity.principal_eigenvalue() < mu - model.yield_friction
    closure = problem.density
    shape = discretisation.z_quadrature.shape
    volume_fraction = closure(np.zeros(shape) if not flowing else
                              np.full(shape, float(_density_inertial_number(model, model.homogeneous_inertial_number(mu)))))

    def arrested():
        nu = closure(np.zeros(shape))
        _, sigma_dofs, mass = discretisation.lithostatic(PARTICLE_DENSITY * nu, theta)
        return nonlocal_profile(discretisation, np.full(discretisation.n_dofs, float(problem.slip_velocity)),
                                np.zeros(discretisation.n_dofs), sigma_dofs, problem.theta_deg,
                                status="arrested", basal_shear_stress=mass * math.sin(theta),
                                volume_fraction_dofs=None)

    if not flowing:
        return arrested()
    def pressure_of(nu):
        sigma_q, _, _ = discretisation.lithostatic(PARTICLE_DENSITY * nu, theta)
        return np.asarray(model.pressure(sigma_q), dtype=float)

    state = {"volume_fraction": volume_fraction, "pressure": pressure_of(volume_fraction)}

    def pressure_update(g):
        # the density of the current iterate (a Picard update merged into the Newton steps)
        pressure_q = state["pressure"]
        I_q = mu * np.asarray(discretisation.basis.interpolate(g)) * np.sqrt(PARTICLE_DENSITY / pressure_q)
        updated = closure(_density_inertial_number(model, I_q))
        change = float(np.max(np.abs(updated - state["volume_fraction"])))
        state["volume_fraction"], state["pressure"] = updated, pressure_of(updated)
        return state["pressure"], change

    _, sigma_dofs, _ = discretisation.lithostatic(PARTICLE_DENSITY * volume_fraction, theta)
    pressure_dofs = np.asarray(model.pressure(np.maximum(sigma_dofs, sigma_dofs.max() * 1e-12)))
    start = model.homogeneous_fluidity(mu, pressure_dofs)
    update = pressure_update if closure.depends_on_inertial_number else None
    if not model.has_closed_form_stopping_height:
        initial_state = dict(state)
        try:
            g, _ = fluidity.steady(mu, state["pressure"], start, pressure_update=update)
        except RuntimeError:
            # Newton from the homogeneous flow may pass the flowing branch near its fold (the
            # reaction F6 is not concave): start from the branch followed through the fold
            from .arrest import FlowingBranch

            point = FlowingBranch.of_problem(problem).at_height(problem.height)
            if point is None:
                return arrested()
            state.update(initial_state)
            g = np.empty(discretisation.n_dofs)
            g[discretisation.output_order] = point.fluidity  # the same mesh, scaled by h
            if update is not None:  # the branch's layer has the density of I = 0
                try:
                    g, _ = fluidity.steady(mu, state["pressure"], g, pressure_update=update)
                except FluidityCollapse:
                    return arrested()
    else:
        g, _ = fluidity.steady(mu, state["pressure"], start, pressure_update=update)
    volume_fraction = state["volume_fraction"]
    sigma_q, sigma_dofs, mass = discretisation.lithostatic(PARTICLE_DENSITY * volume_fraction, theta)
    u = velocity_from_fluidity(fluidity, mu * g, _basal_velocity(problem, mass))
    return nonlocal_profile(discretisation, u, g, sigma_dofs, problem.theta_deg,
                            basal_shear_stress=mass * math.sin(theta))


def _basal_velocity(problem: ChuteProblem, mass: float) -> float:
    """u(0): the prescribed slip velocity, or τ(0)/k for the slip law (τ(0) = weight · sin θ)."""
    if problem.slip_coefficient is None:
        return float(problem.slip_velocity)
    return GRAVITY * mass * math.sin(problem.theta) / problem.slip_coefficient


def velocity_from_fluidity(fluidity: FluidityDiscretisation, shear_rate_dofs, u_base: float):
    """u with u' the FE field γ̇ = μ g and u(0) = ``u_base``: ∫ u' v' = ∫ γ̇ v' (nodally exact)."""
    discretisation = fluidity.discretisation
    basis = discretisation.basis
    gamma_q = np.asarray(basis.interpolate(shear_rate_dofs))
    load = asm(forms.gradient_source, basis, source=gamma_q)
    x = np.zeros(discretisation.n_dofs)
    x[discretisation.base_dof] = u_base
    return solve(*condense(fluidity.velocity_stiffness, load, D=np.array([discretisation.base_dof]), x=x))


def nonlocal_profile(discretisation: ChuteDiscretisation, u, g, sigma_dofs, theta_deg: float, *,
                     status: str = "flowing", basal_shear_stress: float = math.nan,
                     time: float | None = None, volume_fraction_dofs=None, friction_dofs=None,
                     shear_rate_dofs=None):
    """Sample a non-local solution at the DOFs (increasing z) into a :class:`FlowProfile`.

    The shear stress is −σ_xz = μ σ_zz with μ = tan θ (steady) or ``friction_dofs`` (transient),
    the shear rate μ g or ``shear_rate_dofs``;
    the other stress components are the local model's at the actual inertial number
    I = μ g d √(ρ_p/p) (capped at its I_max); at the free surface (p = 0) I is the value of the
    point below.
    """
    problem = discretisation.problem
    model = problem.rheology
    z = discretisation.z_output
    velocity = discretisation.sorted(u)
    fluidity = discretisation.sorted(g)
    sigma = discretisation.sorted(sigma_dofs)
    mu = (np.full(z.shape, math.tan(math.radians(theta_deg))) if friction_dofs is None
          else discretisation.sorted(friction_dofs))
    if status != "flowing":
        shear_rate = np.zeros_like(z)
    elif shear_rate_dofs is None:
        shear_rate = mu * fluidity
    else:
        shear_rate = discretisation.sorted(shear_rate_dofs)
    _, pressure, I = sampled_inertial_number(model, sigma, shear_rate)
    if volume_fraction_dofs is None:
        volume_fraction = problem.density(_density_inertial_number(model, I))
    else:
        volume_fraction = discretisation.sorted(volume_fraction_dofs)
    return sampled_profile(problem, model, z, velocity, shear_rate, I, volume_fraction, sigma, pressure,
                           mu * sigma, theta_deg=theta_deg, status=status,
                           basal_shear_stress=basal_shear_stress, time=time,
                           regularisation=math.nan if time is None else discretisation.epsilon,  # steady: none
                           fluidity=fluidity)
