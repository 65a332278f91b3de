"""Mesh, finite-element bases and the discrete operators shared by the steady and transient
solvers: residual and Newton Jacobian of the momentum balance, the lithostatic normal stress
σ_zz(z) = g cos θ ∫_z^h ρ dz' (Eq 36) for any density field, and sampling of the solution at
the degrees of freedom for output."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq
from skfem import Basis, ElementLineP1, ElementLineP2, FacetBasis, MeshLine, asm, condense, solve

from . import forms
from .constitutive import regularised_shear_stress
from .density import PARTICLE_DENSITY
from .problem import DEFAULT_REGULARISATION, ChuteProblem

__all__ = ["ChuteDiscretisation", "NewtonResult", "mesh_nodes", "sampled_inertial_number",
           "normal_stress_fields", "sampled_profile"]

GRAVITY = 1.0  # g = 1 (units d = m = g = 1)
#: Newton also stops when its correction is below this fraction of max |u| (round-off level).
STEP_TOLERANCE = 1e-13
#: The line search runs only if a full Newton step increases ‖R‖ by more than this factor.
LINE_SEARCH_FACTOR = 1.0


def mesh_nodes(height: float, n_elements: int, grading: float = 1.0) -> np.ndarray:
    """Node coordinates z_i = h [1 − (1 − i/N)^q], i = 0..N, shape (N + 1,).

    q = 1 is uniform; q > 1 clusters nodes at the free surface z = h, where the Bagnold
    velocity (h − z)^{3/2} has an unbounded second derivative.
    """
    s = np.linspace(0.0, 1.0, n_elements + 1)
    z = height * (1.0 - (1.0 - s) ** grading)
    z[0], z[-1] = 0.0, height
    return z


def sampled_inertial_number(rheology, sigma_zz, shear_rate):
    """(loaded, p, I) at sample points: the free surface (σ_zz = 0) carries no stress, so p = 0
    there and the rheology is asked about the loaded points only; I = 0/0 at p = 0 takes the
    value of the point below."""
    loaded = sigma_zz > 0.0
    pressure = np.zeros_like(sigma_zz)
    pressure[loaded] = rheology.pressure(sigma_zz[loaded])
    I = np.zeros_like(sigma_zz)
    I[loaded] = np.abs(shear_rate[loaded]) * np.sqrt(PARTICLE_DENSITY / pressure[loaded])
    for index in np.flatnonzero(~loaded)[::-1]:
        I[index] = I[index - 1] if index > 0 else 0.0
    return loaded, pressure, I


def normal_stress_fields(rheology, I) -> dict:
    """The optional FlowProfile fields a rheology provides at inertial numbers ``I``: K, K_y,
    N1, N2 and, for the anisotropic model, lag_angle, eigenvalue_ratio, deviatoric_ratio."""
    fields = {}
    for name, method in (("K", "stress_ratio_xx"), ("K_y", "stress_ratio_yy"),
                         ("lag_angle", "lag_angle"), ("eigenvalue_ratio", "eigenvalue_ratio"),
                         ("deviatoric_ratio", "deviatoric_ratio")):
        if hasattr(rheology, method):
            fields[name] = getattr(rheology, method)(I)
    if hasattr(rheology, "normal_stress_differences"):
        fields["N1"], fields["N2"] = rheology.normal_stress_differences(I)
    return fields


def sampled_profile(problem, rheology, z, velocity, shear_rate, inertial_number, volume_fraction,
                    sigma_zz, pressure, shear_stress, *, theta_deg: float, status: str,
                    basal_shear_stress: float, time, regularisation: float, **fields):
    """A :class:`FlowProfile` from fields sampled at the DOFs (increasing z, shape (n,)).

    The stress tensor is the rheology's at min(I, I_max) over the loaded points (σ_zz > 0)
    with the solution's shear stress in its xz entries; ``fields`` are further FlowProfile
    fields (e.g. ``fluidity``).
    """
    from .profile import FlowProfile

    loaded = sigma_zz > 0.0
    model_I = np.minimum(inertial_number, _max_inertial_number(rheology))
    stress = np.zeros((z.size, 3, 3))
    stress[loaded] = rheology.stress(model_I[loaded], sigma_zz[loaded])
    stress[:, 0, 2] = stress[:, 2, 0] = -shear_stress
    return FlowProfile(
        z=z, u=velocity, shear_rate=shear_rate, inertial_number=inertial_number,
        volume_fraction=volume_fraction, density=PARTICLE_DENSITY * volume_fraction,
        pressure=pressure, sigma_zz=sigma_zz, sigma_xz=-shear_stress,
        theta_deg=float(theta_deg), height=problem.height, rheology=rheology,
        status=status, basal_shear_stress=basal_shear_stress,
        element_order=problem.element_order, time=time, regularisation=regularisation,
        stress=stress, sigma_xx=stress[:, 0, 0], sigma_yy=stress[:, 1, 1],
        **normal_stress_fields(rheology, model_I), **fields,
    )


@dataclass(frozen=True)
class NewtonResult:
    """Outcome of a damped Newton solve."""

    u: np.ndarray
    iterations: int
    residual_norm: float
    basal_shear_stress: float
    dual: np.ndarray | None = None


def _max_inertial_number(rheology) -> float:
    """End of the model's flowing branch, ``rheology.max_inertial_number`` (where μ(I) stops
    increasing); ∞ for a model without that attribute."""
    cap = getattr(rheology, "max_inertial_number", None)
    if cap is None:
        return math.inf
    return float(cap() if callable(cap) else cap)


class ChuteDiscretisation:
    """Finite-element discretisation of a :class:`~solver.problem.ChuteProblem`.

    Parameters
    ----------
    problem : ChuteProblem
        Geometry, rheology, closure and numerical parameters. Only ``height``,
        ``n_elements``, ``element_order``, ``mesh_grading`` and the boundary condition fix the
        discretisation; θ is passed to the methods so that a θ(t) schedule can reuse it.
    regularisation : float, optional
        ε of the regularisation (attribute ``epsilon``); default ``problem.regularisation``,
        or ``DEFAULT_REGULARISATION`` if that is None.
    """

    def __init__(self, problem: ChuteProblem, regularisation: float | None = None):
        self.problem = problem
        self.rheology = problem.rheology
        if regularisation is None:
            regularisation = problem.regularisation
        self.epsilon = float(DEFAULT_REGULARISATION if regularisation is None else regularisation)
        self.max_inertial_number = _max_inertial_number(problem.rheology)
        self.mesh = MeshLine(mesh_nodes(problem.height, problem.n_elements, problem.mesh_grading))
        self.element = ElementLineP1() if problem.element_order == 1 else ElementLineP2()
        self.basis = Basis(self.mesh, self.element)
        self.n_dofs = self.basis.N
        z_dofs = self.basis.doflocs[0]
        self.base_dof = int(np.argmin(z_dofs))
        self.top_dof = int(np.argmax(z_dofs))
        self.dirichlet = problem.slip_coefficient is None
        all_dofs = np.arange(self.n_dofs)
        self.free_dofs = all_dofs[all_dofs != self.base_dof] if self.dirichlet else all_dofs
        # z at the quadrature points, shape (n_elements, n_quadrature_points)
        self.z_quadrature = np.asarray(self.basis.global_coordinates()[0])
        self._init_mass_integration()
        self._slip_matrix = None
        if not self.dirichlet:
            facet_basis = FacetBasis(
                self.mesh, self.element, facets=self.mesh.facets_satisfying(lambda x: x[0] <= 0.0)
            )
            self._slip_matrix = asm(
                forms.basal_friction, facet_basis, slip_coefficient=problem.slip_coefficient
            )
        # Sampling at the degrees of freedom: a basis whose "quadrature points" are the
        # reference DOF locations of each element, for shear rates averaged over the two
        # elements sharing a node.
        reference_points = self.element.doflocs.T
        self._sample_basis = Basis(
            self.mesh, self.element,
            quadrature=(reference_points, np.ones(reference_points.shape[1])),  # weights unused
        )
        self._sample_dofs = self._sample_basis.element_dofs.T.ravel()
        self._sample_count = np.bincount(self._sample_dofs, minlength=self.n_dofs)
        self.output_order = np.argsort(z_dofs, kind="stable")
        self.z_output = z_dofs[self.output_order]

    # -- density and lithostatic stress --------------------------------------------------

    def _init_mass_integration(self) -> None:
        """Element-local pieces of σ_zz = g cos θ ∫_z^h ρ dz' (see :meth:`lithostatic`)."""
        nodes = self.mesh.p[0]
        left, right = self.mesh.t
        # Differences of neighbouring nodes are exact in floating point (Sterbenz), so these
        # are the sizes of the elements that scikit-fem integrates over.
        self._element_size = nodes[right] - nodes[left]
        self._elements_upward = np.argsort(nodes[left], kind="stable")
        # ρ at the quadrature points -> its L2 projection onto P_{k-1} on each element
        # (monomials ξ^j of the reference coordinate, Gram matrix of the quadrature rule)
        powers = np.arange(self.problem.element_order)
        monomials = self.basis.X[0][:, None] ** powers  # (n_quadrature, k)
        weighted = self.basis.W[:, None] * monomials
        self._projection = np.linalg.solve(monomials.T @ weighted, weighted.T)  # (k, n_quadrature)
        self._monomial_mass = 1.0 / (powers + 1.0)  # ∫_0^1 ξ^j dξ
        interior = self.element.doflocs[2:, 0]  # element-interior DOFs (P2: the midpoint)
        self._interior_mass = (1.0 - interior[:, None] ** (powers + 1)) / (powers + 1)  # ∫_ξ^1

    def lithostatic(self, density_quadrature: np.ndarray, theta: float):
        """σ_zz = g cos θ ∫_z^h ρ dz' (Eq 36) at quadrature points and at the DOFs.

        ρ given at the quadrature points is projected (L2, per element) onto polynomials of
        degree k − 1, whose integral lies in the velocity space; the mass above each DOF is
        summed element by element from the free surface down. This equals the Galerkin
        solution of F' = ρ (nodally exact in 1D) without its global solve, whose matrix is
        ill-conditioned on a graded mesh (condition ∝ h/min element size); summing from the
        top keeps σ_zz relatively accurate even in the thinnest surface elements.

        Returns
        -------
        sigma_quadrature : ndarray, shape (n_elements, n_quadrature_points)
        sigma_dofs : ndarray, shape (n_dofs,)
        total_mass : float
            ∫_0^h ρ dz (mass per unit base area).
        """
        coefficients = self._projection @ np.asarray(density_quadrature, dtype=float).T
        size = self._element_size
        element_mass = size * (self._monomial_mass @ coefficients)
        upward = self._elements_upward
        from_top = np.cumsum(element_mass[upward][::-1])[::-1]  # mass above each left node
        above_right = np.empty_like(element_mass)
        above_right[upward] = np.append(from_top[1:], 0.0)
        element_dofs = self.basis.element_dofs
        above = np.empty(self.n_dofs)
        above[element_dofs[1]] = above_right
        above[self.base_dof] = from_top[0]
        above[element_dofs[2:]] = above_right + size * (self._interior_mass @ coefficients)
        sigma_dofs = GRAVITY * math.cos(theta) * above
        sigma_quadrature = np.asarray(self.basis.interpolate(sigma_dofs))
        return sigma_quadrature, sigma_dofs, float(from_top[0])

    # -- momentum balance ----------------------------------------------------------------

    def shear_rate_quadrature(self, u: np.ndarray) -> np.ndarray:
        """γ̇ = ∂u/∂z at the quadrature points, shape (n_elements, n_quadrature_points)."""
        return self.basis.interpolate(u).grad[0]

    def constitutive(self, u: np.ndarray, sigma_quadrature: np.ndarray):
        """τ, ∂τ/∂γ̇ and I at the quadrature points for the velocity DOFs ``u``."""
        return regularised_shear_stress(
            self.rheology, self.shear_rate_quadrature(u), sigma_quadrature, self.epsilon,
            self.max_inertial_number,
        )

    def residual(self, u, sigma_quadrature, load, inertia=None, u_old=None):
        """Residual R(u) of the (steady or backward-Euler) balance and the tangent ∂τ/∂γ̇ at
        the quadrature points (for :meth:`jacobian`).

        ``inertia`` is the matrix M/Δt (ρ-weighted mass over the time step), ``u_old`` the
        previous time level; both None for the steady problem.
        """
        tau, tangent, _ = self.constitutive(u, sigma_quadrature)
        residual = asm(forms.internal_force, self.basis, shear_stress=tau) - load
        if inertia is not None:
            residual += inertia @ (u - u_old)
        if self._slip_matrix is not None:
            residual += self._slip_matrix @ u
        return residual, tangent

    def jacobian(self, tangent, inertia=None):
        """∂R/∂u from the tangent ∂τ/∂γ̇ at the quadrature points (sparse, SPD)."""
        matrix = asm(forms.tangent_stiffness, self.basis, tangent_viscosity=tangent)
        if inertia is not None:
            matrix = matrix + inertia
        if self._slip_matrix is not None:
            matrix = matrix + self._slip_matrix
        return matrix

    def dual_tangent(self, u, sigma_quadrature, dual):
        """Primal–dual Newton tangent and the shear-rate pieces it was built from.

        With the dual variable q ≈ γ̇/√(γ̇² + ε²) kept as an independent unknown at the
        quadrature points (Chan, Golub & Mulet 1999, for total variation), linearising
        τ = μ(I) σ_zz q together with √(γ̇² + ε²) q = γ̇ and eliminating δq gives the tangent
        σ_zz [μ' c max(q sgn γ̇, 0) + μ (1 − q γ̇/r)/r], r = √(γ̇² + ε²). It equals the primal
        tangent when q = γ̇/r, but in a plug where q lags behind it is far less stiff than
        μ σ_zz ε²/r³, which lets Newton move a yield front by many elements per iteration.
        """
        gamma = self.shear_rate_quadrature(u)
        sigma = sigma_quadrature
        scale = np.sqrt(PARTICLE_DENSITY / np.asarray(self.rheology.pressure(sigma), dtype=float))
        I = scale * np.abs(gamma)
        capped = I > self.max_inertial_number
        I = np.where(capped, self.max_inertial_number, I)
        mu = np.asarray(self.rheology.friction(I), dtype=float)
        dmu = np.where(capped, 0.0, np.asarray(self.rheology.friction_derivative(I), dtype=float))
        root = np.sqrt(gamma * gamma + self.epsilon * self.epsilon)
        tangent = sigma * (dmu * scale * np.maximum(dual * np.sign(gamma), 0.0)
                           + mu * (1.0 - dual * gamma / root) / root)
        return tangent, gamma, root

    def gravity_load(self, density_quadrature, theta: float) -> np.ndarray:
        """∫ ρ g sin θ v dz, shape (n_dofs,)."""
        return asm(
            forms.gravity_load, self.basis,
            body_force=density_quadrature * GRAVITY * math.sin(theta),
        )

    def inertia_matrix(self, density_quadrature, dt: float):
        """M/Δt with M = ∫ ρ u v dz."""
        return asm(forms.density_mass, self.basis, density=density_quadrature) / dt

    def newton(self, u0, sigma_quadrature, load, inertia=None, u_old=None, dual=None
               ) -> NewtonResult:
        """Primal–dual Newton with a safeguarding line search.

        Solves J δ = −R(u) on the free DOFs, where R is the (primal) residual and J is built
        from the primal–dual tangent (:meth:`dual_tangent`, with the dual variable q ≈ γ̇/r
        carried between iterations and, by the transient solver, between time steps) or,
        with ``problem.newton_method == "primal"``, from the exact tangent ∂τ/∂γ̇. J is SPD either way, and
        R is the gradient of a convex functional Π(u) (τ increases with γ̇; inertia and slip
        are positive), so δ is a descent direction and g(α) = R(u + αδ)·δ increases from
        g(0) < 0. The full step is taken unless it increases ‖R‖; then the exact line
        search g(α) = 0 on (0, 1] (``scipy.optimize.brentq``, relative tolerance on α)
        decreases Π. After the step, q is updated from the linearised √(γ̇² + ε²) q = γ̇
        and clipped to [−1, 1].

        Converged when ‖R_free‖ ≤ tol ‖load_free‖ (tol = ``problem.newton_tolerance``), or
        when the correction is at round-off level, max |δ| ≤ 1e-13 max(max |u|, ε h): with a
        stiff plug the residual has a round-off floor ~ eps ‖J‖ ‖u‖ above tol.

        Raises
        ------
        RuntimeError
            If the iteration limit is reached.
        """
        problem = self.problem
        free = self.free_dofs
        u = np.array(u0, dtype=float)
        if self.dirichlet:
            u[self.base_dof] = problem.slip_velocity
        reference = max(float(np.linalg.norm(load[free])), 1e-300)
        tolerance = problem.newton_tolerance * reference
        velocity_scale = self.epsilon * problem.height  # creep velocity of the regularisation
        residual, tangent = self.residual(u, sigma_quadrature, load, inertia, u_old)
        norm = float(np.linalg.norm(residual[free]))
        base = np.array([self.base_dof])
        primal_dual = problem.newton_method == "primal-dual"
        if primal_dual and dual is None:
            gamma = self.shear_rate_quadrature(u)
            dual = gamma / np.sqrt(gamma * gamma + self.epsilon * self.epsilon)
        for iteration in range(problem.max_newton_iterations + 1):
            if norm <= tolerance:
                return NewtonResult(u, iteration, norm, self._basal_stress(u, residual), dual)
            if iteration == problem.max_newton_iterations:
                break
            if primal_dual:
                tangent, gamma, root = self.dual_tangent(u, sigma_quadrature, dual)
            jacobian = self.jacobian(tangent, inertia)
            if self.dirichlet:
                step = solve(*condense(jacobian, -residual, D=base, x=np.zeros_like(u)))
            else:
                step = solve(jacobian, -residual)
            if not np.all(np.isfinite(step)):
                raise RuntimeError(
                    f"Newton failed in iteration {iteration + 1}: the Jacobian is singular to "
                    "working precision; try a larger regularisation, a coarser mesh at the "
                    "free surface (smaller mesh_grading) or a smaller time step"
                )
            trial = u + step
            trial_residual, trial_tangent = self.residual(trial, sigma_quadrature, load,
                                                          inertia, u_old)
            trial_norm = float(np.linalg.norm(trial_residual[free]))
            # Round-off floor: with a stiff plug (tangent ~ σ μ/ε) the residual cannot drop
            # below ~ eps ‖J‖ ‖u‖, nor on a fine mesh below the rounding of γ̇ = Δu/h_e
            # (~ eps |u|/h_e); a Newton correction at round-off level then means converged.
            if np.max(np.abs(step)) <= STEP_TOLERANCE * max(np.max(np.abs(u)), velocity_scale):
                return NewtonResult(trial, iteration + 1, trial_norm,
                                    self._basal_stress(trial, trial_residual), dual)
            alpha = 1.0
            if trial_norm > LINE_SEARCH_FACTOR * norm and float(trial_residual[free] @ step[free]) > 0.0:
                def slope(alpha):
                    r, _ = self.residual(u + alpha * step, sigma_quadrature, load, inertia, u_old)
                    return float(r[free] @ step[free])

                if not float(residual[free] @ step[free]) < 0.0:
                    raise RuntimeError(
                        f"Newton failed in iteration {iteration + 1}: the step is no descent "
                        f"direction at residual {norm:.3e} (round-off of an ill-conditioned "
                        "Jacobian); try a larger regularisation or a smaller mesh_grading"
                    )
                alpha = brentq(slope, 0.0, 1.0, xtol=1e-14, rtol=1e-2, maxiter=100)
                trial = u + alpha * step
                trial_residual, trial_tangent = self.residual(trial, sigma_quadrature, load,
                                                              inertia, u_old)
                trial_norm = float(np.linalg.norm(trial_residual[free]))
            if primal_dual:
                # δq from the linearised √(γ̇² + ε²) q = γ̇, kept in [−1, 1]
                delta_gamma = alpha * self.shear_rate_quadrature(step)
                delta_dual = ((1.0 - dual * gamma / root) * delta_gamma
                              - (root * dual - gamma)) / root
                dual = np.clip(dual + delta_dual, -1.0, 1.0)
            u, residual, tangent, norm = trial, trial_residual, trial_tangent, trial_norm
        raise RuntimeError(
            f"Newton did not converge in {problem.max_newton_iterations} iterations "
            f"(residual {norm:.3e}, tolerance {tolerance:.3e}); try more elements, a larger "
            "regularisation or a smaller time step"
        )

    def _basal_stress(self, u, residual) -> float:
        # Summing all rows of R (Σ φ_i = 1): R_base = ∫ρ ∂u/∂t − ∫ρ g sin θ + (slip) at a
        # converged state, so τ(0) = −(R − slip term)_base (the reaction).
        base_row = float(residual[self.base_dof])
        if self._slip_matrix is not None:
            base_row -= float((self._slip_matrix @ u)[self.base_dof])
        return -base_row

    def reaction(self, u, sigma_quadrature, load, inertia=None, u_old=None) -> float:
        """Basal shear stress τ(0) as the variationally consistent reaction: the residual of
        the momentum balance at the base DOF with the Dirichlet condition released."""
        tau, _, _ = self.constitutive(u, sigma_quadrature)
        residual = asm(forms.internal_force, self.basis, shear_stress=tau) - load
        if inertia is not None:
            residual += inertia @ (u - u_old)
        # R_0 = ∫ τ φ_0' + ... = −τ(0) (φ_0' < 0 at the base), so τ(0) = −R_0.
        return float(-residual[self.base_dof])

    # -- output sampling -----------------------------------------------------------------

    def at_dofs(self, values_per_element: np.ndarray) -> np.ndarray:
        """Average element-local values at the reference DOF points onto the global DOFs."""
        sums = np.bincount(self._sample_dofs, weights=values_per_element.ravel(),
                           minlength=self.n_dofs)
        return sums / self._sample_count

    def shear_rate_dofs(self, u: np.ndarray) -> np.ndarray:
        """∂u/∂z at the DOFs, averaged over the elements that share a node, shape (n_dofs,)."""
        return self.at_dofs(self._sample_basis.interpolate(u).grad[0])

    def sorted(self, values: np.ndarray) -> np.ndarray:
        """DOF vector in increasing z (the order of ``z_output``)."""
        return np.asarray(values)[self.output_order]

    # -- FlowProfile ---------------------------------------------------------------------

    def profile(self, u, sigma_dofs, theta_deg: float, *, status: str = "flowing",
                basal_shear_stress: float = math.nan, time: float | None = None,
                volume_fraction_dofs=None):
        """Sample the solution at the DOFs (increasing z) into a :class:`FlowProfile`.

        Parameters
        ----------
        u, sigma_dofs : ndarray, shape (n_dofs,)
            Velocity DOFs and σ_zz at the DOFs.
        theta_deg : float
            Inclination in degrees.
        status : str
            ``"flowing"``, ``"creeping"`` or ``"arrested"``; an arrested profile carries the
            static shear stress tan θ σ_zz (the balance, Eq 36) instead of the constitutive one.
        volume_fraction_dofs : ndarray, optional
            ν at the DOFs; default the closure at the sampled I.
        """
        rheology = self.rheology
        theta = math.radians(theta_deg)
        z = self.z_output
        velocity = self.sorted(u)
        sigma = self.sorted(sigma_dofs)
        shear_rate = self.sorted(self.shear_rate_dofs(u))
        _, pressure, I = sampled_inertial_number(rheology, sigma, shear_rate)
        # the shear stress of the solution (regularised; static when arrested, not μ(0))
        if status == "arrested":
            I[:] = 0.0
            shear_stress = math.tan(theta) * sigma
        else:
            mu = rheology.friction(np.minimum(I, self.max_inertial_number))
            shear_stress = mu * sigma * shear_rate / np.sqrt(shear_rate**2 + self.epsilon**2)
        if volume_fraction_dofs is None:
            volume_fraction = self.problem.density(I)
        else:
            volume_fraction = self.sorted(volume_fraction_dofs)
        return sampled_profile(self.problem, rheology, z, velocity, shear_rate, I, volume_fraction,
                               sigma, pressure, shear_stress, theta_deg=theta_deg, status=status,
                               basal_shear_stress=basal_shear_stress, time=time,
                               regularisation=self.epsilon)
