"""`CoarseGraining`: streaming, time-averaged depth profiles from DEM snapshots (Eq 32).

freud-style: configure once, then ``accumulate`` snapshots (or ``compute`` one), read the
result with ``profiles()``. Implements the ``SnapshotAccumulator`` protocol of
``docs/architecture.md`` (``accumulate``, ``get_state``, ``set_state``).
"""

from __future__ import annotations

import json
import math
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from functools import partial
from typing import Any, Mapping

import numba
import numpy as np

from rheology.base import check_number

from ..snapshot import SnapshotView, read_only
from . import moments as mo
from .fields import profile_fields
from .kernels import SMALL_SEGMENT, get_kernel

__all__ = ["CoarseGrainingParams", "CoarseGraining"]

_MAX_SUBDIVISION = 64


@contextmanager
def _threads(n: int):
    """Run numba parallel regions with ``n`` threads, restoring the previous setting."""
    previous = numba.get_num_threads()
    numba.set_num_threads(n)
    try:
        yield
    finally:
        numba.set_num_threads(previous)


_positive = partial(check_number, low=0.0, low_open=True)


@dataclass(frozen=True)
class CoarseGrainingParams:
    """Configuration of the coarse graining (paper Sec. V: Δz = 0.05, w = 0.05 and 1).

    Parameters
    ----------
    box : tuple of float
        (l_x, l_y) of the periodic box, > 0.
    z_min, z_max : float
        Grid z_min, z_min + dz, ..., up to z_max (z_max − z_min a multiple of dz).
    dz : float
        Grid spacing Δz (paper: 0.05).
    widths : tuple of float
        Coarse-graining widths w (paper: 0.05 and 1); each range c = 2w must be a multiple
        of dz/q for some integer q ≤ 64 (the moment bin size).
    kernel : str
        ``"lucy"`` (Eq 5) or ``"heaviside"``.
    mass, diameter : float
        Particle mass m and diameter d (paper: 1, 1); with ``polydisperse`` the reference
        values (d of the inertial number, the provenance); a snapshot without per-particle
        values then contributes its own ``mass`` and ``diameter`` for every particle.
    theta : float or None
        Inclination in radians (recorded in the provenance only).
    polydisperse : bool
        Per-particle masses and diameters (``Snapshot.masses``, ``Snapshot.diameters``) in
        every field: ρ, j and the kinetic stress with m_i, the volume fraction from each
        sphere's own volume 𝒱_i = π d_i³/6, the fabric with 𝒱_i (Eq 15), T_B with the
        number density, and I = γ̇ d (ρ_s/p)^1/2 with the local solid density ρ_s = ρ/ν.
        False (default): one mass and diameter, snapshots may not carry per-particle values.
    """

    box: tuple[float, float]
    z_min: float
    z_max: float
    dz: float = 0.05
    widths: tuple[float, ...] = (0.05, 1.0)
    kernel: str = "lucy"
    mass: float = 1.0
    diameter: float = 1.0
    theta: float | None = None
    polydisperse: bool = False

    def __post_init__(self):
        try:
            box = tuple(float(v) for v in self.box)
        except (TypeError, ValueError):
            raise ValueError(f"box must be (lx, ly), got {self.box!r}") from None
        if len(box) != 2:
            raise ValueError(f"box must be (lx, ly) with 2 entries, got {self.box!r}")
        box = (_positive("box lx", box[0]), _positive("box ly", box[1]))
        object.__setattr__(self, "box", box)
        for name in ("z_min", "z_max"):
            object.__setattr__(self, name, check_number(name, getattr(self, name)))
        if not self.z_max > self.z_min:
            raise ValueError(f"z_max must exceed z_min, got z_min={self.z_min}, z_max={self.z_max}")
        dz = _positive("dz", self.dz)
        object.__setattr__(self, "dz", dz)
        steps = (self.z_max - self.z_min) / dz
        if abs(steps - round(steps)) > 1e-6:
            raise ValueError(f"z_max - z_min = {self.z_max - self.z_min:g} must be a multiple of "
                             f"dz = {dz:g}")
        widths = np.atleast_1d(np.asarray(self.widths, dtype=float))
        if widths.ndim != 1 or widths.size == 0:
            raise ValueError(f"widths must be a non-empty sequence, got {self.widths!r}")
        widths = tuple(_positive("width w", w) for w in widths)
        if len(set(widths)) != len(widths):
            raise ValueError(f"widths must be distinct, got {widths}")
        object.__setattr__(self, "widths", widths)
        kernel = get_kernel(self.kernel)
        object.__setattr__(self, "kernel", kernel.name)
        object.__setattr__(self, "mass", _positive("mass", self.mass))
        object.__setattr__(self, "diameter", _positive("diameter", self.diameter))
        if self.theta is not None:
            theta = float(self.theta)
            if not (math.isfinite(theta) and abs(theta) < math.pi / 2):
                raise ValueError(f"theta must be in radians, |theta| < pi/2, got {self.theta!r}")
            object.__setattr__(self, "theta", theta)
        if not isinstance(self.polydisperse, (bool, np.bool_)):
            raise ValueError(f"polydisperse must be True or False, got {self.polydisperse!r}")
        object.__setattr__(self, "polydisperse", bool(self.polydisperse))
        self.subdivision  # validates commensurability

    @property
    def subdivision(self) -> int:
        """q: moment bins of size dz/q hold every range c = 2w as an integer number of bins."""
        kernel = get_kernel(self.kernel)
        for q in range(1, _MAX_SUBDIVISION + 1):
            ratios = [kernel.cutoff(w) * q / self.dz for w in self.widths]
            if all(abs(r - round(r)) < 1e-6 * max(r, 1.0) and round(r) >= 1 for r in ratios):
                return q
        raise ValueError(
            f"coarse-graining ranges c = 2w for widths {self.widths} are not commensurate with "
            f"dz = {self.dz:g}: each 2w must be a multiple of dz/q for an integer q <= "
            f"{_MAX_SUBDIVISION} (e.g. w = 0.05, 0.0025, 0.5, 1 with dz = 0.05)")

    @property
    def z(self) -> np.ndarray:
        """Grid heights, shape (n,)."""
        n = int(round((self.z_max - self.z_min) / self.dz)) + 1
        return self.z_min + self.dz * np.arange(n)


# contact-quantity order of the earlier layout: flow stress 0-8, base stress 9-17, fabric 18-23
_OLD_CONTACT_ORDER = np.r_[mo.C_FLOW:mo.C_FLOW + 9, mo.C_BASE:mo.C_BASE + 9,
                           mo.C_FABRIC:mo.C_FABRIC + 6]


def _upgrade_state(state: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Convert a state with ``w_moments`` (nb, 7|8, 37), ``g_moments`` and a full step
    histogram (the earlier layout) to the current one."""
    old_w = np.asarray(state["w_moments"], dtype=float)
    old_g = np.asarray(state["g_moments"], dtype=float)
    if old_w.ndim != 3 or old_w.shape[2] != 37 or old_g.shape[2:] != (24,):
        raise ValueError("coarse-graining state has an unknown layout: w_moments "
                         f"{old_w.shape}, g_moments {old_g.shape}")
    new = {k: v for k, v in state.items() if k not in ("w_moments", "g_moments")}
    contact = np.zeros(old_w.shape[:2] + (24,))
    contact[:, :, _OLD_CONTACT_ORDER] = old_w[:, :, 13:]
    new["w_moments"] = old_w[:, : mo.N_POWERS_W, :13]
    new["s_moments"] = contact[:, : mo.N_POWERS_W]
    d2 = np.zeros_like(np.asarray(state["d2_moments"], dtype=float))
    d2[:, :, _OLD_CONTACT_ORDER] = state["d2_moments"]
    new["d2_moments"] = d2[:, : mo.N_POWERS_W]
    g = np.zeros_like(old_g)
    g[:, :, _OLD_CONTACT_ORDER] = old_g
    new["g_flow_moments"] = g[:, :, : mo.N_FLOW_CHARGES]
    new["g_base_moments"] = g[:, :, mo.N_FLOW_CHARGES:]
    steps = np.zeros_like(np.asarray(state["steps"], dtype=float))
    steps[:, _OLD_CONTACT_ORDER] = state["steps"]
    new["steps"] = steps - g[:, 0, :]  # now only end points below the range (bin 0)
    return new


class CoarseGraining:
    """Laterally and time-averaged coarse graining of flow particles and contacts.

    Parameters
    ----------
    box, z_min, z_max, dz, widths, kernel, mass, diameter, theta, polydisperse
        See :class:`CoarseGrainingParams`.
    descriptors : bool
        Add the objective descriptors of σ, σ^c, σ^k and F (``rheology.tensors``).
    reference_velocity : Profiles, optional
        Velocity profiles V(z) per width (e.g. ``profiles()`` of a first pass over the
        same snapshots). If given, also accumulates the kinetic stress with fluctuations
        against V at the particle positions, v*_i = v_i − V(z_i) (Eq 33),
        ``kinetic_stress_star`` — the paper's "preparation step to obtain V".
    n_threads : int
        numba threads (and moment buffer slots). Default 1: single-threaded kernels; the
        per-snapshot work is small (``docs/performance.md``, "Coarse graining") and
        two-thread parallel regions stall on a loaded machine.

    Notes
    -----
    Cost per snapshot O(N + M), whatever the widths: each particle adds 7-8 powers of its
    position inside a z bin for its own quantities and for the summed charges of its
    contacts (``moments.py``); ``profiles()`` then costs O(n_grid × c/b) per width. Each
    thread slot owns fixed index ranges, so results are reproducible for a given thread
    count. Ratios (velocity, kinetic stress, temperatures, Z, I) are formed from the
    time-averaged linear fields, see ``fields.py`` and ``docs/data-format.md``.

    Examples
    --------
    >>> cg = CoarseGraining(box=(20, 10), z_min=-2, z_max=40)     # doctest: +SKIP
    >>> for snap in snapshots: cg.accumulate(snap)               # doctest: +SKIP
    >>> cg.profiles(provenance={"seed": 1}).write("profiles.h5") # doctest: +SKIP
    """

    #: ``accumulate`` uses the snapshot at once and keeps no reference to its arrays, so
    #: ``run_chute`` may hand it ``DEMSystem.snapshot_view()`` (no copies).
    accepts_snapshot_views = True

    def __init__(self, box, z_min, z_max, dz=0.05, widths=(0.05, 1.0), kernel="lucy",
                 mass=1.0, diameter=1.0, theta=None, descriptors=True, n_threads=1,
                 reference_velocity=None, polydisperse=False):
        self.params = CoarseGrainingParams(box=box, z_min=z_min, z_max=z_max, dz=dz,
                                           widths=widths, kernel=kernel, mass=mass,
                                           diameter=diameter, theta=theta,
                                           polydisperse=polydisperse)
        self.descriptors = bool(descriptors)
        p = self.params
        self._kernel = get_kernel(p.kernel)
        q = p.subdivision
        self._bin_size = p.dz / q
        self._ranges = [int(round(self._kernel.cutoff(w) / self._bin_size)) for w in p.widths]
        k_max = max(self._ranges)
        self._z = p.z
        # grid point 0 is the lower edge of bin k_max + 1, so bin 0 is below every support
        self._grid_bins = (k_max + 1 + q * np.arange(self._z.size)).astype(np.int64)
        self._z_lo = p.z_min - (k_max + 1) * self._bin_size
        self._n_bins = int(self._grid_bins[-1] + k_max)
        self._particle_volume = math.pi * p.diameter**3 / 6  # (fabric, monodisperse)
        # the kernels' scalar arguments after the particle volume: z_lo, 1 / bin size,
        # near-horizontal segment threshold
        self._constants = (self._z_lo, 1.0 / self._bin_size,
                           SMALL_SEGMENT * self._kernel.cutoff(min(p.widths)))
        if n_threads is None:
            n_threads = numba.get_num_threads()
        if (not isinstance(n_threads, (int, np.integer)) or isinstance(n_threads, bool)
                or not 1 <= n_threads <= numba.config.NUMBA_NUM_THREADS):
            raise ValueError(f"n_threads must be an integer in [1, "
                             f"{numba.config.NUMBA_NUM_THREADS}] (NUMBA_NUM_THREADS), "
                             f"got {n_threads!r}")
        self.n_threads = int(n_threads)
        self._slots = self.n_threads
        self._reference = self._reference_profiles(reference_velocity)
        self.reset()

    def _reference_profiles(self, reference) -> list[tuple[np.ndarray, np.ndarray]] | None:
        """(z, V) per width, finite points only, from a ``Profiles``; None if not given."""
        if reference is None:
            return None
        out = []
        for w in self.params.widths:
            try:
                profile = reference.width(w)
                z = np.asarray(profile["z"], dtype=float)
                velocity = np.asarray(profile["velocity"], dtype=float)
            except (AttributeError, KeyError) as exc:
                raise ValueError(f"reference_velocity must be Profiles with a velocity profile "
                                 f"for every width {self.params.widths}: {exc}") from None
            finite = np.isfinite(velocity).all(axis=1)
            if finite.sum() < 2:
                raise ValueError(f"reference_velocity for w = {w} has fewer than 2 finite "
                                 "points")
            out.append((z[finite], velocity[finite]))
        return out

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Discard all accumulated snapshots."""
        shape = (self._slots, self._n_bins)
        self._w = np.zeros(shape + (mo.N_POWERS_W, mo.N_PARTICLE_QUANTITIES))
        self._s = np.zeros(shape + (mo.N_POWERS_W, mo.N_CONTACT_QUANTITIES))
        self._d2 = np.zeros(shape + (mo.N_POWERS_W, mo.N_CONTACT_QUANTITIES))
        self._g_flow = np.zeros(shape + (mo.N_POWERS, mo.N_FLOW_CHARGES))
        self._g_base = np.zeros(shape + (mo.N_POWERS, mo.N_CONTACT_QUANTITIES
                                         - mo.N_FLOW_CHARGES))
        self._steps = np.zeros((self._slots, self._n_bins, mo.N_CONTACT_QUANTITIES))
        self._charges = np.zeros((self._slots, 0, mo.N_FLOW_CHARGES))  # per-particle scratch
        n_star = 0 if self._reference is None else len(self.params.widths)
        self._star = np.zeros((n_star, self._n_bins, mo.N_POWERS_W, 6))
        # polydisperse: volume and count moments (None keeps the monodisperse kernels)
        self._v = (np.zeros(shape + (mo.N_POWERS_W, mo.N_VOLUME_QUANTITIES))
                   if self.params.polydisperse else None)
        self._size_range = [math.inf, -math.inf, math.inf, -math.inf]  # d min/max, m min/max
        self._n_snapshots = 0
        self._time_first = math.nan
        self._time_last = math.nan
        self._n_particles = 0
        # accumulations summed by add_state (0 empty, 1 one run's snapshots) and, when
        # more than one, the summed length of their windows
        self._n_accumulations = 0
        self._time_span = 0.0

    @property
    def n_snapshots(self) -> int:
        """Number of snapshots accumulated so far."""
        return self._n_snapshots

    @property
    def n_accumulations(self) -> int:
        """Number of separate accumulations summed here (``add_state``; 1 for one run)."""
        return self._n_accumulations

    @property
    def z(self) -> np.ndarray:
        """Grid heights, shape (n,)."""
        return self._z.copy()

    def _config(self) -> str:
        config = asdict(self.params)
        if not config["polydisperse"]:  # (absent: older checkpoints stay valid)
            del config["polydisperse"]
        if self._reference is not None:  # (absent otherwise: older checkpoints stay valid)
            config["reference_velocity"] = [np.concatenate([z, v.ravel()]).tolist()
                                            for z, v in self._reference]
        return json.dumps(config, sort_keys=True)

    def _slot_buffers(self):
        buffers = (("w_moments", self._w), ("s_moments", self._s), ("d2_moments", self._d2),
                   ("g_flow_moments", self._g_flow), ("g_base_moments", self._g_base),
                   ("steps", self._steps))
        return buffers + ((("v_moments", self._v),) if self._v is not None else ())

    def get_state(self) -> dict[str, np.ndarray]:
        """Accumulated sums as a dict of arrays (for checkpoints; see ``set_state``).

        With several threads also each thread's own sums (``<name>_per_thread``): restored
        into an accumulator with as many threads, the continued run adds every later term
        to the same partial sums as the unbroken run, so its results are bit-identical.
        """
        per_thread = {}
        if self._slots > 1:
            per_thread = {f"{key}_per_thread": buffer.copy() for key, buffer in self._slot_buffers()}
        return {
            # bytes as uint8: every checkpoint writer (HDF5, npz) stores numeric arrays
            "config": np.frombuffer(self._config().encode(), dtype=np.uint8).copy(),
            "w_moments": self._w.sum(axis=0),
            "s_moments": self._s.sum(axis=0),
            "d2_moments": self._d2.sum(axis=0),
            "g_flow_moments": self._g_flow.sum(axis=0),
            "g_base_moments": self._g_base.sum(axis=0),
            "steps": self._steps.sum(axis=0),
            **({"v_moments": self._v.sum(axis=0), "size_range": np.array(self._size_range)}
               if self._v is not None else {}),
            "n_snapshots": np.array(self._n_snapshots, dtype=np.int64),
            "time_first": np.array(self._time_first),
            "time_last": np.array(self._time_last),
            "n_particles": np.array(self._n_particles, dtype=np.int64),
            "n_accumulations": np.array(self._n_accumulations, dtype=np.int64),
            "time_span": np.array(self._time_span),
            **({"star_moments": self._star.copy()} if self._reference is not None else {}),
            **per_thread,
        }

    def set_state(self, state: Mapping[str, np.ndarray]) -> None:
        """Restore sums from ``get_state`` of an accumulator with the same configuration.

        States of the earlier single-``g_moments`` layout (development versions of
        2026-12-13, kept in some checkpoints) are converted (``_upgrade_state``).
        """
        if "g_moments" in state and "g_flow_moments" not in state:
            state = _upgrade_state(state)
        required = ("config", "w_moments", "s_moments", "d2_moments", "g_flow_moments",
                    "g_base_moments", "steps", "n_snapshots", "time_first", "time_last",
                    "n_particles") + (("v_moments", "size_range") if self._v is not None
                                      else ())
        missing = [k for k in required if k not in state]
        if missing:
            raise ValueError(f"coarse-graining state is missing {missing}")
        raw = np.asarray(state["config"])
        config = (raw.astype(np.uint8).tobytes().decode() if raw.dtype.kind in "ui"
                  else str(raw[()]))
        if config != self._config():
            raise ValueError("coarse-graining state was saved with a different configuration: "
                             f"{config} != {self._config()}")
        arrays = {}
        for key, reference in self._slot_buffers():
            value = np.asarray(state[key], dtype=float)
            if value.shape != reference.shape[1:]:
                raise ValueError(f"coarse-graining state {key!r} has shape {value.shape}, "
                                 f"expected {reference.shape[1:]}")
            arrays[key] = value
        exact = all(np.shape(state.get(f"{key}_per_thread", ())) == reference.shape
                    for key, reference in self._slot_buffers())
        self.reset()
        for key, target in self._slot_buffers():
            if exact and self._slots > 1:  # the same threads' partial sums: bit-identical continuation
                target[...] = np.asarray(state[f"{key}_per_thread"], dtype=float)
            else:  # (from another number of threads: the same sums, continued in other groupings)
                target[0] = arrays[key]
        self._n_snapshots = int(state["n_snapshots"])
        self._time_first = float(state["time_first"])
        self._time_last = float(state["time_last"])
        self._n_particles = int(state["n_particles"])
        # (absent from states written before add_state existed: one accumulation)
        self._n_accumulations = int(state.get("n_accumulations", min(self._n_snapshots, 1)))
        self._time_span = float(state.get("time_span", 0.0))
        if self._v is not None:
            self._size_range = [float(v) for v in np.asarray(state["size_range"])]
        if self._reference is not None:
            star = np.asarray(state.get("star_moments", np.zeros(0)), dtype=float)
            if star.shape != self._star.shape:
                raise ValueError(f"coarse-graining state 'star_moments' has shape {star.shape}, "
                                 f"expected {self._star.shape}")
            self._star[...] = star

    # ------------------------------------------------------------ accumulation
    def _check(self, snapshot):
        if isinstance(snapshot, SnapshotView):
            # a DEMSystem's view: contiguous arrays of the right dtypes and shapes, and the
            # system's invariants hold — no conversions, no O(N + M) pass (per-snapshot cost)
            self._check_frame(snapshot)
            contacts = snapshot.contacts
            return (read_only(snapshot.positions[:, 2].copy()), snapshot.velocities, contacts.i, contacts.j,
                    contacts.is_base, contacts.force, contacts.branch)
        try:
            positions = np.asarray(snapshot.positions, dtype=float)
            velocities = np.asarray(snapshot.velocities, dtype=float)
            contacts = snapshot.contacts
            ci = np.asarray(contacts.i)
            cj = np.asarray(contacts.j)
            is_base = np.asarray(contacts.is_base, dtype=bool)
            force = np.asarray(contacts.force, dtype=float)
            branch = np.asarray(contacts.branch, dtype=float)
        except AttributeError as exc:
            raise TypeError(f"accumulate expects a dem_reference Snapshot (positions, "
                            f"velocities, contacts.i/is_base/force/branch): {exc}") from None
        n = positions.shape[0] if positions.ndim == 2 else -1
        if positions.ndim != 2 or positions.shape[1] != 3:
            raise ValueError(f"snapshot positions must have shape (N, 3), got {positions.shape}")
        if velocities.shape != positions.shape:
            raise ValueError(f"snapshot velocities must have shape {positions.shape}, got "
                             f"{velocities.shape}")
        m = ci.shape[0] if ci.ndim == 1 else -1
        if (ci.ndim != 1 or cj.shape != (m,) or is_base.shape != (m,) or force.shape != (m, 3)
                or branch.shape != (m, 3)):
            raise ValueError(f"snapshot contacts need i, j, is_base of shape (M,) and force, "
                             f"branch of shape (M, 3); got {ci.shape}, {cj.shape}, "
                             f"{is_base.shape}, {force.shape}, {branch.shape}")
        ci = np.ascontiguousarray(ci, dtype=np.int64)
        cj = np.ascontiguousarray(cj, dtype=np.int64)
        positions, velocities, force, branch = (np.ascontiguousarray(a) for a in
                                                (positions, velocities, force, branch))
        is_base = np.ascontiguousarray(is_base)
        # (in the read-only form of a DEMSystem's view: one compilation of each kernel)
        positions, velocities, ci, cj, is_base, force, branch = (
            read_only(a) for a in (positions, velocities, ci, cj, is_base, force, branch))
        code, index = mo.check_snapshot(positions, velocities, ci, cj, is_base, force, branch,
                                        1e-9 * max(1.0, abs(self.params.z_min), abs(self.params.z_max)))
        if code:
            raise ValueError({
                1: "snapshot positions/velocities contain NaN or inf (particle {index})",
                2: "snapshot contact forces/branch vectors contain NaN or inf (contact {index})",
                3: f"contacts.i must index flow particles 0..{n - 1} (contact {{index}})",
                4: f"contacts.j of flow-flow contacts must index flow particles 0..{n - 1} "
                   "(contact {index})",
                5: "contacts.branch z must equal z_i - z_j for flow-flow contacts "
                   "(branch = r_i - r_j; contact {index})",
            }[code].format(index=index))
        self._check_frame(snapshot)
        return (read_only(positions[:, 2].copy()), velocities, ci, cj, is_base, force, branch)

    def _check_frame(self, snapshot) -> None:
        """The snapshot's box, particle mass and diameter are the coarse graining's (only the
        box for a polydisperse coarse graining)."""
        p = self.params
        box = getattr(snapshot, "box", p.box)
        if box == p.box and (p.polydisperse or (
                getattr(snapshot, "mass", p.mass) == p.mass
                and getattr(snapshot, "diameter", p.diameter) == p.diameter)):
            return  # the common case, exactly equal
        box = tuple(float(v) for v in box)
        if len(box) != 2 or not all(math.isclose(a, b, rel_tol=1e-12)
                                    for a, b in zip(box, p.box)):
            raise ValueError(f"snapshot box {box} differs from the coarse-graining box {p.box}")
        if p.polydisperse:
            return
        for name in ("mass", "diameter"):
            value = float(getattr(snapshot, name, getattr(p, name)))
            if not math.isclose(value, getattr(p, name), rel_tol=1e-12):
                raise ValueError(f"snapshot {name} {value} differs from the coarse-graining "
                                 f"{name} {getattr(p, name)}")

    def _sizes(self, snapshot, n: int):
        """(mass, particle volume) arguments of the kernels: the scalars of a monodisperse
        coarse graining; per-particle arrays (N,) of a polydisperse one."""
        p = self.params
        masses = getattr(snapshot, "masses", None)
        diameters = getattr(snapshot, "diameters", None)
        if not p.polydisperse:
            if masses is not None or diameters is not None:
                raise ValueError("the snapshot has per-particle masses or diameters: use "
                                 "CoarseGraining(..., polydisperse=True)")
            return p.mass, self._particle_volume
        sizes = []
        for name, values, scalar in (("masses", masses, "mass"),
                                     ("diameters", diameters, "diameter")):
            if values is None:
                value = _positive(f"snapshot {scalar}", getattr(snapshot, scalar, getattr(p, scalar)))
                values = np.full(n, value)
            values = np.ascontiguousarray(values, dtype=float)
            if values.shape != (n,):
                raise ValueError(f"snapshot {name} must have shape ({n},), got {values.shape}")
            lowest = float(values.min(initial=math.inf))
            if not (lowest > 0 and np.isfinite(values).all()):
                raise ValueError(f"snapshot {name} must be positive and finite")
            sizes.append(values)
        masses, diameters = sizes
        r = self._size_range
        r[:] = (min(r[0], float(diameters.min(initial=r[0]))),
                max(r[1], float(diameters.max(initial=r[1]))),
                min(r[2], float(masses.min(initial=r[2]))), max(r[3], float(masses.max(initial=r[3]))))
        return read_only(masses), read_only(math.pi / 6 * diameters**3)

    def accumulate(self, snapshot) -> None:
        """Add one snapshot to the time average (Eq 32), for all widths at once.

        Parameters
        ----------
        snapshot : dem_reference.snapshot.Snapshot
            Flow particles and their contacts (each physical contact once; forces on the
            flow particle ``i``).
        """
        if self._n_accumulations > 1:
            raise ValueError("this coarse graining holds several accumulations summed by add_state; "
                             "accumulate each in its own CoarseGraining and add its state")
        z, velocity, ci, cj, is_base, force, branch = self._check(snapshot)
        mass, volume = self._sizes(snapshot, z.size)
        if self._charges.shape[1] != z.size:
            self._charges = np.zeros((self._slots, z.size, mo.N_FLOW_CHARGES))
        args = (z, velocity, mass, ci, cj, is_base, force, branch, volume, *self._constants,
                self._charges, self._w, self._s, self._d2, self._g_flow, self._g_base, self._steps,
                self._v)
        if self.n_threads == 1:
            mo.accumulate_snapshot_serial(*args)
        else:
            # (written out, not ``_threads``: a context manager and two thread-count calls per
            # snapshot are a measurable part of the accumulation, and numba's thread count
            # usually is already this one)
            previous = numba.get_num_threads()
            if previous != self.n_threads:
                numba.set_num_threads(self.n_threads)
            try:
                mo.accumulate_snapshot(*args)
            finally:
                if previous != self.n_threads:
                    numba.set_num_threads(previous)
        if self._reference is not None:
            for k, (z_ref, v_ref) in enumerate(self._reference):
                fluctuation = velocity - np.column_stack(
                    [np.interp(z, z_ref, v_ref[:, a]) for a in range(3)])
                mo.accumulate_fluctuations(z, fluctuation, mass, self._z_lo,
                                           1.0 / self._bin_size, self._star[k])
        time = float(getattr(snapshot, "time", math.nan))
        if self._n_snapshots == 0:
            self._time_first = time
            self._n_accumulations = 1
        self._time_last = time
        self._n_snapshots += 1
        self._n_particles = z.size

    def add_state(self, state: Mapping[str, np.ndarray]) -> None:
        """Add another accumulation: ``get_state()`` of a coarse graining with the same
        configuration, fed other snapshots.

        The sums are additive (Eq 32 averages linear fields; every ratio — velocity, kinetic
        stress, temperatures, Z, I — is formed from the summed linear fields), so afterwards
        the profiles are those of one accumulation over the snapshots of both: e.g. the
        ensemble average over realizations of the same flow (other bases and insertions).
        The velocity is then the mean over all snapshots, and the kinetic stress, formed
        against it, also holds the spread of the accumulations' mean velocities, as a time
        average holds the slow wandering of one run's mean velocity.

        Parameters
        ----------
        state : mapping
            From ``get_state`` (of a live accumulator or a checkpoint); at least one snapshot,
            the same number of flow particles as this accumulation (if it has any).

        Raises
        ------
        ValueError
            For another configuration (grid, widths, kernel, ...), an empty state, or another
            particle number. The accumulation continues only through further ``add_state``.
        """
        other = CoarseGraining(**asdict(self.params), descriptors=self.descriptors, n_threads=1)
        other._reference = self._reference
        other.reset()
        other.set_state(state)  # checks the configuration and the shapes
        if other._n_snapshots == 0:
            raise ValueError("add_state: the state holds no snapshot")
        if self._n_snapshots == 0:
            self.set_state(state)
            return
        if other._n_particles != self._n_particles:
            raise ValueError(f"add_state: the state has {other._n_particles} flow particles, "
                             f"this accumulation {self._n_particles}")
        spans = [a._time_span if a._n_accumulations > 1 else a._time_last - a._time_first
                 for a in (self, other)]
        for (_, target), (_, source) in zip(self._slot_buffers(), other._slot_buffers()):
            target[0] += source[0]
        if self._reference is not None:
            self._star += other._star
        if self._v is not None:
            mine, theirs = self._size_range, other._size_range
            self._size_range = [min(mine[0], theirs[0]), max(mine[1], theirs[1]),
                                min(mine[2], theirs[2]), max(mine[3], theirs[3])]
        self._time_first = min(self._time_first, other._time_first)
        self._time_last = max(self._time_last, other._time_last)
        self._n_snapshots += other._n_snapshots
        self._n_accumulations += other._n_accumulations
        self._time_span = spans[0] + spans[1]

    # ---------------------------------------------------------------- results
    def fields(self, width: float) -> dict[str, np.ndarray]:
        """All profile fields of one accumulated width (see ``fields.profile_fields``)."""
        if self._n_snapshots == 0:
            raise ValueError("no snapshot accumulated yet: call accumulate(snapshot) first")
        matches = [k for k, w in enumerate(self.params.widths)
                   if abs(w - width) <= 1e-12 * max(w, 1.0)]
        if not matches:
            raise ValueError(f"width {width!r} was not configured; widths: {self.params.widths}")
        p = self.params
        w = p.widths[matches[0]]
        star = None if self._reference is None else self._star[matches[0]]
        with _threads(self.n_threads):
            return profile_fields(
                kernel=self._kernel, width=w, bin_size=self._bin_size,
                grid_bins=self._grid_bins, z=self._z, w_moments=self._w.sum(axis=0),
                s_moments=self._s.sum(axis=0), d2_moments=self._d2.sum(axis=0),
                g_moments=np.concatenate([self._g_flow.sum(axis=0), self._g_base.sum(axis=0)],
                                         axis=2),
                steps=self._steps.sum(axis=0), area=p.box[0] * p.box[1],
                n_snapshots=self._n_snapshots, mass=p.mass, diameter=p.diameter,
                descriptors=self.descriptors, parallel=self.n_threads > 1, star_moments=star,
                volume_moments=None if self._v is None else self._v.sum(axis=0))

    def provenance(self) -> dict[str, Any]:
        """What the profiles were computed from (root attributes of the profiles file)."""
        p = self.params
        merged = self._n_accumulations > 1
        window = self._time_span if merged else self._time_last - self._time_first
        gaps = self._n_snapshots - max(self._n_accumulations, 1)
        interval = window / gaps if gaps > 0 else math.nan
        out = {
            "coarse_graining_kernel": p.kernel,
            "coarse_graining_widths": np.asarray(p.widths),
            "dz": p.dz,
            "z_range": np.array([p.z_min, p.z_max]),
            "box": np.asarray(p.box),
            "particle_mass": p.mass,
            "particle_diameter": p.diameter,
            "N": self._n_particles,
            "n_snapshots": self._n_snapshots,
            "time_first": self._time_first,
            "time_last": self._time_last,
            "snapshot_interval": interval,
            "averaging_window": window,
            "kinetic_stress_definition": "<sum m v v W1>/A - <j><j>/<rho> (mean V at z)",
        }
        if merged:
            out["n_accumulations"] = self._n_accumulations
        if p.theta is not None:
            out["theta"] = p.theta
            out["theta_deg"] = math.degrees(p.theta)
        if p.polydisperse:
            out["polydisperse"] = True
            out["diameter_range"] = np.array(self._size_range[:2])
            out["mass_range"] = np.array(self._size_range[2:])
        return out

    def profiles(self, provenance: Mapping[str, Any] | None = None):
        """The accumulated profiles as ``rheology.profiles.Profiles`` (one set per width).

        Parameters
        ----------
        provenance : mapping, optional
            Extra root attributes (seed, θ, package version, ...); override the defaults.
        """
        from rheology.profiles import Profiles, ProfileSet

        sets = [ProfileSet(self.fields(w), width=w) for w in self.params.widths]
        return Profiles(sets, provenance={**self.provenance(), **dict(provenance or {})},
                        source="dem-coarse-graining")

    def compute(self, snapshot, provenance: Mapping[str, Any] | None = None):
        """Profiles of a single snapshot (does not touch this object's accumulated state)."""
        single = CoarseGraining(**asdict(self.params), descriptors=self.descriptors,
                                n_threads=self.n_threads)
        single._reference = self._reference
        single.reset()
        single.accumulate(snapshot)
        return single.profiles(provenance)
