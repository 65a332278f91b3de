"""Rough base of fixed particles and the random sequential addition (RSA) kernel.

The base (paper Sec. II, Fig. 1) is a thin disordered layer of fixed spheres of the flow's
diameter d, built by *saturated random sequential addition in a slab* (seeded):

1. Candidate centres are drawn uniformly in the slab [0, lx) × [0, ly) × [−t·d, 0]
   (t = ``thickness``) and accepted if their minimum-image distance to every accepted
   centre is at least d (``attempts_per_volume`` candidates per d³ of slab, at least
   ``attempts_per_area`` per d² of base).
2. The remaining holes are filled by offering every node of a fine grid in the slab
   (spacing ``fill_resolution``·d, shuffled) as a further candidate, so the layer is
   saturated: no further sphere of diameter d fits with its centre in the slab.

All distances are minimum-image distances, so there is no overlap across the periodic
boundaries; z = 0 is the top of the slab (the highest possible base centre). With the
default t = 1 a 20 × 10 base has 1.16 ± 0.03 particles per d², a projected area fraction
0.91 and a largest in-plane hole 0.87 d < d (seeds 0–4; ``docs/dem.md`` gives the
command), so a flowing sphere cannot pass through it, while the particle-sized dips
between base spheres (probe-height rms 0.195 d) make the surface rough on the particle
scale so the flow does not slip. ``thickness = 0`` gives a planar
saturated RSA layer (areal fraction 0.53–0.54, just below the 2D RSA jamming limit 0.547
because holes smaller than the fill grid stay empty).

:func:`base_roughness` measures the result: areal density, rms height of the centres, the
mean and rms height at which a probe sphere of diameter d, lowered vertically, first touches
the base (the surface the flow actually feels), and the largest in-plane hole.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from .space import validate_box, wrap

__all__ = [
    "BaseParams",
    "BaseRoughness",
    "make_rough_base",
    "base_roughness",
    "random_sequential_addition",
    "SequentialAdditionGrid",
]


@dataclass(frozen=True)
class BaseParams:
    """Parameters of the rough base (all lengths in units of d).

    Parameters
    ----------
    thickness : float
        Thickness t of the slab that holds the base centres, z ∈ [−t·d, 0]. In [0, 2].
    attempts_per_volume : float
        Random RSA candidates per d³ of slab before the grid fill. > 0.
    attempts_per_area : float
        Lower bound on random candidates per d² of base (for thin slabs). > 0.
    fill_resolution : float
        Spacing of the hole-filling grid. In (0, 0.25].
    """

    thickness: float = 1.0
    attempts_per_volume: float = 50.0
    attempts_per_area: float = 50.0
    fill_resolution: float = 0.05

    def __post_init__(self) -> None:
        if not (isinstance(self.thickness, (int, float)) and 0.0 <= self.thickness <= 2.0):
            raise ValueError(f"base thickness must be in [0, 2] (units of d), got {self.thickness!r}")
        for name in ("attempts_per_volume", "attempts_per_area"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"base {name} must be a finite number > 0, got {value!r}")
        if not (isinstance(self.fill_resolution, (int, float)) and 0.0 < self.fill_resolution <= 0.25):
            raise ValueError(
                f"base fill_resolution must be in (0, 0.25] (units of d), got {self.fill_resolution!r}"
            )


# ---------------------------------------------------------------------------------------
# RSA kernel: a linked-cell grid periodic in x, y and bounded in z.
# ---------------------------------------------------------------------------------------


@njit(cache=True)
def _cell_of(x, y, z, lx, ly, zlo, nx, ny, nz, cx, cy, cz):
    ix = int(math.floor(x / cx)) % nx
    iy = int(math.floor(y / cy)) % ny
    iz = int(math.floor((z - zlo) / cz))
    if iz < 0:
        iz = 0
    elif iz >= nz:
        iz = nz - 1
    return ix, iy, iz


@njit(cache=True)
def _sequential_addition_kernel(
    positions, n_placed, n_target, head, next_, candidates, lx, ly, zlo, nx, ny, nz, cx, cy, cz, min_distance
):
    """Accept candidates in order while they keep ≥ min_distance from every placed centre.

    ``positions`` (capacity, 3) holds the ``n_placed`` centres already in the grid
    (``head`` (nx*ny*nz,), ``next_`` (capacity,) linked cells). Returns the new count and
    the number of candidates consumed. Cell sides are ≥ min_distance, so checking the 27
    neighbouring cells is exhaustive (a repeated cell when nx or ny < 3 only repeats a test).
    """
    d2 = min_distance * min_distance
    used = 0
    for c in range(candidates.shape[0]):
        if n_placed >= n_target:
            break
        used += 1
        x = candidates[c, 0]
        y = candidates[c, 1]
        z = candidates[c, 2]
        ix, iy, iz = _cell_of(x, y, z, lx, ly, zlo, nx, ny, nz, cx, cy, cz)
        ok = True
        for ox in range(-1, 2):
            if not ok:
                break
            jx = (ix + ox) % nx
            for oy in range(-1, 2):
                if not ok:
                    break
                jy = (iy + oy) % ny
                for oz in range(-1, 2):
                    jz = iz + oz
                    if jz < 0 or jz >= nz:
                        continue
                    k = head[(jx * ny + jy) * nz + jz]
                    while k >= 0:
                        dx = x - positions[k, 0]
                        dx -= lx * np.rint(dx / lx)
                        dy = y - positions[k, 1]
                        dy -= ly * np.rint(dy / ly)
                        dz = z - positions[k, 2]
                        if dx * dx + dy * dy + dz * dz < d2:
                            ok = False
                            break
                        k = next_[k]
                    if not ok:
                        break
        if ok:
            positions[n_placed, 0] = x
            positions[n_placed, 1] = y
            positions[n_placed, 2] = z
            cell = (ix * ny + iy) * nz + iz
            next_[n_placed] = head[cell]
            head[cell] = n_placed
            n_placed += 1
    return n_placed, used


class SequentialAdditionGrid:
    """Random sequential addition of non-overlapping spheres in a box periodic in x, y.

    Parameters
    ----------
    box : (float, float)
        (lx, ly), periodic lengths.
    z_range : (float, float)
        (zlo, zhi), the slab that contains every centre (existing and candidate).
    min_distance : float
        Minimum centre distance (d for non-overlapping spheres of diameter d).
    capacity : int
        Maximum number of centres (existing + added).
    """

    def __init__(self, box, z_range, min_distance: float, capacity: int):
        self.lx, self.ly = validate_box(box)
        self.zlo, zhi = float(z_range[0]), float(z_range[1])
        if not zhi >= self.zlo:
            raise ValueError(f"z_range must satisfy zlo <= zhi, got {z_range!r}")
        if not min_distance > 0:
            raise ValueError(f"min_distance must be > 0, got {min_distance!r}")
        self.min_distance = float(min_distance)
        # Cell sides >= min_distance, at least one cell per direction.
        self.nx = max(1, int(self.lx // self.min_distance))
        self.ny = max(1, int(self.ly // self.min_distance))
        self.nz = max(1, int((zhi - self.zlo) // self.min_distance))
        self.cx = self.lx / self.nx
        self.cy = self.ly / self.ny
        self.cz = max((zhi - self.zlo) / self.nz, self.min_distance)
        self.positions = np.zeros((int(capacity), 3))
        self.head = np.full(self.nx * self.ny * self.nz, -1, dtype=np.int64)
        self.next = np.full(int(capacity), -1, dtype=np.int64)
        self.n_placed = 0

    def add(self, candidates: np.ndarray, n_target: int | None = None) -> int:
        """Offer ``candidates`` (K, 3) in order; return how many were consumed."""
        candidates = np.ascontiguousarray(candidates, dtype=np.float64)
        if candidates.ndim != 2 or candidates.shape[1] != 3:
            raise ValueError(f"candidates must have shape (K, 3), got {candidates.shape}")
        capacity = self.positions.shape[0]
        target = capacity if n_target is None else min(int(n_target), capacity)
        self.n_placed, used = _sequential_addition_kernel(
            self.positions, self.n_placed, target, self.head, self.next, candidates,
            self.lx, self.ly, self.zlo, self.nx, self.ny, self.nz, self.cx, self.cy, self.cz,
            self.min_distance,
        )
        return int(used)

    @property
    def placed(self) -> np.ndarray:
        """Copy of the accepted centres, shape (n_placed, 3)."""
        return self.positions[: self.n_placed].copy()


def random_sequential_addition(
    n_target: int,
    box,
    z_range,
    rng: np.random.Generator,
    *,
    existing: np.ndarray | None = None,
    min_distance: float = 1.0,
    max_attempts: int | None = None,
    batch: int = 4096,
) -> np.ndarray:
    """Place ``n_target`` non-overlapping centres uniformly at random in a periodic slab.

    Parameters
    ----------
    n_target : int
        Number of centres to add.
    box : (float, float)
        (lx, ly).
    z_range : (float, float)
        Centres are drawn uniformly in [zlo, zhi] (zlo == zhi gives a planar layer).
    rng : numpy.random.Generator
        Source of the candidates (the only randomness used).
    existing : ndarray, shape (E, 3), optional
        Fixed centres the new ones must also keep ``min_distance`` from (e.g. the base).
    min_distance : float
        Minimum centre distance.
    max_attempts : int, optional
        Give up after this many candidates (default 1000 per requested centre).

    Returns
    -------
    ndarray, shape (n_target, 3)
        The added centres (x, y wrapped into the box), in order of acceptance.

    Raises
    ------
    ValueError
        If fewer than ``n_target`` centres could be placed within ``max_attempts``.
    """
    lx, ly = validate_box(box)
    zlo, zhi = float(z_range[0]), float(z_range[1])
    if int(n_target) != n_target or n_target < 0:
        raise ValueError(f"n_target must be an integer >= 0, got {n_target!r}")
    n_target = int(n_target)
    existing = np.zeros((0, 3)) if existing is None else np.asarray(existing, dtype=np.float64)
    if existing.ndim != 2 or existing.shape[1] != 3:
        raise ValueError(f"existing must have shape (E, 3), got {existing.shape}")
    if max_attempts is None:
        max_attempts = 1000 * max(n_target, 1)
    lo = min(zlo, existing[:, 2].min()) if len(existing) else zlo
    hi = max(zhi, existing[:, 2].max()) if len(existing) else zhi
    grid = SequentialAdditionGrid((lx, ly), (lo, hi), min_distance, len(existing) + n_target)
    if len(existing):
        grid.add(wrap(existing, (lx, ly)))
    n_existing = grid.n_placed
    if n_existing != len(existing):
        raise ValueError("existing centres overlap each other (distance < min_distance)")
    attempts = 0
    while grid.n_placed - n_existing < n_target and attempts < max_attempts:
        k = min(batch, max_attempts - attempts)
        candidates = np.column_stack(
            (rng.uniform(0.0, lx, k), rng.uniform(0.0, ly, k), rng.uniform(zlo, zhi, k))
        )
        attempts += grid.add(candidates)
    placed = grid.n_placed - n_existing
    if placed < n_target:
        raise ValueError(
            f"could not place {n_target} non-overlapping particles of diameter {min_distance} in "
            f"the region {lx:g} x {ly:g} x [{zlo:g}, {zhi:g}]: placed {placed} after "
            f"{attempts} attempts; enlarge the region (lower the insertion volume fraction)"
        )
    return grid.placed[n_existing:]


def make_rough_base(box, rng: np.random.Generator, params: BaseParams = BaseParams(), diameter: float = 1.0) -> np.ndarray:
    """Build the rough base by saturated random sequential addition in a slab.

    Parameters
    ----------
    box : (float, float)
        (lx, ly) in units of d.
    rng : numpy.random.Generator
        Seeded generator (candidates and fill order are drawn from it).
    params : BaseParams
        Slab thickness and saturation parameters.
    diameter : float
        Particle diameter d.

    Returns
    -------
    ndarray, shape (N_b, 3)
        Base centres, x, y in [0, lx) × [0, ly), z in [−thickness·d, 0], pairwise
        (minimum-image) distances ≥ d.
    """
    lx, ly = validate_box(box)
    if not (isinstance(diameter, (int, float)) and diameter > 0):
        raise ValueError(f"diameter must be > 0, got {diameter!r}")
    if not isinstance(params, BaseParams):
        raise ValueError(f"params must be a BaseParams, got {type(params).__name__}")
    t = params.thickness * diameter
    area = lx * ly
    # Centres at mutual distance >= d: at most one per (d³/√2) of slab (+ one planar layer).
    capacity = int(area * (t + diameter) * math.sqrt(2.0) / diameter**3 + area * 2.0 / diameter**2) + 8
    grid = SequentialAdditionGrid((lx, ly), (-t, 0.0), diameter, capacity)
    n_random = int(
        math.ceil(max(params.attempts_per_volume * area * t / diameter**3, params.attempts_per_area * area / diameter**2))
    )
    while n_random > 0:
        k = min(n_random, 1 << 16)
        grid.add(np.column_stack((rng.uniform(0.0, lx, k), rng.uniform(0.0, ly, k), rng.uniform(-t, 0.0, k))))
        n_random -= k
    # Fill the remaining holes: every node of a fine grid in the slab, in random order.
    h = params.fill_resolution * diameter
    nx, ny = int(math.ceil(lx / h)), int(math.ceil(ly / h))
    nz = max(1, int(math.ceil(t / h))) if t > 0 else 1
    gx = (np.arange(nx) + 0.5) * (lx / nx)
    gy = (np.arange(ny) + 0.5) * (ly / ny)
    gz = -(np.arange(nz) + 0.5) * (t / nz) if t > 0 else np.zeros(1)
    # Process the grid in x-blocks (random order, shuffled inside) to bound the memory.
    block = max(1, (1 << 21) // (ny * nz))
    starts = np.arange(0, nx, block)
    for start in starts[rng.permutation(len(starts))]:
        X, Y, Z = np.meshgrid(gx[start : start + block], gy, gz, indexing="ij")
        nodes = np.column_stack((X.ravel(), Y.ravel(), Z.ravel()))
        grid.add(nodes[rng.permutation(len(nodes))])
    return grid.placed


@dataclass(frozen=True)
class BaseRoughness:
    """Measured geometry of a rough base (units of d).

    Attributes
    ----------
    n_base : int
        Number of base particles N_b.
    areal_number_density : float
        N_b / (lx ly) [1/d²].
    areal_fraction : float
        Projected area fraction N_b π d²/4 / (lx ly).
    centre_height_rms : float
        Standard deviation of the base centres' z.
    probe_height_mean : float
        Mean height at which a probe sphere of diameter d, lowered vertically, first
        touches the base (the effective surface level).
    probe_height_rms : float
        Standard deviation of that height over the plane: the roughness the flow feels.
    largest_hole : float
        Largest in-plane distance from any point to its nearest base centre; < d means a
        sphere cannot pass vertically through the layer.
    """

    n_base: int
    areal_number_density: float
    areal_fraction: float
    centre_height_rms: float
    probe_height_mean: float
    probe_height_rms: float
    largest_hole: float


def base_roughness(base_positions: np.ndarray, box, diameter: float = 1.0, resolution: float = 0.05) -> BaseRoughness:
    """Measure the roughness of a base (see :class:`BaseRoughness`).

    Parameters
    ----------
    base_positions : ndarray, shape (N_b, 3)
    box : (float, float)
    diameter : float
        Particle (and probe) diameter d.
    resolution : float
        Spacing of the probe grid, in units of d.
    """
    lx, ly = validate_box(box)
    base = wrap(np.asarray(base_positions, dtype=np.float64), (lx, ly))
    if base.ndim != 2 or base.shape[1] != 3 or len(base) == 0:
        raise ValueError(f"base_positions must have shape (N_b, 3) with N_b >= 1, got {base.shape}")
    h = resolution * diameter
    nx, ny = int(math.ceil(lx / h)), int(math.ceil(ly / h))
    gx = (np.arange(nx) + 0.5) * (lx / nx)
    gy = (np.arange(ny) + 0.5) * (ly / ny)
    nodes = np.column_stack((np.repeat(gx, ny), np.tile(gy, nx)))
    tree_base = cKDTree(base[:, :2], boxsize=(lx, ly))
    nearest, _ = tree_base.query(nodes, k=1)
    tree_nodes = cKDTree(nodes, boxsize=(lx, ly))
    pairs = tree_nodes.sparse_distance_matrix(tree_base, diameter, output_type="ndarray")
    probe = np.full(len(nodes), -np.inf)
    contact_height = base[pairs["j"], 2] + np.sqrt(np.maximum(diameter**2 - pairs["v"] ** 2, 0.0))
    np.maximum.at(probe, pairs["i"], contact_height)
    touched = np.isfinite(probe)
    area = lx * ly
    return BaseRoughness(
        n_base=len(base),
        areal_number_density=len(base) / area,
        areal_fraction=len(base) * math.pi * diameter**2 / 4.0 / area,
        centre_height_rms=float(np.std(base[:, 2])),
        probe_height_mean=float(np.mean(probe[touched])),
        probe_height_rms=float(np.std(probe[touched])),
        largest_hole=float(nearest.max()),
    )
