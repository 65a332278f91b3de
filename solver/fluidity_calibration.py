"""Calibration of the non-local coefficients (A, ℓ_b; optionally the local friction law) from
steady DEM profiles and h_stop(θ).

The local branch (μ(I) or the anisotropic model, and the density closure ν(I)) is given —
typically calibrated on the bulk of the same runs (``rheology.calibration``). The non-local
coefficients are then fitted by least squares (``scipy.optimize.least_squares``) to

- the velocity profile of every steady run: residuals (u_model(z_j) − u_DEM(z_j))/(u_rms √n) at
  the DEM grid points 0 ≤ z_j ≤ min(z_s, h), so that each run contributes its relative L2 error
  ‖u_model − u_DEM‖/‖u_DEM‖ squared, whatever its resolution;
- optionally (``surface_velocity_weight``, ``flow_rate_weight``) the relative errors of every
  run's surface velocity and flow rate, weighted, one residual each;
- the stopping heights: residuals h_stop,model(θ)/h_stop,DEM(θ) − 1, one per inclination
  (``solver.stopping_height``: F5 of ``rheology.fluidity``, or with the friction weakening F6
  the fold of the flowing branch, against the DEM brackets of ``dem_reference.stopping``).

With ``fit_friction`` the local friction law's three coefficients (θ1, θ2, I0 of Eq 41, or θ1*,
θ2*, I0* of Eq 40d) are fitted as well, starting from the bulk calibration's. In flows a few
h_stop deep the non-local term is felt across the whole layer, so the friction fitted to their
bulk points with a local model is not the local branch of the non-local one; the normal-stress
coefficients and ν(I) stay as calibrated on the bulk.

Every model run holds the DEM run's mass per unit base area (:func:`solver.holdup.solve_steady_for_mass`).
Standard errors come from the Jacobian at the optimum, σ² (JᵀJ)⁻¹ with σ² the residual variance
per degree of freedom; neighbouring profile points are not independent, so they are lower bounds.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import asdict, dataclass
from typing import Any, Iterable, Sequence

import numpy as np
from scipy.integrate import trapezoid
from scipy.optimize import least_squares

from rheology.base import check_number
from rheology.calibration import profile_points, surface_height
from rheology.errors import NoSteadyFlowError
from rheology.fluidity import NonlocalCoefficients, NonlocalRheology
from rheology.profiles import Profiles

from .arrest import stopping_height, stopping_height_or_nan
from .density import PARTICLE_DENSITY, ConstantVolumeFraction, LinearVolumeFraction
from .holdup import solve_steady_for_mass
from .problem import ChuteProblem

__all__ = ["FlowObservation", "StoppingObservation", "RunFit", "NonlocalCalibration",
           "calibrate_nonlocal", "predict_observation", "synthetic_observation", "StoppingLaw",
           "PAPER_STOPPING_LAW", "fit_stopping_law", "fit_key", "weakening_by_default",
           "SURFACE_VELOCITY_WEIGHT", "FLOW_RATE_WEIGHT",
           "cooperativity_decay_by_default", "profile_error", "fit_start"]

#: Fitted coefficients and their bounds.
PARAMETERS = ("nonlocal_amplitude", "base_fluidity_length")
BOUNDS = ((1e-3, 0.0), (10.0, 50.0))
#: The friction weakening's coefficients (F6) in a fit with ``fit_weakening``, their bounds,
#: and their start when the initial coefficients have none.
WEAKENING_PARAMETERS = ("weakening_friction", "weakening_inertial_number")
WEAKENING_BOUNDS = ((0.0, 1e-3), (0.5, 3.0))
WEAKENING_START = (0.02, 0.1)
#: The cooperativity decay β_ξ and its yield friction scale μ_ξ (F7) in a fit with
#: ``fit_cooperativity_decay``: their bounds, and their start when the initial coefficients
#: have no decay. Its saturation I_ξ is kept (the initial coefficients', by default 1):
#: profiles and stopping heights do not determine it beside A and β_ξ (``docs/theory.md``).
COOPERATIVITY_PARAMETERS = ("cooperativity_decay", "cooperativity_yield_friction")
COOPERATIVITY_BOUNDS = ((0.0, 0.0), (1e4, 1.0))
COOPERATIVITY_START = (10.0, 0.02)
#: The conduction strength κ (F8) in a fit with ``fit_conduction``: its bounds, and its start
#: when the initial coefficients have none. The exponent n is kept (the initial
#: coefficients', by default 8).
CONDUCTION_PARAMETERS = ("conduction_strength",)
CONDUCTION_BOUNDS = ((0.0,), (100.0,))
CONDUCTION_START = (0.1,)
#: Bounds of the friction law's (θ1 in degrees, θ2 − θ1 in degrees, I0) in a joint fit.
FRICTION_BOUNDS = ((1.0, 0.5, 1e-3), (45.0, 44.0, 10.0))
#: Elements (P2) of every solve inside the fit (the flow rate differs from that of 200 elements
#: by far less than the DEM runs' statistical noise).
CALIBRATION_ELEMENTS = 60
#: Default weight of a stopping-height residual (one run's profile residual has weight 1).
STOPPING_WEIGHT = 1.0
#: Default weights of a run's relative surface-velocity and flow-rate errors as residuals beside
#: its profile (whose residuals sum to its relative L2 error squared): 0 leaves them out.
SURFACE_VELOCITY_WEIGHT = 0.0
FLOW_RATE_WEIGHT = 0.0
#: Relative stopping-height residual of a trial model without a finite h_stop (or whose h_stop
#: is more than this much too large): a finite penalty keeps the least-squares cost finite.
MISSED_STOPPING_HEIGHT = 10.0


@dataclass(frozen=True, eq=False)
class FlowObservation:
    """A steady DEM run as the calibration and the comparison see it.

    Attributes
    ----------
    label : str
    theta_deg : float
    mass : float
        Mass per unit base area M (m d⁻²).
    z, u : ndarray, shape (n,)
        Heights 0 ≤ z ≤ z_s of the DEM grid and the down-slope velocity there.
    surface_height : float
        z_s (d), from the density profile (:func:`rheology.calibration.surface_height`).
    flow_rate : float
        q = ∫ρ u dz over the whole profile (mass flux per unit width).
    surface_velocity : float
        u(z_s).
    """

    label: str
    theta_deg: float
    mass: float
    z: np.ndarray
    u: np.ndarray
    surface_height: float
    flow_rate: float
    surface_velocity: float

    @classmethod
    def from_profiles(cls, profiles: Profiles, width: float = 1.0, label: str | None = None) -> "FlowObservation":
        """From a steady DEM profiles file (its set of coarse-graining width ``width``)."""
        profile_set = profiles.width(width)
        points = profile_points(profile_set)
        z = np.asarray(points["z"], dtype=float)
        velocity = np.asarray(profile_set["velocity"], dtype=float)[:, 0]
        density = (np.asarray(profile_set["density"], dtype=float) if "density" in profile_set
                   else PARTICLE_DENSITY * points["volume_fraction"])
        prov = profiles.provenance
        theta = float(prov.get("theta_deg", math.nan))
        if not math.isfinite(theta):
            raise ValueError(f"{label or 'profiles'}: no theta_deg in the provenance")
        n_flow, box = prov.get("n_flow"), prov.get("box")
        if n_flow is not None and box is not None:
            lx, ly = (float(v) for v in np.atleast_1d(box)[:2])
            mass = float(n_flow) * float(prov.get("particle_mass", 1.0)) / (lx * ly)
        else:
            mass = float(trapezoid(np.nan_to_num(density), z))
        z_s = surface_height(z, points["volume_fraction"])
        finite = np.isfinite(velocity)
        flow_rate = float(trapezoid(np.nan_to_num(density * velocity), z))
        inside = (z >= 0.0) & (z <= z_s) & finite
        return cls(label=label or str(prov.get("label", "run")), theta_deg=theta, mass=mass,
                   z=z[inside], u=velocity[inside], surface_height=z_s, flow_rate=flow_rate,
                   surface_velocity=float(np.interp(z_s, z[finite], velocity[finite])))


@dataclass(frozen=True)
class StoppingObservation:
    """h_stop(θ) of the DEM: a bracket's midpoint and half-width (d), and the mass per unit
    base area of a layer that thick (m d⁻², NaN if unknown)."""

    theta_deg: float
    height: float
    half_width: float
    mass_per_area: float = math.nan


def _json_number(value):
    """``value`` for strict JSON: a non-finite float (a missed run or fold) as None."""
    return None if isinstance(value, float) and not math.isfinite(value) else value


def _number_from_json(value):
    """Inverse of :func:`_json_number`: None as NaN."""
    return math.nan if value is None else value


def profile_error(z, u, z_ref, u_ref) -> float:
    """Relative L2 difference ‖u − u_ref‖/‖u_ref‖ of two velocity profiles at the points
    ``z_ref`` (u interpolated there and held at its last value above ``z[-1]``): a model's or
    another DEM realization's profile against a DEM run's. Arrays of shape (n,) and (m,)."""
    on_grid = np.interp(z_ref, z, u, right=u[-1])
    norm = float(np.sqrt(np.mean(u_ref ** 2)))
    return float(np.sqrt(np.mean((on_grid - u_ref) ** 2)) / norm)


@dataclass(frozen=True, eq=False)
class RunFit:
    """Model against one DEM run."""

    label: str
    theta_deg: float
    model_height: float
    model_flow_rate: float
    model_surface_velocity: float
    profile_error: float
    flow_rate_error: float
    surface_velocity_error: float
    status: str

    def to_dict(self) -> dict[str, Any]:
        """The fields, non-finite numbers as None (strict JSON)."""
        return {key: _json_number(value) for key, value in self.__dict__.items()}

    @classmethod
    def from_dict(cls, data) -> "RunFit":
        """Inverse of :meth:`to_dict`."""
        return cls(**{key: _number_from_json(value) for key, value in data.items()})

    @classmethod
    def of(cls, profile, observation: "FlowObservation") -> "RunFit":
        """A model's steady flow ``profile`` (FlowProfile) against the DEM run ``observation``:
        the profile error ‖u_model − u_DEM‖/‖u_DEM‖ at the run's grid points (the model's u
        held at its surface value above its height), and the relative flow-rate and
        surface-velocity errors."""
        error = profile_error(profile.z, profile.u, observation.z, observation.u)
        q = profile.mass_flux
        return cls(observation.label, observation.theta_deg, profile.height, q, profile.surface_velocity,
                   error, q / observation.flow_rate - 1.0,
                   profile.surface_velocity / observation.surface_velocity - 1.0, profile.status)


@dataclass(frozen=True, eq=False)
class NonlocalCalibration:
    """Result of :func:`calibrate_nonlocal`.

    Attributes
    ----------
    model : NonlocalRheology
        The local model with the fitted non-local coefficients.
    errors : dict of str to float
        Standard errors of the fitted coefficients (lower bounds, see the module docstring).
    runs : tuple of RunFit
    stopping : tuple of (theta_deg, DEM h_stop, DEM half-width, model h_stop)
    rms : float
        Root mean square of the residuals.
    around : dict
        Coefficients of the local model the fit was given (``model.local``'s, unless the
        friction law was fitted).
    fitted_friction : tuple of str
        The local friction coefficients that were fitted (empty: the local model as given).
    """

    model: NonlocalRheology
    errors: dict
    runs: tuple
    stopping: tuple
    rms: float
    around: dict = dataclasses.field(default_factory=dict)
    fitted_friction: tuple = ()

    @property
    def coefficients(self) -> NonlocalCoefficients:
        return self.model.coefficients

    def to_dict(self) -> dict[str, Any]:
        return {"coefficients": self.coefficients.to_dict(), "errors": dict(self.errors),
                "local": self.model.local.name, "local_coefficients": self.model.local.coefficients.to_dict(),
                "around": dict(self.around or self.model.local.coefficients.to_dict()),
                "fitted_friction": list(self.fitted_friction),
                "runs": [r.to_dict() for r in self.runs],
                "stopping": [dict(zip(("theta_deg", "dem_height", "dem_half_width", "model_height"),
                                      (*s[:3], _json_number(s[3])))) for s in self.stopping],
                "rms": self.rms}

    @classmethod
    def from_dict(cls, data, local) -> "NonlocalCalibration":
        """Inverse of :meth:`to_dict` for a fit given the local model ``local`` (whose
        coefficients must be the stored ``around`` ones to :data:`KEY_DIGITS` significant
        digits)."""
        around = dict(data.get("around", data["local_coefficients"]))
        if _key_digits(local.coefficients.to_dict()) != _key_digits(around):
            raise ValueError("NonlocalCalibration.from_dict: the stored fit was made around other "
                             "local coefficients")
        fitted = tuple(data.get("fitted_friction", ()))
        stored_local = dict(data["local_coefficients"])
        fitted_local = _with_friction(local, fitted, [stored_local[n] for n in fitted]) if fitted else local
        model = NonlocalRheology(fitted_local, NonlocalCoefficients.from_dict(dict(data["coefficients"])))
        runs = tuple(RunFit.from_dict(run) for run in data["runs"])
        stopping = tuple((s["theta_deg"], s["dem_height"], s["dem_half_width"],
                          _number_from_json(s["model_height"])) for s in data["stopping"])
        return cls(model, dict(data["errors"]), runs, stopping, float(data["rms"]), around, fitted)

    def format_table(self) -> str:
        c = self.coefficients
        lines = [f"non-local fluidity around {self.model.local.name} (rms residual {self.rms:.4f})",
                 f"  A   = {c.nonlocal_amplitude:.4f} ± {self.errors['nonlocal_amplitude']:.4f}",
                 f"  ℓ_b = {c.base_fluidity_length:.4f} ± {self.errors['base_fluidity_length']:.4f} d"]
        local = self.model.local.coefficients
        if self.model.has_weakening:
            lines += [f"  Δμ  = {c.weakening_friction:.4f} ± {self.errors.get('weakening_friction', 0.0):.4f}",
                      f"  I_w = {c.weakening_inertial_number:.4f} ± {self.errors.get('weakening_inertial_number', 0.0):.4f}"]
        if c.cooperativity_decay > 0.0:
            lines += [f"  β_ξ = {c.cooperativity_decay:.4g} ± {self.errors.get('cooperativity_decay', 0.0):.2g}",
                      f"  μ_ξ = {c.cooperativity_yield_friction:.4g} ± "
                      f"{self.errors.get('cooperativity_yield_friction', 0.0):.2g}",
                      f"  I_ξ = {c.cooperativity_saturation:.4g} (kept)"]
        if self.model.has_conduction:
            lines += [f"  κ   = {c.conduction_strength:.4g} ± {self.errors.get('conduction_strength', 0.0):.2g}",
                      f"  n   = {c.conduction_exponent:.4g} (kept)"]
        for name in self.fitted_friction:
            lines.append(f"  {name} = {getattr(local, name):.4f} ± {self.errors[name]:.4f} "
                         f"(from {self.around[name]:.4f})")
        for theta, h, dh, hm in self.stopping:
            lines.append(f"  h_stop({theta:g}°): DEM {h:.2f} ± {dh:.2f}, model {hm:.2f} ({hm / h - 1:+.1%})")
        lines += [f"  {run.label}: {run.status}" for run in self.runs if not math.isfinite(run.model_flow_rate)]
        return "\n".join(lines)


def synthetic_observation(model, theta_deg: float, mass: float, closure, n_elements: int = 40,
                          label: str | None = None) -> FlowObservation:
    """The steady flow of ``model`` at ``theta_deg`` holding ``mass`` per unit base area, as a
    FlowObservation: noise-free data for testing a calibration (its profile on the solver's
    mesh, its own height as the surface).

    Raises
    ------
    NoSteadyFlowError
        If the model has no steady flow there.
    """
    flow = solve_steady_for_mass(ChuteProblem(theta_deg, 1.0, model, density=closure, n_elements=n_elements),
                                 mass)
    q = flow.mass_flux
    return FlowObservation(label or f"{theta_deg:g}-{mass:g}", float(theta_deg), float(mass), flow.z, flow.u,
                           flow.height, q, flow.surface_velocity)


def predict_observation(model, observation: FlowObservation, closure, n_elements: int = 200) -> tuple:
    """The model's steady flow for a DEM run (same θ and mass) and its RunFit."""
    problem = ChuteProblem(observation.theta_deg, 1.0, model, density=closure, n_elements=n_elements)
    profile = solve_steady_for_mass(problem, observation.mass)
    return profile, RunFit.of(profile, observation)


def weakening_by_default(stopping: Sequence[StoppingObservation], stopping_weight: float = STOPPING_WEIGHT) -> bool:
    """Whether a fit fits the friction weakening unless told: when it fits stopping heights.

    Without the weakening, h_stop(θ) is F5's A d/√(tan θ − μ_s) scaled by ℓ_b, whose
    dependence on θ a fit of the profiles and h_stop at several inclinations cannot follow;
    without stopping heights the weakening is not determined by the data.
    """
    return _fits_stopping_heights(stopping, stopping_weight)


def _fits_stopping_heights(stopping: Sequence[StoppingObservation], stopping_weight: float) -> bool:
    return stopping_weight > 0 and len(stopping) > 0


def cooperativity_decay_by_default(stopping: Sequence[StoppingObservation],
                                   stopping_weight: float = STOPPING_WEIGHT) -> bool:
    """Whether a fit fits the cooperativity decay β_ξ (F7) unless told: when it fits stopping
    heights.

    Without the decay one cooperativity length per inclination serves the layers near arrest
    and the deep flowing ones, and a fit can follow either the stopping heights or the shape
    of the deep profiles (``docs/validation.md``); without stopping heights the layers near
    arrest do not constrain it.
    """
    return _fits_stopping_heights(stopping, stopping_weight)


def _predicted_run(model, observation: FlowObservation, closure) -> RunFit:
    """The fitted model against a run; a run the model has no steady flow for (a missed
    run of the fit) is reported so, with NaN values, rather than ending the calibration."""
    try:
        return predict_observation(model, observation, closure)[1]
    except (NoSteadyFlowError, RuntimeError) as error:
        nan = math.nan
        return RunFit(observation.label, observation.theta_deg, nan, nan, nan, nan, nan, nan,
                      f"no steady solution: {error}")


def _check_closure(closure):
    if not isinstance(closure, (ConstantVolumeFraction, LinearVolumeFraction)):
        raise ValueError("calibrate_nonlocal: closure must be a ConstantVolumeFraction or "
                         f"LinearVolumeFraction, got {type(closure).__name__}")


#: Start of :func:`calibrate_nonlocal`, inside the bounds (ℓ_b > 0).
FIT_START = NonlocalCoefficients(nonlocal_amplitude=0.9, base_fluidity_length=1.0)


def _friction_names(local) -> tuple[str, str, str]:
    names = getattr(type(local), "friction_coefficients", None)
    if names is None or not dataclasses.is_dataclass(local):
        raise ValueError(f"calibrate_nonlocal: fit_friction needs a local model that names its friction "
                         f"coefficients (friction_coefficients), {type(local).__name__} does not")
    return names


def _with_friction(local, names, values):
    """``local`` with its friction-law coefficients ``names`` set to ``values`` (validated)."""
    coefficients = dataclasses.replace(local.coefficients, **dict(zip(names, (float(v) for v in values))))
    return dataclasses.replace(local, coefficients=coefficients)


def fit_start(stored: dict, local, fit_friction: bool) -> tuple[NonlocalCoefficients, Any]:
    """The start of a fit taken from an earlier one: (initial coefficients, local model).

    Parameters
    ----------
    stored : dict
        A fit as :meth:`NonlocalCalibration.to_dict` writes it (the ``nonlocal`` section of
        ``chute calibrate``'s calibration.json, or the whole dict holding that section).
    local : rheology.Rheology
        The local model the new fit is given.
    fit_friction : bool
        Whether the new fit fits the friction law: then it starts from the stored fit's
        friction coefficients (``local``'s other coefficients are kept), else ``local`` is
        returned as it is.

    Raises
    ------
    ValueError
        If ``stored`` holds no non-local fit, or one around another kind of local model.
    """
    if isinstance(stored, dict) and isinstance(stored.get("nonlocal"), dict):
        stored = stored["nonlocal"]
    if not (isinstance(stored, dict) and isinstance(stored.get("coefficients"), dict)):
        raise ValueError("fit_start: no non-local fit (a dict with 'coefficients', or a 'nonlocal' section "
                         "holding one)")
    initial = NonlocalCoefficients.from_dict(dict(stored["coefficients"]))
    if not fit_friction:
        return initial, local
    if stored.get("local") != local.name:
        raise ValueError(f"fit_start: the fit was made around the {stored.get('local')!r} model, "
                         f"not {local.name!r}")
    names = _friction_names(local)
    stored_local = stored.get("local_coefficients", {})
    missing = [n for n in names if n not in stored_local]
    if missing:
        raise ValueError(f"fit_start: the fit's local_coefficients lack {missing}")
    return initial, _with_friction(local, names, [float(stored_local[n]) for n in names])


def calibrate_nonlocal(observations: Sequence[FlowObservation], local, closure,
                       stopping: Iterable[StoppingObservation] = (), *,
                       initial: NonlocalCoefficients | None = None,
                       fixed_base_fluidity_length: float | None = None,
                       fit_friction: bool = False,
                       fit_weakening: bool = False,
                       fit_cooperativity_decay: bool = False,
                       fit_conduction: bool = False,
                       stopping_weight: float = STOPPING_WEIGHT,
                       surface_velocity_weight: float = SURFACE_VELOCITY_WEIGHT,
                       flow_rate_weight: float = FLOW_RATE_WEIGHT,
                       n_elements: int = CALIBRATION_ELEMENTS) -> NonlocalCalibration:
    """Fit A (and ℓ_b unless fixed; and the local friction law if ``fit_friction``) to the runs
    and stopping heights (module docstring).

    Parameters
    ----------
    observations : sequence of FlowObservation
        Steady DEM runs.
    local : rheology.Rheology
        The local branch: fixed, or the start of its friction coefficients (``fit_friction``).
    closure : ConstantVolumeFraction or LinearVolumeFraction
        Density closure of every solve.
    stopping : iterable of StoppingObservation
    initial : NonlocalCoefficients, optional
        Starting point (default :data:`FIT_START`).
    fixed_base_fluidity_length : float, optional
        Keep ℓ_b at this value (0: Kamrin & Henann's g(0) = 0) and fit A alone.
    fit_friction : bool
        Also fit the three coefficients of the local friction law (``local.friction_coefficients``:
        θ1, θ2, I0 of Eq 41, or θ1*, θ2*, I0* of Eq 40d), starting from ``local``'s; the local
        model's other coefficients (normal stresses) stay as given.
    fit_weakening : bool
        Also fit the friction weakening Δμ, I_w (F6 of ``rheology.fluidity``), starting from
        ``initial``'s, or from :data:`WEAKENING_START` if it has none; the stopping heights
        are then the folds of ``solver.stopping_height``.
    fit_cooperativity_decay : bool
        Also fit the cooperativity decay β_ξ and its yield friction scale μ_ξ (F7), starting
        from ``initial``'s, or from :data:`COOPERATIVITY_START` if it has no decay, with
        ``initial``'s saturation I_ξ; the
        stopping heights are then the folds of ``solver.stopping_height``.
    fit_conduction : bool
        Also fit the conduction strength κ (F8), starting from ``initial``'s, or from
        :data:`CONDUCTION_START` if it has none, with ``initial``'s exponent n; the stopping
        heights are then the folds of ``solver.stopping_height``.
    stopping_weight : float
        Weight of each stopping-height residual against one run's profile residual (>= 0;
        0: the stopping heights are only compared, not fitted).
    surface_velocity_weight, flow_rate_weight : float
        Weights (>= 0) of each run's relative surface-velocity error u_s,model/u_s,DEM − 1 and
        flow-rate error q_model/q_DEM − 1 as residuals beside its profile, whose residuals sum
        to its relative L2 error squared; 0 leaves them out (defaults
        :data:`SURFACE_VELOCITY_WEIGHT`, :data:`FLOW_RATE_WEIGHT`).
    n_elements : int
        P2 elements per solve during the fit.

    Raises
    ------
    ValueError
        Without observations, or with bad arguments.
    """
    observations = list(observations)
    stopping = list(stopping)
    if not observations:
        raise ValueError("calibrate_nonlocal: no DEM runs given")
    check_number("stopping_weight", stopping_weight, low=0.0, owner="calibrate_nonlocal")
    check_number("surface_velocity_weight", surface_velocity_weight, low=0.0, owner="calibrate_nonlocal")
    check_number("flow_rate_weight", flow_rate_weight, low=0.0, owner="calibrate_nonlocal")
    _check_closure(closure)
    friction = _friction_names(local) if fit_friction else ()
    start = FIT_START if initial is None else initial
    probe = NonlocalRheology(local, start)  # validates the local model
    fit_ell = fixed_base_fluidity_length is None
    if not fit_ell:
        probe = probe.with_coefficients(base_fluidity_length=float(fixed_base_fluidity_length))
        start = probe.coefficients
    names = PARAMETERS if fit_ell else PARAMETERS[:1]
    lower, upper = list(BOUNDS[0][:len(names)]), list(BOUNDS[1][:len(names)])
    # optional groups: (fitted?, names, bounds, start where the initial coefficients have the
    # group off, i.e. its first coefficient 0)
    for fitted, group, bounds, group_start in (
            (fit_weakening, WEAKENING_PARAMETERS, WEAKENING_BOUNDS, WEAKENING_START),
            (fit_cooperativity_decay, COOPERATIVITY_PARAMETERS, COOPERATIVITY_BOUNDS, COOPERATIVITY_START),
            (fit_conduction, CONDUCTION_PARAMETERS, CONDUCTION_BOUNDS, CONDUCTION_START)):
        if not fitted:
            continue
        if getattr(start, group[0]) == 0.0:
            start = dataclasses.replace(start, **dict(zip(group, group_start)))
            probe = probe.with_coefficients(**start.to_dict())
        names = names + group
        lower += list(bounds[0])
        upper += list(bounds[1])
    x0 = [getattr(start, n) for n in names]
    if friction:
        # fitted as (θ1, θ2 − θ1, I0): the bounds then keep θ1 < θ2
        t1, t2, i0 = (getattr(local.coefficients, n) for n in friction)
        x0 += [t1, t2 - t1, i0]
        lower += list(FRICTION_BOUNDS[0])
        upper += list(FRICTION_BOUNDS[1])
    x0, lower, upper = np.array(x0), np.array(lower), np.array(upper)
    n_nonlocal = len(names)

    def model_of(x):
        base = local
        if friction:
            t1, gap, i0 = x[n_nonlocal:]
            base = _with_friction(local, friction, (t1, t1 + gap, i0))
        return NonlocalRheology(base, dataclasses.replace(probe.coefficients,
                                                          **dict(zip(names, (float(v) for v in x[:n_nonlocal])))))

    heights = [None] * len(observations)  # the last height of each run: a close start
    # a trial friction law without a steady flow, or (with weakening) a trial whose flowing
    # branch the continuation loses: the run or the stopping height counts as missed (the
    # fitted model's, below, are reported without a steady solution or as NaN)
    folds = fit_weakening or fit_cooperativity_decay or fit_conduction
    missed_errors = (NoSteadyFlowError, RuntimeError) if folds else (NoSteadyFlowError,)

    # the surface velocity's and the flow rate's relative errors, where weighted
    summary_kept = np.array([surface_velocity_weight > 0.0, flow_rate_weight > 0.0])
    summary_weights = np.array([surface_velocity_weight, flow_rate_weight])[summary_kept]

    def residuals(x):
        try:
            model = model_of(x)
        except ValueError:  # a trial friction law that the local model refuses
            model = None
        out = []
        for k, obs in enumerate(observations):
            # a trial friction law without a steady flow at this inclination (or none at all):
            # the run counts as missed entirely, as by a layer at rest
            missed = np.concatenate([np.full(obs.z.size, -1.0 / math.sqrt(obs.z.size)), -summary_weights])
            if model is None:
                out.append(missed)
                continue
            problem = ChuteProblem(obs.theta_deg, 1.0, model, density=closure, n_elements=n_elements)
            try:
                profile = solve_steady_for_mass(problem, obs.mass, height_guess=heights[k])
            except missed_errors:
                out.append(missed)
                continue
            heights[k] = profile.height
            u_model = np.interp(obs.z, profile.z, profile.u, right=profile.u[-1])
            norm = float(np.sqrt(np.mean(obs.u ** 2)))
            out.append((u_model - obs.u) / (norm * math.sqrt(obs.z.size)))
            summary_errors = np.array([profile.surface_velocity / obs.surface_velocity,
                                       profile.mass_flux / obs.flow_rate])[summary_kept] - 1.0
            out.append(summary_weights * summary_errors)
        for s in stopping:
            try:
                relative = 1.0 if model is None else min(stopping_height(model, s.theta_deg) / s.height - 1.0,
                                                         MISSED_STOPPING_HEIGHT)
            except missed_errors:
                relative = MISSED_STOPPING_HEIGHT
            out.append(np.array([stopping_weight * relative]))
        return np.concatenate(out)

    result = least_squares(residuals, np.clip(x0, lower, upper), bounds=(lower, upper),
                           x_scale="jac", diff_step=1e-4)
    model = model_of(result.x)
    m, p = result.fun.size, result.x.size
    variance = 2.0 * result.cost / max(m - p, 1)
    # reported parameters: the fitted ones, with θ2 = θ1 + (θ2 − θ1)
    reported = list(names) + list(friction)
    transform = np.eye(p)
    if friction:
        transform[n_nonlocal + 1, n_nonlocal] = 1.0
    try:
        covariance = transform @ np.linalg.inv(result.jac.T @ result.jac) @ transform.T * variance
        errors = np.sqrt(np.abs(np.diag(covariance)))
    except np.linalg.LinAlgError:
        errors = np.full(p, math.inf)
    error_map = {n: float(e) for n, e in zip(reported, errors)}
    if not fit_ell:
        error_map["base_fluidity_length"] = 0.0
    runs = tuple(_predicted_run(model, obs, closure) for obs in observations)
    stopping_table = tuple((s.theta_deg, s.height, s.half_width, stopping_height_or_nan(model, s.theta_deg))
                           for s in stopping)
    return NonlocalCalibration(model, error_map, runs, stopping_table,
                               float(np.sqrt(np.mean(result.fun ** 2))), local.coefficients.to_dict(), friction)


@dataclass(frozen=True)
class StoppingLaw:
    """Eq 2 of the paper, tan θ_stop(h) = tan θ₁ + (tan θ₂ − tan θ₁)/(h/(A d) + 1), as a fit.

    Attributes
    ----------
    theta1_deg, theta2_deg, A : float
    """

    theta1_deg: float
    theta2_deg: float
    A: float

    def height(self, theta_deg) -> np.ndarray:
        """h_stop(θ) = A d [(tan θ₂ − tan θ)/(tan θ − tan θ₁)]; inf at or below θ₁, 0 at or above θ₂."""
        t = np.tan(np.radians(np.asarray(theta_deg, dtype=float)))
        t1, t2 = math.tan(math.radians(self.theta1_deg)), math.tan(math.radians(self.theta2_deg))
        with np.errstate(divide="ignore", invalid="ignore"):
            h = self.A * (t2 - t) / (t - t1)
        return np.where(t <= t1, math.inf, np.where(t >= t2, 0.0, h))


#: Eq 2 with the paper's values (Sec. II, from Weinhart et al. 2012).
PAPER_STOPPING_LAW = StoppingLaw(17.6, 32.3, 3.84)


def fit_stopping_law(stopping: Sequence[StoppingObservation]) -> StoppingLaw:
    """Eq 2 fitted to DEM stopping heights (weighted by their half-widths; with three
    inclinations it passes through all three).

    Raises
    ------
    ValueError
        With fewer than three inclinations.
    """
    stopping = list(stopping)
    if len({s.theta_deg for s in stopping}) < 3:
        raise ValueError("fit_stopping_law: Eq 2 has three coefficients and needs stopping "
                         f"heights at three or more inclinations, got {len(stopping)}")
    theta = np.array([s.theta_deg for s in stopping])
    height = np.array([s.height for s in stopping])
    weight = np.array([max(s.half_width, 1e-3 * s.height) for s in stopping])

    def residuals(x):
        return (StoppingLaw(*x).height(theta) - height) / weight

    start = np.array([PAPER_STOPPING_LAW.theta1_deg, PAPER_STOPPING_LAW.theta2_deg, PAPER_STOPPING_LAW.A])
    lower = np.array([1.0, float(theta.max()) + 0.1, 1e-3])
    upper = np.array([float(theta.min()) - 0.01, 89.0, 1e3])
    result = least_squares(residuals, np.clip(start, lower, upper), bounds=(lower, upper))
    return StoppingLaw(*(float(v) for v in result.x))


#: Significant digits of the calibrated local coefficients and closure that identify a stored
#: fit. Their standard errors are above 1e-4 relative, and a least-squares fit of the same
#: files on another CPU or library version moves them by far less than 1e-6.
KEY_DIGITS = 6


def _key_digits(value):
    """``value`` with every float rounded to :data:`KEY_DIGITS` significant digits (in dicts
    and lists too)."""
    if isinstance(value, dict):
        return {k: _key_digits(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_key_digits(v) for v in value]
    if isinstance(value, float):
        return float(f"{value:.{KEY_DIGITS}g}")
    return value


def fit_key(observations: Sequence[FlowObservation], local, closure, stopping: Sequence[StoppingObservation],
            stopping_weight: float = STOPPING_WEIGHT, fit_friction: bool = False,
            fit_weakening: bool = False, fit_cooperativity_decay: bool = False,
            fit_conduction: bool = False,
            surface_velocity_weight: float = SURFACE_VELOCITY_WEIGHT,
            flow_rate_weight: float = FLOW_RATE_WEIGHT,
            initial: NonlocalCoefficients | None = None) -> str:
    """A digest of everything :func:`calibrate_nonlocal` depends on (the runs' data, the local
    model, the closure, the stopping heights, what is fitted, a start other than the default),
    to recognise a stored fit of the same problem."""
    import hashlib
    import json

    digest = hashlib.sha256()
    for obs in sorted(observations, key=lambda o: (o.theta_deg, o.mass, o.label)):
        # single precision: sums of the files' data (mass, surface height) are not bit for bit
        # the same on every CPU (numpy's reductions take the widest vector unit there is)
        digest.update(np.asarray([obs.theta_deg, obs.mass, obs.surface_height], dtype="<f4").tobytes())
        digest.update(np.ascontiguousarray(obs.z, dtype="<f4").tobytes())
        digest.update(np.ascontiguousarray(obs.u, dtype="<f4").tobytes())
    digest.update(json.dumps({"local": local.name, "coefficients": _key_digits(local.coefficients.to_dict()),
                              "closure": [type(closure).__name__, _key_digits(asdict(closure))],
                              "stopping": [[s.theta_deg, s.height, s.half_width] for s in stopping],
                              "stopping_weight": float(stopping_weight), "fit_friction": bool(fit_friction),
                              **({"fit_weakening": True} if fit_weakening else {}),
                              **({"fit_cooperativity_decay": list(COOPERATIVITY_PARAMETERS)}
                                 if fit_cooperativity_decay else {}),
                              **({"fit_conduction": list(CONDUCTION_PARAMETERS)} if fit_conduction else {}),
                              **({"surface_velocity_weight": float(surface_velocity_weight)}
                                 if surface_velocity_weight > 0 else {}),
                              **({"flow_rate_weight": float(flow_rate_weight)} if flow_rate_weight > 0 else {}),
                              **({"initial": _key_digits(initial.to_dict())} if initial is not None else {})},
                             sort_keys=True).encode())
    return digest.hexdigest()
