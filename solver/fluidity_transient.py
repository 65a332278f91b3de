"""Transient chute flow with the non-local fluidity: backward Euler, monolithic Newton on (u, g).

Per step (module ``solver.fluidity`` for the model), with τ = σ_zz γ̇/(g + ε) and μ = γ̇/(g + ε)
(the friction −σ_xz/σ_zz of the local models; p = ``pressure(σ_zz)`` enters I and c(μ, p)):

    ∫ ρ (u − uⁿ)/Δt v + ∫ τ v' − ∫ ρ g sin θ v [+ k u(0) v(0)] = 0,
    ∫ t₀ (g − gⁿ)/Δt w + ∫ A² d² g' w' + (A² d²/ℓ_b) g(0) w(0) − ∫ [(μ − μ_s) g − c(μ, p) g²] w = 0.

ε (``ChuteProblem.regularisation``) keeps τ finite where g = 0: such a layer creeps at
γ̇ = μ ε, and its friction μ = τ/σ_zz is still the one the momentum balance sets, so the fluidity
equation sees the stress of a static layer. The Jacobian of both residuals in (u, g) is
assembled in blocks and solved by sparse LU; a backtracking line search on the scaled residual
keeps g ≥ 0. As in the local solver the density is lagged by one step.

A layer "at rest" carries a small fluidity (``initial_fluidity``, default a fraction
``SEED_FRACTION`` of the local branch): g = 0 is an exact, unstable equilibrium above the
stopping height, and whether a perturbation grows or decays is what decides between flow and
arrest (``rheology.fluidity``, F5).
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
import scipy.sparse as sparse
from skfem import asm, condense, solve
from tqdm.auto import tqdm

from . import forms
from .density import PARTICLE_DENSITY
from .discretisation import ChuteDiscretisation
from .fluidity import FluidityDiscretisation, _density_inertial_number, nonlocal_profile
from .problem import ChuteProblem
from .profile import FlowProfile

__all__ = ["solve_transient_nonlocal", "SEED_FRACTION"]

#: Default fluidity of a layer started at rest, as a fraction of g_loc(tan θ, p).
SEED_FRACTION = 1e-3
#: Newton tolerance on each block's residual, relative to its scale.
TOLERANCE = 1e-9
MAX_ITERATIONS = 60


def _initial_state(discretisation: ChuteDiscretisation, model, initial, initial_fluidity, sigma_dofs, theta):
    from .transient import _initial_velocity

    z = discretisation.basis.doflocs[0]
    u = _initial_velocity(discretisation, initial)
    if initial_fluidity is None and isinstance(initial, FlowProfile) and initial.fluidity is not None:
        initial_fluidity = lambda zz: np.interp(zz, initial.z, initial.fluidity)  # noqa: E731
    if initial_fluidity is None:
        mu = math.tan(theta)
        p = np.asarray(model.pressure(np.maximum(sigma_dofs, sigma_dofs.max() * 1e-12)), dtype=float)
        g = SEED_FRACTION * (model.homogeneous_fluidity(mu, p) if mu > model.friction_bounds[0]
                             else np.zeros_like(p))
    elif callable(initial_fluidity):
        g = np.asarray(initial_fluidity(z), dtype=float)
    else:
        g = np.asarray(initial_fluidity, dtype=float)
    if g.shape != z.shape or not np.all(np.isfinite(g)) or np.any(g < 0.0):
        raise ValueError("solve_transient: the initial fluidity must be finite and >= 0 on the mesh "
                         f"(shape {z.shape})")
    g = np.array(g, dtype=float)
    if model.coefficients.base_fluidity_length == 0.0:
        g[discretisation.base_dof] = 0.0
    return u, g


class _CoupledStep:
    """Residual and Jacobian of one backward-Euler step in (u, g)."""

    def __init__(self, discretisation: ChuteDiscretisation, fluidity: FluidityDiscretisation):
        self.d = discretisation
        self.f = fluidity
        self.model = fluidity.model
        self.epsilon = discretisation.epsilon
        self.time_scale = self.model.coefficients.fluidity_time
        basis = discretisation.basis
        n = discretisation.n_dofs
        self.n = n
        dirichlet = []
        if discretisation.dirichlet:
            dirichlet.append(discretisation.base_dof)
        if fluidity.dirichlet:
            dirichlet.append(n + discretisation.base_dof)
        self.dirichlet = np.array(dirichlet, dtype=int)
        self.slip = discretisation._slip_matrix
        self.mass = fluidity.mass
        self.basis = basis

    def set_level(self, sigma_q, load, density_q, dt, u_old, g_old):
        # the friction is μ = −σ_xz/σ_zz (the local models' and the steady solver's), so the
        # shear stress is μ σ_zz; p = pressure(σ_zz) enters the inertial number and F1 only
        self.normal_stress = np.asarray(sigma_q, dtype=float)
        self.pressure = np.asarray(self.model.pressure(sigma_q), dtype=float)
        self.load = load
        self.inertia = self.d.inertia_matrix(density_q, dt)
        self.fluidity_inertia = (self.time_scale / dt) * self.mass
        self.u_old, self.g_old = u_old, g_old

    def _fields(self, u, g):
        iq = self.basis.interpolate
        gamma = iq(u).grad[0]
        gq = np.maximum(np.asarray(iq(g)), 0.0)
        denominator = gq + self.epsilon
        mu = gamma / denominator
        return gamma, gq, denominator, mu

    def residual(self, u, g):
        gamma, gq, denominator, mu = self._fields(u, g)
        p = self.pressure
        tau = self.normal_stress * mu
        r_u = (self.inertia @ (u - self.u_old) + asm(forms.internal_force, self.basis, shear_stress=tau)
               - self.load)
        if self.slip is not None:
            r_u = r_u + self.slip @ u
        reaction, _, _ = self.model.fluidity_source(np.abs(mu), gq, p, mu_derivative=False)
        r_g = (self.fluidity_inertia @ (g - self.g_old) + self.f.stiffness @ g
               - asm(forms.source, self.basis, source=reaction))
        return r_u, r_g

    def jacobian(self, u, g):
        gamma, gq, denominator, mu = self._fields(u, g)
        p = self.pressure
        _, dr_dg, dr_dmu = self.model.fluidity_source(np.abs(mu), gq, p)
        dr_dmu = dr_dmu * np.sign(mu)  # d reaction / d μ (signed μ)
        basis = self.basis
        sigma = self.normal_stress
        uu = self.inertia + asm(forms.weighted_laplace, basis, weight=sigma / denominator)
        if self.slip is not None:
            uu = uu + self.slip
        ug = asm(forms.value_gradient, basis, weight=-sigma * gamma / denominator ** 2)
        gu = asm(forms.gradient_value, basis, weight=-dr_dmu / denominator)
        gg = (self.fluidity_inertia + self.f.stiffness
              - asm(forms.weighted_mass, basis, weight=dr_dg - dr_dmu * mu / denominator))
        return sparse.bmat([[uu, ug], [gu, gg]], format="csr")

    def solve(self, u0, g0, scale_u, scale_g):
        """Damped Newton from (u0, g0); returns (u, g, iterations, basal shear stress)."""
        n = self.n
        x = np.concatenate([u0, g0])
        problem = self.d.problem
        if self.d.dirichlet:
            x[self.d.base_dof] = problem.slip_velocity
        if self.f.dirichlet:
            x[n + self.d.base_dof] = 0.0
        free = np.setdiff1d(np.arange(2 * n), self.dirichlet)

        def merit(state):
            r_u, r_g = self.residual(state[:n], state[n:])
            r = np.concatenate([r_u / scale_u, r_g / scale_g])
            r[self.dirichlet] = 0.0
            return r, r_u

        r, r_u = merit(x)
        norm = float(np.linalg.norm(r))
        for iteration in range(MAX_ITERATIONS + 1):
            if norm <= TOLERANCE:
                return x[:n], x[n:], iteration, self._basal(x[:n], r_u)
            if iteration == MAX_ITERATIONS:
                break
            J = self.jacobian(x[:n], x[n:])
            rhs = -np.concatenate(self.residual(x[:n], x[n:]))
            step = solve(*condense(J, rhs, D=self.dirichlet, x=np.zeros(2 * n)))
            # stay on g >= 0
            g_step = step[n:]
            negative = g_step < 0.0
            alpha = 1.0
            if negative.any():
                room = x[n:][negative] / -g_step[negative]
                alpha = min(1.0, float(np.min(room))) if room.size else 1.0
                alpha = max(alpha, 1e-3)
            while True:
                trial = x + alpha * step
                trial[n:] = np.maximum(trial[n:], 0.0)
                r_trial, r_u_trial = merit(trial)
                trial_norm = float(np.linalg.norm(r_trial))
                if trial_norm < norm or alpha < 1e-6:
                    break
                alpha *= 0.5
            converged_step = np.max(np.abs(alpha * step[free])) <= 1e-13 * max(np.max(np.abs(x[free])), 1e-300)
            x, r, r_u, norm = trial, r_trial, r_u_trial, trial_norm
            if converged_step:
                return x[:n], x[n:], iteration + 1, self._basal(x[:n], r_u)
        raise RuntimeError(f"non-local Newton did not converge in {MAX_ITERATIONS} iterations "
                           f"(scaled residual {norm:.3e}); try a smaller time step")

    def _basal(self, u, r_u) -> float:
        base_row = float(r_u[self.d.base_dof])
        if self.slip is not None:
            base_row -= float((self.slip @ u)[self.d.base_dof])
        return -base_row


def solve_transient_nonlocal(problem: ChuteProblem, t_end: float, dt: float, initial=None,
                             theta_schedule: Callable[[float], float] | None = None, *,
                             initial_fluidity=None, stop_when_steady: bool = False,
                             steady_tolerance: float = 1e-6, snapshot_every: int = 0,
                             progress: bool = False):
    """:func:`solver.solve_transient` for a :class:`rheology.NonlocalRheology` (arguments
    validated there); see the module docstring. ``initial_fluidity`` is None (a nonlocal
    ``initial`` profile's g, else ``SEED_FRACTION`` × g_loc), an array on the DOFs or g(z)."""
    from .transient import _History, _theta_at

    model = problem.rheology
    discretisation = ChuteDiscretisation(problem)
    fluidity = FluidityDiscretisation(discretisation)
    step_equations = _CoupledStep(discretisation, fluidity)
    closure = problem.density
    shape = discretisation.z_quadrature.shape
    theta_deg = _theta_at(theta_schedule, problem.theta_deg, 0.0)
    density = PARTICLE_DENSITY * closure(np.zeros(shape))
    sigma_q, sigma_dofs, _ = discretisation.lithostatic(density, math.radians(theta_deg))
    u, g = _initial_state(discretisation, model, initial, initial_fluidity, sigma_dofs, math.radians(theta_deg))

    def density_from(u_now, g_now, sigma_now):
        if not closure.depends_on_inertial_number:
            return density
        basis = discretisation.basis
        gamma = np.abs(basis.interpolate(u_now).grad[0])
        p = np.asarray(model.pressure(sigma_now), dtype=float)
        I = gamma * np.sqrt(PARTICLE_DENSITY / p)
        return PARTICLE_DENSITY * closure(_density_inertial_number(model, I))

    if closure.depends_on_inertial_number:
        density = density_from(u, g, sigma_q)
        sigma_q, sigma_dofs, _ = discretisation.lithostatic(density, math.radians(theta_deg))

    def friction_dofs(u_now, g_now):
        gamma = discretisation.shear_rate_dofs(u_now)
        return gamma / (np.maximum(g_now, 0.0) + discretisation.epsilon)

    history = _History(discretisation, u, theta_deg)
    n_steps = int(math.ceil(t_end / dt - 1e-12))
    t, steady, loaded_theta = 0.0, False, None
    bar = tqdm(total=n_steps, disable=not progress, desc="solve_transient (non-local)", unit="step")
    try:
        for step in range(1, n_steps + 1):
            step_dt = min(dt, t_end - t)
            t_new = t + step_dt
            theta_deg = _theta_at(theta_schedule, problem.theta_deg, t_new)
            theta = math.radians(theta_deg)
            if closure.depends_on_inertial_number:
                density = density_from(u, g, sigma_q)
            if closure.depends_on_inertial_number or theta_deg != loaded_theta:
                sigma_q, sigma_dofs, _ = discretisation.lithostatic(density, theta)
                load = discretisation.gravity_load(density, theta)
                loaded_theta = theta_deg
            step_equations.set_level(sigma_q, load, density, step_dt, u, g)
            scale_u = max(float(np.linalg.norm(load)), 1e-300)
            g_reference = model.homogeneous_fluidity(
                math.tan(theta), np.asarray(model.pressure(np.maximum(sigma_q, 1e-300)), dtype=float))
            scale_g = max(float(np.linalg.norm(asm(forms.source, discretisation.basis,
                                                    source=(math.tan(theta) + 1.0) * (g_reference + discretisation.epsilon)))),
                          1e-300)
            u, g, n_iter, tau_base = step_equations.solve(u, g, scale_u, scale_g)
            t = t_new
            history.record(t, u, tau_base, theta_deg, n_iter)
            bar.update()
            if snapshot_every and step % snapshot_every == 0:
                history.snapshots.append(nonlocal_profile(discretisation, u, g, sigma_dofs, theta_deg, time=t,
                                                  friction_dofs=friction_dofs(u, g),
                                                  shear_rate_dofs=discretisation.shear_rate_dofs(u)))
            steady = history.is_steady(step_dt, steady_tolerance)
            if steady and stop_when_steady:
                break
    finally:
        bar.close()
    status = history.status(u, steady)
    final = nonlocal_profile(discretisation, u, g, sigma_dofs, history.thetas[-1], time=t,
                             status="arrested" if status == "arrested" else "flowing",
                             basal_shear_stress=history.basal[-1], friction_dofs=friction_dofs(u, g),
                             shear_rate_dofs=discretisation.shear_rate_dofs(u))
    return history.result(final, status)
