"""Non-local granular fluidity around a local rheology (Kamrin & Koval 2012; Henann & Kamrin 2013).

The fluidity g = γ̇/μ (units 1/time) obeys the dynamic non-local equation of Henann & Kamrin
(PRL 113, 178001, 2014), applied to inclines by Kamrin & Henann (Soft Matter 11, 179, 2015):

    t₀ ∂g/∂t = A² d² ∇²g − (μ_s − μ) g − c(μ, p) g²,                        (F1)

with μ = τ/p the friction, μ_s the yield (arrest) friction of the local model, A the non-local
amplitude and t₀ a time scale. Its steady homogeneous solutions are g = 0 and the local branch
g = g_loc(μ, p) = (μ − μ_s)/c(μ, p). Near g_loc (F1) is the steady relation of Kamrin & Koval,

    g = g_loc(μ, p) + ξ(μ)² ∇²g,   ξ(μ) = A d /√|μ − μ_s|,                  (F2)

and far below it (g → 0) it keeps the trivial branch, whose loss of stability gives the
thickness-dependent stopping height of a layer.

**Local branch from any local rheology.** For a local model with friction μ_loc(I) (Eq 41, or
Eq 42b with p = σ_zz/β_p, Eq 40a) and inverse I_loc(μ), the homogeneous flow is
γ̇ = I_loc(μ) √(p/ρ_p)/d (Eq 1), so

    g_loc(μ, p) = I_loc(μ) √(p/ρ_p) / (d μ),
    c(μ, p) = (μ − μ_s)/g_loc = μ S(μ) d √(ρ_p/p),   S(μ) = (μ − μ_s)/I_loc(μ),   (F3)

S the secant slope of the local friction law. For the linear law μ = μ_s + b I of Henann &
Kamrin, S = b and (F1) is their equation. S is extended by continuity below the yield
friction, S(μ ≤ μ_s) = μ_loc'(0); above the largest steady friction μ_max of the local model
S = 0 (no saturation: the homogeneous flow accelerates, as the local model's does). With
A → 0, (F1) relaxes to g = g_loc above μ_s and to g = 0 below it: the local model.

So ``NonlocalRheology(AnisotropicRheology())`` combines the non-collinear, anisotropic normal
stresses of Eqs 40–44 with a non-local shear rate: in a flow the shear stress is τ = μ σ_zz
(μ = −σ_xz/σ_zz, the local models' friction; p = ``pressure(σ_zz)`` enters I and c) with
μ from the momentum balance and γ̇ = μ g from (F1), and the normal-stress ratios (K, K_y, Δφ,
Λ12, s_D*) are those of the local model at the flow's actual inertial number. Without the
weakening below (F6), in homogeneous steady simple shear (no gradients) the model *is* its
local model; ``friction``, ``inertial_number``, ``pressure`` and ``stress`` are always the
local model's, the weakening's homogeneous flow is :meth:`NonlocalRheology.homogeneous_inertial_number`.

**Boundary conditions** (used by ``solver``; ``docs/theory.md`` discusses the choice):
zero flux ∂g/∂z = 0 at the free surface, and at the rough base the Robin condition

    g(0) = ℓ_b ∂g/∂z(0),                                                    (F4)

ℓ_b the base fluidity length (``base_fluidity_length``): ℓ_b = 0 is Kamrin & Henann's g = 0 at
the wall; ℓ_b > 0 lets the base carry some fluidity, as the slip and the finite shear rate of
DEM flows over a rough base show.

**Stopping height.** The trivial solution g = 0 of (F1) in a layer of uniform μ = tan θ is
linearly unstable when (μ − μ_s) exceeds A² d² k², k the smallest wavenumber of
−∂²/∂z² with (F4) at z = 0 and zero flux at z = h: k h = π/2 − arctan(ℓ_b k). Hence

    h_stop(θ) = [π/2 − arctan(ℓ_b k)] / k,   k = √(tan θ − μ_s) / (A d),      (F5)

which for ℓ_b = 0 is Kamrin & Henann's h_stop = π A d / (2 √(tan θ − μ_s)). Below h_stop the
only non-negative steady solution is g = 0 (the layer is arrested); above it a unique positive
one exists (F1 is of logistic type: concave reaction, c > 0).

**Friction weakening** (optional, ``weakening_friction`` Δμ > 0). Granular friction is
non-monotonic at small inertial numbers (DeGiuli & Wyart, PNAS 114, 9284, 2017; used for the
h_stop/h_start hysteresis of chute flows by Edwards, Russell, Johnson & Gray, JFM 875, 1058,
2019). Its fluidity form adds a term that lowers the friction of the flowing state by up to
Δμ near I = I_w (``weakening_inertial_number``):

    R(μ, g, p) = (μ − μ_s) g − c(μ, p) g² + Δμ w(I_g/I_w) g,   w(x) = x e^{1−x},   (F6)

with I_g = μ g d √(ρ_p/p) the inertial number of the fluidity, and R the reaction of (F1). The
homogeneous flowing state at friction μ is the largest root I*(μ) of
μ − μ_s − S(μ) I + Δμ w(I/I_w) = 0 (:meth:`NonlocalRheology.homogeneous_inertial_number`); it
exists down to the friction μ_min ≤ μ_s (``friction_bounds[0]``). The term is O(g²) at g = 0,
so the stability of rest, and with it (F5), is unchanged: (F5) becomes the height h_start
above which a layer at rest starts to flow (:meth:`NonlocalRheology.starting_height`), while
a flowing branch exists down to a smaller h_stop (a fold of the steady solutions; computed
by ``solver.stopping_height``). Between the two, flow and rest are both stable. Δμ = 0 is the
model above.

**Cooperativity decay** (optional, ``cooperativity_decay`` β_ξ > 0). In (F1) the cooperativity
length depends on the friction alone, so at one inclination a layer near arrest and a deep
flowing one share it. DEM measurements find the correlation length of the velocity
fluctuations falling with the inertial number (Staron, PRE 77, 051304, 2008) while depending
on the inclination and not on the thickness (Pouliquen, PRL 93, 248001, 2004). The decay
scales the reaction of (F1) by the flow's inertial number:

    t₀ ∂g/∂t = A² d² ∇²g + [1 + β_ξ Y(μ) I_g/(1 + I_g/I_ξ)] R(μ, g, p),
    Y(μ) = 1 + μ_ξ/|μ − μ_s|,                                                  (F7)

so that near g_loc (F2) holds with

    ξ(μ, I) = A d/√(|μ − μ_s| + β_ξ (|μ − μ_s| + μ_ξ) I/(1 + I/I_ξ))

(:meth:`NonlocalRheology.cooperativity_length`): long near rest, shorter in a flow, and not
below its value at I_g = ∞, reached at the free surface (p → 0). With the yield friction
scale μ_ξ > 0 (``cooperativity_yield_friction``) the flowing ξ stays finite at μ = μ_s,
A d/√(β_ξ μ_ξ I/(1 + I/I_ξ)), instead of diverging there as F2's does: flows at and below
the yield angle, which the weakening (F6) sustains, keep a base layer of a few diameters.
μ_ξ = 0 gives ξ = A d/√(|μ − μ_s| [1 + β_ξ I/(1 + I/I_ξ)]). The homogeneous states and the
stability of rest, hence (F5) as h_start, are unchanged; the g² term the factor adds can
make the bifurcation from rest subcritical, and h_stop is then a fold below h_start, as with
(F6). β_ξ = 0 is the model above.

**Conduction into over-fluidised zones** (optional, ``conduction_strength`` κ > 0). Near a
free surface p → 0 and g_loc ∝ √p with it, while DEM flows keep shearing there: the fluidity
below the surface is that of the flow beneath, carried up (Zhang & Kamrin, PRL 118, 058001,
2017, find g ∝ √T/d, T the granular temperature, which the surface layer keeps while its
pressure vanishes). In (F1) the reaction pulls g back to g_loc over ξ and leaves a surface
layer only about ξ thick. (F8) weakens the reaction where the fluidity exceeds that of the
homogeneous flow at the same stress:

    t₀ ∂g/∂t = A² d² ∇²g + [1 + β_ξ Y(μ) I_g/(1 + I_g/I_ξ)] R(μ, g, p) / (1 + κ X^n),
    X = I_g/I*(μ) = g/g*(μ, p),                                                (F8)

I*(μ) the homogeneous flow's inertial number (:meth:`NonlocalRheology.homogeneous_inertial_number`),
n the exponent (``conduction_exponent``). Where X^n ≫ 1/κ the fluidity is conducted rather
than relaxed. Rest (X = 0), the homogeneous flows (R = 0) and the stability of rest, hence
(F5) as h_start, are unchanged; at the homogeneous flow the cooperativity length is longer by
√(1 + κ). Where there is no homogeneous flow (μ <= μ_min, μ >= μ_max) X is taken as 0.
κ = 0 is the model above.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import brentq
from scipy.special import lambertw

from .base import CoefficientsMixin, Rheology, as_friction, check_finite, check_number, check_positive

__all__ = ["NonlocalCoefficients", "NonlocalRheology", "PARTICLE_DENSITY"]

#: ρ_p = m/𝒱 = 6/π in units d = m = 1 (Eq 1).
PARTICLE_DENSITY = 6.0 / math.pi
#: Below this inertial number S(μ) = (μ − μ_s)/I_loc(μ) is taken as its limit μ_loc'(0):
#: the quotient of two small numbers would carry the root finder's relative error.
_SMALL_INERTIAL_NUMBER = 1e-7
#: |μ − μ_s| below this is taken as this in F7's Y(μ) = 1 + μ_ξ/|μ − μ_s|.
_SMALL_FRICTION_DISTANCE = 1e-12

# Methods of the local model that describe normal stresses at a given I (delegated).
_DELEGATED = ("stress_ratio_xx", "stress_ratio_yy", "normal_stress_differences", "lag_angle",
              "eigenvalue_ratio", "deviatoric_ratio", "eigenvalues", "small_inertia_friction")


@dataclass(frozen=True)
class NonlocalCoefficients(CoefficientsMixin):
    """Coefficients of the non-local fluidity (module docstring, F1–F7).

    Defaults: A and ℓ_b fitted to the velocity profiles of the shipped reference DEM dataset
    around the paper's anisotropic coefficients, ``chute calibrate
    dem_reference/data/reference/*.h5 --nonlocal-around paper``: A = 0.472 ± 0.005,
    ℓ_b = 0.44 ± 0.03 d (``docs/validation.md``). t₀ is not calibrated: steady flows and
    h_stop do not depend on it.

    Parameters
    ----------
    nonlocal_amplitude : float
        A (dimensionless), > 0: ξ = A d/√|μ − μ_s| (F2).
    base_fluidity_length : float
        ℓ_b (units d), >= 0, of the base condition g(0) = ℓ_b ∂g/∂z(0) (F4); 0 gives g(0) = 0.
    fluidity_time : float
        t₀ of (F1) (units √(d/g)), > 0: the time scale on which g relaxes.
    weakening_friction : float
        Δμ of (F6), >= 0: the largest drop of the flowing state's friction; 0 (default)
        switches the weakening off.
    weakening_inertial_number : float
        I_w of (F6), > 0: the inertial number of the largest drop.
    cooperativity_decay : float
        β_ξ of (F7), >= 0: the cooperativity length of a flow at inertial number I is
        A d/√(|μ − μ_s| + β_ξ (|μ − μ_s| + μ_ξ) I/(1 + I/I_ξ)); 0 (default) switches the
        decay off.
    cooperativity_saturation : float
        I_ξ of (F7), > 0: the inertial number above which the decay saturates.
    cooperativity_yield_friction : float
        μ_ξ of (F7), >= 0: the friction scale below which the distance to yield no longer sets
        the flowing cooperativity length; 0 (default) keeps ξ ∝ |μ − μ_s|^(−1/2) in a flow.
    conduction_strength : float
        κ of (F8), >= 0: the reaction is divided by 1 + κ X^n, X the fluidity over that of the
        homogeneous flow at the same stress, so that where X^n ≫ 1/κ the fluidity is conducted
        rather than relaxed; 0 (default) switches F8 off.
    conduction_exponent : float
        n of (F8), >= 1: how sharply the reaction gives way as X grows.
    """

    nonlocal_amplitude: float = 0.472
    base_fluidity_length: float = 0.439
    fluidity_time: float = 1.0
    weakening_friction: float = 0.0
    weakening_inertial_number: float = 0.1
    cooperativity_decay: float = 0.0
    cooperativity_saturation: float = 1.0
    cooperativity_yield_friction: float = 0.0
    conduction_strength: float = 0.0
    conduction_exponent: float = 8.0

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "NonlocalCoefficients":
        """Strict inverse of ``to_dict``, except that a dict without both weakening keys (written
        before F6 existed) is read as a model without weakening, and one without both decay
        keys (written before F7 existed) as a model without the decay, one without μ_ξ
        as μ_ξ = 0, and one without both conduction keys (before F8) as a model without it."""
        if isinstance(values, dict) and not ({"weakening_friction", "weakening_inertial_number"} & set(values)):
            values = {**values, "weakening_friction": 0.0,
                      "weakening_inertial_number": cls.weakening_inertial_number}
        if isinstance(values, dict) and not ({"cooperativity_decay", "cooperativity_saturation"} & set(values)):
            values = {**values, "cooperativity_decay": 0.0,
                      "cooperativity_saturation": cls.cooperativity_saturation}
        if isinstance(values, dict) and "cooperativity_yield_friction" not in values:
            values = {**values, "cooperativity_yield_friction": 0.0}
        if isinstance(values, dict) and not ({"conduction_strength", "conduction_exponent"} & set(values)):
            values = {**values, "conduction_strength": 0.0, "conduction_exponent": cls.conduction_exponent}
        return super().from_dict(values)

    def __post_init__(self):
        owner = type(self).__name__
        check_positive(owner, "nonlocal_amplitude", self.nonlocal_amplitude)
        check_number("base_fluidity_length", self.base_fluidity_length, low=0.0, owner=owner)
        check_positive(owner, "fluidity_time", self.fluidity_time)
        check_number("weakening_friction", self.weakening_friction, low=0.0, owner=owner)
        check_positive(owner, "weakening_inertial_number", self.weakening_inertial_number)
        check_number("cooperativity_decay", self.cooperativity_decay, low=0.0, owner=owner)
        check_positive(owner, "cooperativity_saturation", self.cooperativity_saturation)
        check_number("cooperativity_yield_friction", self.cooperativity_yield_friction, low=0.0, owner=owner)
        check_number("conduction_strength", self.conduction_strength, low=0.0, owner=owner)
        check_number("conduction_exponent", self.conduction_exponent, low=1.0, owner=owner)


def _local_name(local) -> str:
    return str(getattr(local, "name", type(local).__name__))


class NonlocalRheology:
    """Non-local granular fluidity (F1) whose local branch is a local rheology (F3).

    Parameters
    ----------
    local : rheology.Rheology
        The local model (``MuIRheology`` or ``AnisotropicRheology``): it gives μ_s, g_loc and,
        in a flow, the normal stresses at the actual inertial number. It needs a yield friction
        μ_s = ``friction_bounds[0]`` > 0.
    coefficients : NonlocalCoefficients, optional
        Default: the calibrated defaults of :class:`NonlocalCoefficients`.

    Examples
    --------
    >>> from rheology import AnisotropicRheology, NonlocalRheology
    >>> model = NonlocalRheology(AnisotropicRheology())
    >>> model.name
    'nonlocal-anisotropic'
    >>> round(model.stopping_height(24.0) / model.stopping_height(26.0), 3) > 1
    True
    """

    def __init__(self, local, coefficients: NonlocalCoefficients | None = None):
        if isinstance(local, NonlocalRheology):
            raise ValueError("NonlocalRheology: the local model must be a local rheology, "
                             "not another NonlocalRheology")
        if not isinstance(local, Rheology):
            raise ValueError("NonlocalRheology: local must implement the rheology.Rheology protocol "
                             f"(friction, inertial_number, friction_bounds, ...), got {local!r}")
        coefficients = NonlocalCoefficients() if coefficients is None else coefficients
        if not isinstance(coefficients, NonlocalCoefficients):
            raise ValueError("NonlocalRheology: coefficients must be NonlocalCoefficients, "
                             f"got {type(coefficients).__name__}")
        mu_s, mu_max = (float(v) for v in local.friction_bounds)
        if not (math.isfinite(mu_s) and mu_s > 0.0):
            raise ValueError(f"NonlocalRheology: the local model {_local_name(local)!r} has no yield "
                             f"friction (friction_bounds[0] = {mu_s!r}); the fluidity needs mu_s > 0")
        slope = float(np.asarray(local.friction_derivative(np.float64(0.0))))
        if not (math.isfinite(slope) and slope > 0.0):
            raise ValueError(f"NonlocalRheology: the local friction of {_local_name(local)!r} must "
                             f"increase at I = 0 (dmu/dI(0) = {slope!r})")
        self._local = local
        self._coefficients = coefficients
        self._mu_s = mu_s
        self._mu_max = mu_max
        self._slope0 = slope
        self._slopes: dict[float, tuple[float, float]] = {}
        self._homogeneous: dict[float, tuple[float, float]] = {}
        self._mu_min = self._minimum_flowing_friction()

    # -- the Rheology protocol (homogeneous steady shear: the local model) -----------------
    @property
    def local(self):
        """The local model."""
        return self._local

    @property
    def coefficients(self) -> NonlocalCoefficients:
        return self._coefficients

    @property
    def name(self) -> str:
        return f"nonlocal-{_local_name(self._local)}"

    @property
    def friction_bounds(self) -> tuple[float, float]:
        """(μ_min, μ_max): no homogeneous flowing state at or below μ_min (μ_s without
        weakening, F6), no steady one at or above the local model's μ_max."""
        return (self._mu_min, self._mu_max)

    @property
    def max_inertial_number(self) -> float:
        cap = getattr(self._local, "max_inertial_number", math.inf)
        return float(cap() if callable(cap) else cap)

    def friction(self, I):
        return self._local.friction(I)

    def friction_derivative(self, I):
        return self._local.friction_derivative(I)

    def inertial_number(self, mu):
        return self._local.inertial_number(mu)

    def pressure(self, sigma_zz):
        return self._local.pressure(sigma_zz)

    def stress(self, I, sigma_zz):
        return self._local.stress(I, sigma_zz)

    def __getattr__(self, name):
        if name in _DELEGATED and hasattr(self._local, name):
            return getattr(self._local, name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def __repr__(self) -> str:
        return f"NonlocalRheology({self._local!r}, {self._coefficients!r})"

    def __eq__(self, other) -> bool:
        return (isinstance(other, NonlocalRheology) and self._local == other._local
                and self._coefficients == other._coefficients)

    def __hash__(self) -> int:
        return hash((type(self._local).__name__, self._coefficients))

    def with_coefficients(self, **changes) -> "NonlocalRheology":
        """A copy with some non-local coefficients replaced (validated)."""
        return NonlocalRheology(self._local, dataclasses.replace(self._coefficients, **changes))

    # -- the fluidity ------------------------------------------------------------------------
    @property
    def yield_friction(self) -> float:
        """μ_s, the local model's arrest friction ``friction_bounds[0]``."""
        return self._mu_s

    def secant_slope(self, mu) -> np.ndarray:
        """S(μ) = (μ − μ_s)/I_loc(μ) of (F3), shape of ``mu``.

        μ_loc'(0) at and below μ_s (and where I_loc is below 1e-7), 0 at and above μ_max.
        """
        return self._secant_slopes(as_friction(mu), derivative=False)[0]

    def secant_slope_derivative(self, mu) -> np.ndarray:
        """dS/dμ, shape of ``mu`` (0 outside μ_s < μ < μ_max; for Newton solvers).

        With I = I_loc(μ) and μ_loc'(I) the local friction's derivative,
        dS/dμ = [1 − S(μ)/μ_loc'(I)]/I; where I < 1e-7 its value at I = 1e-7 is used.
        """
        return self._secant_slopes(as_friction(mu), derivative=True)[1]

    def _secant_slopes(self, mu: np.ndarray, derivative: bool):
        """(S, dS/dμ or None) from one inversion I_loc(μ) of the local friction law."""
        slope = np.full(mu.shape, self._slope0)
        slope_derivative = np.zeros(mu.shape) if derivative else None
        flowing = (mu > self._mu_s) & (mu < self._mu_max)
        if flowing.any():
            I = np.asarray(self._local.inertial_number(mu[flowing]), dtype=float)
            slope[flowing] = np.where(I > _SMALL_INERTIAL_NUMBER,
                                      (mu[flowing] - self._mu_s) / np.maximum(I, _SMALL_INERTIAL_NUMBER),
                                      self._slope0)
            if derivative:
                I = np.maximum(I, _SMALL_INERTIAL_NUMBER)
                S = (np.asarray(self._local.friction(I), dtype=float) - self._mu_s) / I
                dmu = np.asarray(self._local.friction_derivative(I), dtype=float)
                slope_derivative[flowing] = (1.0 - S / dmu) / I
        slope[mu >= self._mu_max] = 0.0
        return slope, slope_derivative

    def saturation(self, mu, pressure) -> np.ndarray:
        """c(μ, p) = μ S(μ) d √(ρ_p/p) of (F1, F3), broadcast shape; p > 0."""
        mu = as_friction(mu)
        p = self._positive_pressure(pressure)
        if mu.ndim == 0:  # one friction for all pressures (steady chute flow)
            return self._scalar_slope(float(mu)) * float(mu) * np.sqrt(PARTICLE_DENSITY / p)
        return mu * self.secant_slope(mu) * np.sqrt(PARTICLE_DENSITY / p)

    def _scalar_slope(self, mu: float) -> float:
        return self._scalar_slopes(mu)[0]

    def _scalar_slopes(self, mu: float) -> tuple[float, float]:
        # steady solves ask for S(tan θ) at every iteration: one root find per friction
        cached = self._slopes.get(mu)
        if cached is None:
            slope, slope_derivative = self._secant_slopes(as_friction(mu), derivative=True)
            cached = self._slopes[mu] = (float(slope), float(slope_derivative))
        return cached

    @property
    def has_weakening(self) -> bool:
        """True if the friction weakening (F6) is on (Δμ > 0)."""
        return self._coefficients.weakening_friction > 0.0

    @property
    def has_closed_form_stopping_height(self) -> bool:
        """True if h_stop is F5's h_start: neither weakening (F6) nor the cooperativity decay
        (F7) is on. Either can make the bifurcation from rest subcritical, and h_stop is then
        the fold of the flowing branch (``solver.stopping_height``)."""
        return (not self.has_weakening and self._coefficients.cooperativity_decay == 0.0
                and not self.has_conduction)

    def weakening(self, I) -> np.ndarray:
        """Δμ w(I/I_w) = Δμ (I/I_w) e^{1 − I/I_w} of (F6), shape of ``I`` (I >= 0)."""
        c = self._coefficients
        x = np.asarray(I, dtype=float) / c.weakening_inertial_number
        return c.weakening_friction * x * np.exp(1.0 - x)

    def fluidity_source(self, mu, g, pressure, mu_derivative: bool = True):
        """The reaction R(μ, g, p) of (F1) with (F6), and its derivatives in g and in μ.

        Parameters
        ----------
        mu : float or ndarray
            Friction |τ|/p >= 0 (one value for a whole steady layer, or one per point).
        g : ndarray
            Fluidity >= 0 (1/time).
        pressure : ndarray
            p > 0. ``mu``, ``g`` and ``pressure`` broadcast together.
        mu_derivative : bool
            Compute dR/dμ (False: None in its place, and the local friction law is inverted
            once less).

        Returns
        -------
        R, dR/dg, dR/dμ : ndarray
            Broadcast shape. R = s(I_g/I*(μ)) [1 + β_ξ Y(μ) I_g/(1 + I_g/I_ξ)] [(μ − μ_s) g
            − c(μ, p) g² + Δμ w(I_g/I_w) g] (F6, F7, F8; s = 1 without F8).
        """
        mu = as_friction(mu)
        g = np.asarray(g, dtype=float)
        p = self._positive_pressure(pressure)
        root = np.sqrt(PARTICLE_DENSITY / p)
        if mu.ndim == 0:
            slope, slope_derivative = self._scalar_slopes(float(mu))
        else:
            slope, slope_derivative = self._secant_slopes(mu, derivative=mu_derivative)
        c = mu * slope * root
        excess = mu - self._mu_s
        source = excess * g - c * g * g
        d_g = excess - 2.0 * c * g
        d_mu = g - (slope + mu * slope_derivative) * root * g * g if mu_derivative else None
        if self.has_weakening:
            coefficients = self._coefficients
            per_mu = g * root / coefficients.weakening_inertial_number  # I_g/(I_w μ)
            x = mu * per_mu
            decay = coefficients.weakening_friction * np.exp(1.0 - x)
            source = source + decay * x * g
            d_g = d_g + decay * x * (2.0 - x)
            if mu_derivative:
                d_mu = d_mu + decay * (1.0 - x) * per_mu * g
        if self._coefficients.cooperativity_decay > 0.0:
            factor, d_factor, d_factor_mu = self._cooperativity_factor(mu * root * g, mu)  # of I_g
            d_g = factor * d_g + d_factor * mu * root * source
            if mu_derivative:
                d_mu = factor * d_mu + (d_factor * root * g + d_factor_mu) * source
            source = factor * source
        if self.has_conduction:
            inertial = mu * root * g  # I_g
            screening, d_inertial, d_screening_mu = self._conduction_factor(inertial, mu)
            d_g = screening * d_g + d_inertial * mu * root * source
            if mu_derivative:
                d_mu = screening * d_mu + (d_inertial * root * g + d_screening_mu) * source
            source = screening * source
        return source, d_g, d_mu

    def fluidity_source_scale(self, mu, g, pressure) -> np.ndarray:
        """The size of the terms that cancel in the reaction R of :meth:`fluidity_source`,
        s(I_g/I*(μ)) [1 + β_ξ Y(μ) I_g/(1 + I_g/I_ξ)] [|μ − μ_s| g + c(μ, p) g² + Δμ w(I_g/I_w) g]
        (broadcast shape): R's round-off floor is about machine epsilon times this.

        Parameters are those of :meth:`fluidity_source` (g >= 0)."""
        mu = as_friction(mu)
        g = np.abs(np.asarray(g, dtype=float))
        p = self._positive_pressure(pressure)
        root = np.sqrt(PARTICLE_DENSITY / p)
        inertial = mu * root * g  # I_g
        size = np.abs(mu - self._mu_s) * g + self.saturation(mu, p) * g * g
        if self.has_weakening:
            size = size + self.weakening(inertial) * g
        if self._coefficients.cooperativity_decay > 0.0:
            size = size * self._cooperativity_factor(inertial, mu)[0]
        if self.has_conduction:
            size = size * self._conduction_factor(inertial, mu)[0]
        return size

    def _cooperativity_factor(self, I, mu):
        """1 + β_ξ Y(μ) I/(1 + I/I_ξ) of (F7), its derivative in I and in μ at fixed I
        (broadcast shape of ``I`` and ``mu``)."""
        c = self._coefficients
        saturation = 1.0 / (1.0 + I / c.cooperativity_saturation)
        decay = c.cooperativity_decay
        if c.cooperativity_yield_friction == 0.0:
            return 1.0 + decay * I * saturation, decay * saturation * saturation, 0.0
        excess = mu - self._mu_s
        # at μ = μ_s exactly Y is infinite: R is then held at 0 with an enormous but finite weight
        distance = np.maximum(np.abs(excess), _SMALL_FRICTION_DISTANCE)
        scale = decay * (1.0 + c.cooperativity_yield_friction / distance)  # β_ξ Y(μ)
        d_scale = -decay * c.cooperativity_yield_friction * np.sign(excess) / (distance * distance)
        return (1.0 + scale * I * saturation, scale * saturation * saturation,
                d_scale * I * saturation)

    @property
    def has_conduction(self) -> bool:
        """True if the conduction into over-fluidised zones (F8) is on (κ > 0)."""
        return self._coefficients.conduction_strength > 0.0

    def _conduction_factor(self, I, mu):
        """s = 1/(1 + κ X^n) with X = I/I*(μ) (F8), ds/dI, and ds/dμ at fixed I (broadcast
        shape of ``I`` and ``mu``). s = 1 where there is no homogeneous steady flow (μ <= μ_min
        or μ >= μ_max): F8 measures the fluidity against that flow."""
        c = self._coefficients
        if np.ndim(mu) == 0:
            reference, d_reference = self._homogeneous_state(float(mu))
        else:
            reference, d_reference = self._homogeneous_roots(np.asarray(mu, dtype=float))
        reference, d_reference = np.asarray(reference, dtype=float), np.asarray(d_reference, dtype=float)
        exists = (reference > 0.0) & np.isfinite(reference)
        reference = np.where(exists, reference, 1.0)
        ratio = np.where(exists, np.asarray(I, dtype=float) / reference, 0.0)  # X
        n = c.conduction_exponent
        weight = c.conduction_strength * ratio ** n  # κ X^n
        screening = 1.0 / (1.0 + weight)
        squared = screening * screening
        d_inertial = -n * c.conduction_strength * ratio ** (n - 1.0) * squared / reference
        d_mu = np.where(exists, n * weight * squared * d_reference / reference, 0.0)
        return screening, d_inertial, d_mu

    def _homogeneous_roots(self, mu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """I*(μ) of :meth:`homogeneous_inertial_number` and dI*/dμ for an array of frictions
        (vectorised; 0 and 0 at and below μ_min, inf and 0 at and above μ_max)."""
        I = np.zeros(mu.shape)
        dI = np.zeros(mu.shape)
        I[mu >= self._mu_max] = np.inf
        flowing = (mu > self._mu_min) & (mu < self._mu_max)
        if not flowing.any():
            return I, dI
        m = mu[flowing]
        local = np.zeros(m.shape)
        above = m > self._mu_s
        if above.any():
            local[above] = np.asarray(self._local.inertial_number(m[above]), dtype=float)
        if not self.has_weakening:
            I[flowing] = local
            dI[flowing] = 1.0 / np.asarray(self._local.friction_derivative(local), dtype=float)
            return I, dI
        slope, slope_derivative = self._secant_slopes(m, derivative=True)
        c = self._coefficients
        I_w, drop = c.weakening_inertial_number, c.weakening_friction

        def excess(I):
            x = I / I_w
            return m - self._mu_s - slope * I + drop * x * np.exp(1.0 - x)

        # beyond max(I_loc, I_w) F decreases, and F <= 0 at (μ − μ_s + Δμ)/S: the bracket
        low = np.maximum(local, I_w)
        high = np.maximum((m - self._mu_s + drop) / slope, low)
        concave = excess(low) <= 0.0
        if concave.any():  # the largest root lies on the concave part below I_w
            high[concave] = low[concave]
            low[concave] = self._weakening_peak(slope[concave]) * I_w
        for _ in range(200):  # bisection: F(low) >= 0 >= F(high)
            middle = 0.5 * (low + high)
            positive = excess(middle) >= 0.0
            low = np.where(positive, middle, low)
            high = np.where(positive, high, middle)
            if np.all(high - low <= 4 * np.finfo(float).eps * high):
                break
        root = np.where(excess(low) >= 0.0, 0.5 * (low + high), 0.0)  # no flowing state: rest
        x = root / I_w
        d_excess_dI = -slope + drop / I_w * (1.0 - x) * np.exp(1.0 - x)
        d_excess_dmu = 1.0 - slope_derivative * root
        I[flowing] = root
        dI[flowing] = -d_excess_dmu / d_excess_dI
        return I, dI

    def _weakening_maximum(self, mu: float) -> tuple[float, float]:
        """(I, F) at the maximum over I >= 0 of F(I) = μ − μ_s − S(μ) I + Δμ w(I/I_w).

        F is concave for I < 2 I_w and decreasing beyond I_w; its derivative
        −S + (Δμ/I_w)(1 − x) e^{1−x} vanishes at x = 1 − W₀(S I_w/Δμ) (W₀ Lambert's).
        """
        c = self._coefficients
        slope = self._scalar_slope(mu)
        x = float(self._weakening_peak(np.asarray(slope)))
        I = x * c.weakening_inertial_number
        return I, mu - self._mu_s - slope * I + c.weakening_friction * x * math.exp(1.0 - x)

    def _weakening_peak(self, slope: np.ndarray) -> np.ndarray:
        """x = I/I_w at the maximum of F for secant slopes ``slope`` (:meth:`_weakening_maximum`):
        1 − W₀(S I_w/Δμ), or 0 where S I_w/Δμ >= e (F decreasing from I = 0)."""
        c = self._coefficients
        kappa = slope * c.weakening_inertial_number / c.weakening_friction
        return np.where(kappa >= math.e, 0.0, 1.0 - lambertw(np.minimum(kappa, math.e)).real)

    def _minimum_flowing_friction(self) -> float:
        if not self.has_weakening:
            return self._mu_s
        # below μ_s, S is the constant μ_loc'(0): the maximum of F is μ − μ_s + const
        _, at_yield = self._weakening_maximum(self._mu_s)
        return self._mu_s - max(at_yield, 0.0)

    def homogeneous_inertial_number(self, mu: float) -> float:
        """I*(μ): the inertial number of the homogeneous steady flow at friction μ (scalar).

        The largest root of μ − μ_s − S(μ) I + Δμ w(I/I_w) = 0 (F3, F6): the local model's
        I_loc(μ) without weakening, larger with it. 0 at or below μ_min (``friction_bounds[0]``).

        Raises
        ------
        NoSteadyFlowError
            At or above μ_max (no homogeneous steady flow).
        """
        mu = float(as_friction(mu))
        if mu >= self._mu_max:
            self._local.inertial_number(mu)  # raises NoSteadyFlowError
        return self._homogeneous_state(mu)[0]

    def _homogeneous_state(self, mu: float) -> tuple[float, float]:
        """(I*(μ), dI*/dμ) for one friction, cached: every steady solve at a friction asks for
        them again (holdup, density, start, F8 at every iteration)."""
        cached = self._homogeneous.get(mu)
        if cached is None:
            I, dI = self._homogeneous_roots(np.array([mu]))
            cached = self._homogeneous[mu] = (float(I[0]), float(dI[0]))
        return cached

    def homogeneous_fluidity(self, mu: float, pressure) -> np.ndarray:
        """g*(μ, p) = I*(μ) √(p/ρ_p)/(d μ), the homogeneous flowing state (F6), shape of
        ``pressure``; g_loc (F3) without weakening. A supersolution of the steady (F1)."""
        p = self._positive_pressure(pressure)
        mu = float(as_friction(mu))
        if mu <= 0.0:
            return np.zeros(p.shape)
        return self.homogeneous_inertial_number(mu) * np.sqrt(p / PARTICLE_DENSITY) / mu

    def local_fluidity(self, mu, pressure) -> np.ndarray:
        """g_loc(μ, p) = I_loc(μ) √(p/ρ_p)/(d μ) (F3); 0 at and below μ_s; broadcast shape.

        Raises
        ------
        NoSteadyFlowError
            At or above μ_max (no homogeneous steady flow).
        """
        mu = as_friction(mu)
        p = self._positive_pressure(pressure)
        # one root find for a uniform friction (steady chute flow), else one per point
        I = np.asarray(self._local.inertial_number(mu), dtype=float)
        mu, p, I = np.broadcast_arrays(mu, p, I)
        out = np.zeros(mu.shape)
        positive = mu > 0.0
        out[positive] = I[positive] * np.sqrt(p[positive] / PARTICLE_DENSITY) / mu[positive]
        return out

    def cooperativity_length(self, mu, inertial_number=0.0) -> np.ndarray:
        """ξ(μ, I) = A d/√(|μ − μ_s| + β_ξ (|μ − μ_s| + μ_ξ) I/(1 + I/I_ξ)) (F2, F7), divided
        by √s(I/I*(μ)) with F8; broadcast shape of ``mu`` and ``inertial_number`` (I >= 0; inf
        at μ = μ_s unless μ_ξ > 0 and I > 0). At I = 0, or with β_ξ = 0 and without F8, F2's
        ξ(μ). At the homogeneous flow (I = I*(μ)) it is the length over which small departures
        from that flow relax."""
        mu = as_friction(mu)
        I = np.asarray(inertial_number, dtype=float)
        if not np.isfinite(I).all() or (I < 0.0).any():
            raise ValueError("NonlocalRheology.cooperativity_length: inertial_number must be finite "
                             f"and >= 0, got min {float(np.min(I))!r}")
        c = self._coefficients
        distance = np.abs(mu - self._mu_s)
        saturated = I / (1.0 + I / c.cooperativity_saturation)
        # the product |μ − μ_s| Y(μ) written out: finite at μ = μ_s
        rate = distance + c.cooperativity_decay * (distance + c.cooperativity_yield_friction) * saturated
        if self.has_conduction:
            rate = rate * self._conduction_factor(I, mu)[0]
        with np.errstate(divide="ignore"):
            return c.nonlocal_amplitude / np.sqrt(rate)

    def starting_height(self, theta_deg: float) -> float:
        """h_start(θ) of (F5) in d: the thinnest layer at θ whose rest state g = 0 is unstable.

        Without weakening or decay this is also the stopping height (:meth:`stopping_height`);
        with either (F6, F7) a flowing layer may keep flowing down to a smaller h_stop
        (``solver.stopping_height``).
        inf at or below the yield angle atan(μ_s).
        """
        check_finite("NonlocalRheology.starting_height", "theta_deg", theta_deg)
        if not 0.0 < theta_deg < 90.0:
            raise ValueError(f"NonlocalRheology.starting_height: theta_deg must lie in (0, 90), got {theta_deg!r}")
        excess = math.tan(math.radians(theta_deg)) - self._mu_s
        if excess <= 0.0:
            return math.inf
        k = math.sqrt(excess) / self._coefficients.nonlocal_amplitude
        return (0.5 * math.pi - math.atan(self._coefficients.base_fluidity_length * k)) / k

    def starting_angle_deg(self, height: float) -> float:
        """θ_start(h) in degrees, the inverse of :meth:`starting_height` (θ above atan(μ_s))."""
        check_positive("NonlocalRheology.starting_angle_deg", "height", height)
        A, ell = self._coefficients.nonlocal_amplitude, self._coefficients.base_fluidity_length
        # k h + atan(ℓ k) = π/2 is increasing in k: one root in (0, π/(2h)]
        k = brentq(lambda k: k * height + math.atan(ell * k) - 0.5 * math.pi, 0.0, 0.5 * math.pi / height,
                   xtol=1e-15, rtol=4 * np.finfo(float).eps)
        return math.degrees(math.atan(self._mu_s + (A * k) ** 2))

    def stopping_height(self, theta_deg: float) -> float:
        """h_stop(θ) of (F5) in d, for a model without weakening or decay (= :meth:`starting_height`).

        Raises
        ------
        ValueError
            With weakening (F6) or cooperativity decay (F7), whose h_stop is a fold of the
            steady flows that needs the solver: use ``solver.stopping_height(model, theta_deg)``.
        """
        self._check_closed_form("stopping_height")
        return self.starting_height(theta_deg)

    def stopping_angle_deg(self, height: float) -> float:
        """θ_stop(h) in degrees, the inverse of :meth:`stopping_height` (no weakening or decay)."""
        self._check_closed_form("stopping_angle_deg")
        return self.starting_angle_deg(height)

    def _check_closed_form(self, method: str) -> None:
        if not self.has_closed_form_stopping_height:
            c = self._coefficients
            raise ValueError(f"NonlocalRheology.{method}: with friction weakening or cooperativity decay "
                             f"(weakening_friction = {c.weakening_friction:g}, cooperativity_decay = "
                             f"{c.cooperativity_decay:g}) h_stop is a fold of the steady flows; use "
                             "solver.stopping_height(model, theta_deg)")

    # -- serialisation -----------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """``{"local": name, "local_coefficients": {...}, "nonlocal_coefficients": {...}}``."""
        return {"local": _local_name(self._local),
                "local_coefficients": self._local.coefficients.to_dict(),
                "nonlocal_coefficients": self._coefficients.to_dict()}

    @classmethod
    def from_dict(cls, data) -> "NonlocalRheology":
        """Inverse of :meth:`to_dict` for the package's local models."""
        from .anisotropic import AnisotropicCoefficients, AnisotropicRheology
        from .mu_i import MuICoefficients, MuIRheology

        if not isinstance(data, dict) or set(data) != {"local", "local_coefficients", "nonlocal_coefficients"}:
            raise ValueError("NonlocalRheology.from_dict expects the keys 'local', "
                             "'local_coefficients', 'nonlocal_coefficients'")
        models = {"mu-i": (MuIRheology, MuICoefficients),
                  "anisotropic": (AnisotropicRheology, AnisotropicCoefficients)}
        if data["local"] not in models:
            raise ValueError(f"NonlocalRheology.from_dict: unknown local model {data['local']!r}; "
                             f"known: {sorted(models)}")
        model, coefficients = models[data["local"]]
        return cls(model(coefficients.from_dict(dict(data["local_coefficients"]))),
                   NonlocalCoefficients.from_dict(dict(data["nonlocal_coefficients"])))

    # -- helpers -------------------------------------------------------------------------------
    @staticmethod
    def _positive_pressure(pressure) -> np.ndarray:
        if pressure is None:
            raise ValueError("pressure must be a number or an array of numbers, got None")
        p = np.asarray(pressure, dtype=float)
        if not np.isfinite(p).all() or (p <= 0.0).any():
            raise ValueError(f"pressure must be finite and > 0, got min(p) = {float(np.min(p)):g}")
        return p
