"""The stopping height h_stop(θ) of the DEM: the thinnest layer that keeps flowing.

Protocol (bracketing). At one inclination, layers of N flowing particles — several N, each with
several seeds — start from the seeded rough base and random insertion, moving down-slope with
the flow-rule velocity of the reference runs (:func:`dem_reference.reference.start_velocity_scale`),
and run with the steady-state detector off (``ChuteParams.detect_steady = False``) until they
are **arrested** (kinetic energy per particle below ``ChuteParams.arrest_kinetic_energy``) or
``max_time`` is reached with the layer still moving (**flowing**, steady or not). This is the
thinnest layer that keeps flowing, as in Pouliquen's h_stop (the deposit a flow leaves when it
stops), not the thickest layer that starts from rest (h_start > h_stop).

Thickness. A layer's mass per unit base area is M = N m/(l_x l_y). Its height is
h = M/(ρ_p ν_s), with ν_s the mean volume fraction of the arrested deposits,
ν_s = M/(ρ_p z_s), z_s the deposit's free surface (where the exactly computed slab volume
fraction of its spheres falls to half its plateau, :func:`rheology.calibration.surface_height`;
z = 0 is the top of the base slab). So h of an arrested layer is its deposit height on average,
and every layer, arrested or flowing, is measured on the same scale.

Bracket. Near h_stop the outcome is stochastic: a seed of one N may stop while another keeps
flowing, or a layer stop while a thinner one flows. The bracket spans every such N:
h_low is the thickest N up to which all seeds of every thinner N arrested (the thinnest
arrested layer if there is none), h_high the thinnest N from which on all seeds of every
thicker N flowed (the thickest flowing layer if there is none), and h_stop = (h_low + h_high)/2
with half-width (h_high − h_low)/2. If no N had mixed outcomes and the arrested layers all lie
below the flowing ones, that is the gap between the thickest arrested and the thinnest flowing
layer; otherwise ``overlap = True``.
A bracket needs at least one arrested and one flowing layer.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from rheology.atomic import atomic_write_text

__all__ = [
    "StoppingTask",
    "StoppingOutcome",
    "StoppingHeight",
    "slab_volume_fraction",
    "deposit_surface",
    "run_stopping_task",
    "bracket_stopping_height",
]

#: Grid spacing (d) of the deposit's volume-fraction profile.
DEPOSIT_DZ = 0.05


@dataclass(frozen=True)
class StoppingTask:
    """One layer of a stopping-height bracket and where its files go.

    Parameters
    ----------
    params : ChuteParams
        The layer (``detect_steady`` is forced off; ``max_time`` is how long a layer must keep
        moving to count as flowing).
    name : str
        File stem: ``directory/name/`` holds the checkpoint, result and ``outcome.json``.
    directory : str
    velocity_scale : float or None
        Factor on the μ(I) Bagnold start (:func:`dem_reference.sweep.bagnold_initial_configuration`);
        None starts at rest.
    checkpoint_every : float or None
    progress : bool
    """

    params: Any
    name: str
    directory: str
    velocity_scale: float | None = None
    checkpoint_every: float | None = 50.0
    progress: bool = False

    def __post_init__(self):
        if not self.name or "/" in self.name:
            raise ValueError(f"StoppingTask: name must be non-empty without '/', got {self.name!r}")

    @property
    def work_directory(self) -> Path:
        return Path(self.directory) / self.name


@dataclass(frozen=True)
class StoppingOutcome:
    """What one layer did.

    Attributes
    ----------
    name : str
    theta_deg : float
    n_flow : int
    seed : int
    flowing : bool
        Still moving at ``end_time`` (= max_time); False: arrested at ``end_time``.
    end_time : float
    mass_per_area : float
        M = N m/(l_x l_y).
    deposit_surface : float or None
        z_s of the arrested deposit (d); None for a flowing layer.
    final_mean_velocity : float
        Mean down-slope velocity at the end.
    status, message : str
        The chute run's status and message.
    """

    name: str
    theta_deg: float
    n_flow: int
    seed: int
    flowing: bool
    end_time: float
    mass_per_area: float
    deposit_surface: float | None
    final_mean_velocity: float
    status: str
    message: str

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data) -> "StoppingOutcome":
        return cls(**data)


@dataclass(frozen=True)
class StoppingHeight:
    """h_stop(θ) bracketed by arrested and flowing layers.

    Attributes
    ----------
    theta_deg : float
    height : float
        h_stop (d), the middle of the bracket.
    half_width : float
        Half the bracket (d).
    height_low, height_high : float
        The bracket (d): thickest arrested and thinnest flowing layer, or, if ``overlap``,
        thinnest flowing and thickest arrested.
    overlap : bool
        The outcomes overlap in h (stochastic near h_stop).
    deposit_volume_fraction : float
        ν_s, mean volume fraction of the arrested deposits, used for every h = M/(ρ_p ν_s).
    mass_per_area : float
        M_stop = ρ_p ν_s h_stop.
    outcomes : tuple of StoppingOutcome
    """

    theta_deg: float
    height: float
    half_width: float
    height_low: float
    height_high: float
    overlap: bool
    deposit_volume_fraction: float
    mass_per_area: float
    outcomes: tuple

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["outcomes"] = [o.to_dict() for o in self.outcomes]
        return out

    @classmethod
    def from_dict(cls, data) -> "StoppingHeight":
        data = dict(data)
        data["outcomes"] = tuple(StoppingOutcome.from_dict(o) for o in data["outcomes"])
        return cls(**data)


def slab_volume_fraction(positions, box, diameter: float, z_edges) -> np.ndarray:
    """Exact volume fraction of spheres in horizontal slabs.

    Parameters
    ----------
    positions : ndarray, shape (N, 3)
    box : (float, float)
        Periodic lengths (l_x, l_y); the slab area is l_x l_y.
    diameter : float
    z_edges : ndarray, shape (n + 1,)
        Increasing slab edges.

    Returns
    -------
    ndarray, shape (n,)
        Σ_i vol(sphere_i ∩ slab) / (l_x l_y Δz).
    """
    z = np.asarray(positions, dtype=float)[:, 2]
    edges = np.asarray(z_edges, dtype=float)
    if edges.ndim != 1 or edges.size < 2 or np.any(np.diff(edges) <= 0):
        raise ValueError("z_edges must be a strictly increasing 1-D array of at least 2 edges")
    radius = 0.5 * diameter

    def below(level):  # volume of each sphere below z = level, shape (N, levels)
        s = np.clip(level[None, :] - z[:, None], -radius, radius)
        return math.pi * (radius * radius * (s + radius) - (s * s * s + radius ** 3) / 3.0)

    volume = np.diff(below(edges), axis=1).sum(axis=0)
    return volume / (box[0] * box[1] * np.diff(edges))


def deposit_surface(positions, box, diameter: float = 1.0, dz: float = DEPOSIT_DZ) -> float:
    """Free-surface height z_s of a deposit (see the module docstring), in d."""
    from rheology.calibration import surface_height

    z = np.asarray(positions, dtype=float)[:, 2]
    edges = np.arange(0.0, z.max() + diameter + dz, dz)
    nu = slab_volume_fraction(positions, box, diameter, edges)
    return surface_height(0.5 * (edges[1:] + edges[:-1]), nu)


def run_stopping_task(task: StoppingTask) -> StoppingOutcome:
    """Run one layer to arrest or ``max_time`` (resumable from its work directory).

    Top-level so that process pools can pickle it; the outcome is also written to
    ``work_directory/outcome.json``.
    """
    from .chute import ChuteStatus, run_chute
    from .sweep import bagnold_initial_configuration

    params = dataclasses.replace(task.params, detect_steady=False)
    initial = (None if task.velocity_scale is None
               else bagnold_initial_configuration(params, scale=task.velocity_scale))
    result = run_chute(params, [], output=task.work_directory, checkpoint_every=task.checkpoint_every,
                       resume=True, progress=task.progress, initial=initial)
    # still moving at max_time, whatever the end-of-run drift (a flow far above h_stop can end
    # with a rising kinetic energy, within noise or not): flowing; ``status`` keeps the label
    lx, ly = params.box
    arrested = result.status == ChuteStatus.ARRESTED
    outcome = StoppingOutcome(
        name=task.name, theta_deg=float(params.theta_deg), n_flow=int(params.n_flow),
        seed=int(params.seed), flowing=not arrested, end_time=float(result.time[-1]),
        mass_per_area=params.n_flow * params.contact.mass / (lx * ly),
        deposit_surface=(deposit_surface(result.final_positions, params.box, params.contact.diameter)
                         if arrested else None),
        final_mean_velocity=float(result.mean_velocity_x[-1]),
        status=result.status.value, message=result.message)
    atomic_write_text(task.work_directory / "outcome.json", json.dumps(outcome.to_dict(), indent=2))
    return outcome


def bracket_stopping_height(outcomes: Sequence[StoppingOutcome],
                            particle_density: float = 6.0 / math.pi) -> StoppingHeight:
    """h_stop from the layers of one inclination (module docstring: the bracket).

    Raises
    ------
    ValueError
        If the outcomes are of several inclinations, or there is no arrested or no flowing
        layer to bracket h_stop with.
    """
    outcomes = tuple(outcomes)
    thetas = {o.theta_deg for o in outcomes}
    if len(thetas) != 1:
        raise ValueError(f"bracket_stopping_height: outcomes of one inclination expected, got {sorted(thetas)}")
    arrested = [o for o in outcomes if not o.flowing]
    flowing = [o for o in outcomes if o.flowing]
    theta = thetas.pop()
    if not arrested or not flowing:
        kind = "arrested" if not arrested else "flowing"
        raise ValueError(f"no {kind} layer at theta = {theta:g} deg: h_stop is not bracketed "
                         f"(N tried: {sorted({o.n_flow for o in outcomes})})")
    nu_s = float(np.mean([o.mass_per_area / (particle_density * o.deposit_surface) for o in arrested]))

    def height(o):
        return o.mass_per_area / (particle_density * nu_s)

    by_n: dict[int, list[bool]] = {}
    for o in outcomes:
        by_n.setdefault(o.n_flow, []).append(o.flowing)
    sizes = sorted(by_n)
    # N up to which every seed of every thinner N stopped, and from which on every seed flowed
    all_arrested = [n for k, n in enumerate(sizes) if not any(any(by_n[m]) for m in sizes[:k + 1])]
    all_flowing = [n for k, n in enumerate(sizes) if all(all(by_n[m]) for m in sizes[k:])]
    reference = {o.n_flow: height(o) for o in outcomes}
    low = reference[max(all_arrested)] if all_arrested else min(height(o) for o in arrested)
    high = reference[min(all_flowing)] if all_flowing else max(height(o) for o in flowing)
    overlap = (len(all_arrested) + len(all_flowing) < len(sizes)
               or max(height(o) for o in arrested) > min(height(o) for o in flowing))
    low, high = sorted((low, high))
    h_stop = 0.5 * (low + high)
    return StoppingHeight(theta_deg=float(theta), height=h_stop, half_width=0.5 * (high - low),
                          height_low=low, height_high=high, overlap=overlap,
                          deposit_volume_fraction=nu_s,
                          mass_per_area=particle_density * nu_s * h_stop,
                          outcomes=tuple(sorted(outcomes, key=lambda o: (o.n_flow, o.seed))))
