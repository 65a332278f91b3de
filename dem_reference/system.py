"""`DEMSystem`: flowing spheres on fixed base particles, periodic in x, y, open in z.

The whole step loop (integration, neighbour-list rebuilds, forces, blow-up guard) runs
inside one numba function per :meth:`DEMSystem.run` call: the serial reference driver
:func:`dem_reference.kernels.run_steps` (one thread; its module docstring describes the
step), or with several threads the threaded layer :mod:`dem_reference.threaded`, which runs
the same kernels on the same work chunks with the same bits. The contact law is a
parameter: any law of :mod:`dem_reference.laws` (the paper's linear spring–dashpot law by
default, :class:`~dem_reference.params.ContactParams`).

With several threads the particles are also renumbered by height every
``renumber_interval`` steps (default 5000, at step counts that are multiples of it, so a run
split by a checkpoint renumbers at the same steps as the unbroken run), and the chunk bounds
are set to equal estimated force cost (list entries + 5 × touching pairs). A chunk is then
a horizontal slab whose contact partners are mostly its own particles. In the caller's
(random) order each thread read, every step, positions and velocities that the other core
had just written, and two threads ran no faster than one (measured with
``benchmarks/dem_vs_lammps.py --renumber-interval 0``).
The renumbering is internal: public arrays and :meth:`DEMSystem.snapshot` use the caller's
order; with one thread it is off by default, so single-thread results do not depend on it.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from . import kernels, threaded
from .contact import N_SCRATCH_ROWS
from .kernels import BLOCK, STATUS_OK, STATUS_OVERLAP
from .params import ContactParams
from .partition import build_neighbour_list, check_box_for_cutoff, row_index
from .snapshot import Contacts, Snapshot, SnapshotView, read_only
from .space import as_particle_array, validate_box, wrap
from .state import ContactTable, Law, NeighbourLists, PairList, Particles, Selection, StepSettings

__all__ = ["DEMSystem", "SimulationBlowUpError", "DRIVERS", "default_thread_count"]

# Overlap (in diameters) above which a run is stopped as blown up.
DEFAULT_OVERLAP_LIMIT = 0.1
# With n_threads=None, systems smaller than this run on one thread.
AUTO_PARALLEL_MIN_PARTICLES = 1500
# With several threads, particles are renumbered by height every this many steps (see
# ``DEMSystem``, ``renumber_interval``): each thread's chunk is then a slab of the flow whose
# partners are mostly its own, instead of cache lines that the other core writes every step.
DEFAULT_RENUMBER_INTERVAL = 5000
# Cost of a touching pair relative to a list entry (every entry passes the selection), used
# to split the particles into work chunks of equal cost; measured: the two chunks of the
# developed N = 2000 and 6000 benchmark chutes take equal times (±3 %) for 5 (±15 % for 10).
CONTACT_COST_IN_LIST_ENTRIES = 5.0
#: The drivers a run can use: the serial reference (the chunks one after another on one
#: thread), and the threaded layer's two (:mod:`dem_reference.threaded`).
DRIVERS = ("serial", "regions", "persistent")
# The members every contact law's parameters have (dem_reference.laws).
_LAW_MEMBERS = ("pair_parameters", "collision_time", "default_time_step", "mass", "diameter", "moment_of_inertia")
_NO_STARTS = np.empty((0, 2), dtype=np.int64)


class SimulationBlowUpError(RuntimeError):
    """The simulation became unphysical (huge overlap or non-finite velocity)."""


def default_thread_count(n_particles: int) -> int:
    """Threads a ``DEMSystem`` of ``n_particles`` flowing particles uses when not told: one
    below ``AUTO_PARALLEL_MIN_PARTICLES``, else numba's current thread count.

    Below ~1500 particles a second thread gains least (docs/performance.md, "DEM engine":
    the one- and two-thread rates by N); a second run uses the other core better.
    """
    return 1 if n_particles < AUTO_PARALLEL_MIN_PARTICLES else numba.get_num_threads()


_LIST_KEYS = ("ff_off", "ff_i", "ff_j", "ff_shift", "ff_hist", "ff_last",
              "fb_off", "fb_i", "fb_j", "fb_shift", "fb_hist", "fb_last")
_LIST_DTYPES = {"off": np.int64, "i": np.int64, "j": np.int64, "shift": np.float64, "hist": np.float64,
                "last": np.int64}


def _lists_from(arrays: dict, ref: np.ndarray) -> NeighbourLists:
    """NeighbourLists from arrays keyed as in ``get_state`` (``ff_off`` ...)."""
    return NeighbourLists(*(PairList(*(arrays[f"{kind}_{k}"] for k in PairList._fields)) for kind in ("ff", "fb")),
                          ref)


class DEMSystem:
    """Flowing spheres over a rough base of fixed spheres (paper Sec. II).

    Periodic in x and y with lengths ``box``, open in z. Contact law: ``params``
    (:mod:`dem_reference.laws`); time integration: :mod:`dem_reference.integrate`.

    Parameters
    ----------
    positions : (N, 3) array
        Flowing-particle centres.
    base_positions : (Nb, 3) array
        Fixed base-particle centres (same diameter); may be empty, shape (0, 3).
    box : (lx, ly)
        Periodic lengths; each must exceed d + skin.
    gravity : (3,) array
        Acceleration, e.g. (sin θ, 0, −cos θ).
    params : ContactParams, HertzMindlinParams or another law's parameters
        Contact law, particle mass and diameter (default: the paper's linear law).
    time_step : float, optional
        Δt; default ``params.default_time_step()`` (t_c/50 for the paper's law).
    velocities, angular_velocities : (N, 3) array, optional
        Initial values (default zero).
    skin : float
        Verlet skin; the list is rebuilt when a particle has moved more than skin/2.
    n_threads : int, optional
        Work chunks, and the threads that run them. Default: 1 below 1500 flowing particles,
        else ``numba.get_num_threads()``. Results are bit-for-bit deterministic for a given
        value (and differ in the last bits between values).
    overlap_limit : float
        Stop with :class:`SimulationBlowUpError` when an overlap exceeds this many diameters.
    renumber_interval : int, optional
        Every this many steps (at step counts that are multiples of it) the particles are
        renumbered internally by height, so that each thread's fixed chunk of the work is a
        slab of the flow (two threads then share few cache lines: without it two threads
        were no faster than one). 0 disables it. Default: ``DEFAULT_RENUMBER_INTERVAL`` (5000)
        with several threads, 0 with one (so single-thread results do not depend on it).
        Every public array and :meth:`snapshot` stay in the caller's particle order.
    driver : {"serial", "regions", "persistent"}, optional
        How the chunks run (``DRIVERS``): ``"serial"`` one after another on one thread (the
        reference path, :mod:`dem_reference.kernels`), ``"regions"`` on ``n_threads`` threads
        with two parallel regions per step, ``"persistent"`` on ``n_threads`` threads in one
        parallel region per list rebuild (:mod:`dem_reference.threaded`). All three give the
        same bits for the same ``n_threads``. Default: ``"serial"`` with one thread, else
        ``"persistent"``, which falls back to ``"regions"`` (see :attr:`driver`) if its
        threads cannot run at the same time.

    Notes
    -----
    ``positions`` may lie outside the box by up to skin/2 between list rebuilds (they are
    wrapped at each rebuild); :meth:`snapshot` always returns wrapped positions.
    """

    def __init__(self, positions, base_positions, box, gravity, params: ContactParams | None = None,
                 time_step: float | None = None, velocities=None, angular_velocities=None, skin: float = 0.2,
                 n_threads: int | None = None, overlap_limit: float = DEFAULT_OVERLAP_LIMIT,
                 renumber_interval: int | None = None, driver: str | None = None):
        params = ContactParams() if params is None else params
        missing = [name for name in _LAW_MEMBERS if not hasattr(params, name)]
        if missing:
            raise ValueError(f"params must be a contact law's parameters (ContactParams, HertzMindlinParams, ...), "
                             f"got {type(params).__name__} without {', '.join(missing)}")
        self.params = params
        self.box = validate_box(box)
        x = as_particle_array("positions", positions)
        n = x.shape[0]
        if n == 0:
            raise ValueError("positions must contain at least one flowing particle")
        base = as_particle_array("base_positions", base_positions)
        g = np.array(gravity, dtype=np.float64).reshape(-1)
        if g.shape != (3,) or not np.all(np.isfinite(g)):
            raise ValueError(f"gravity must be a finite vector of shape (3,), got {gravity!r}")
        self.gravity = g
        dt = params.default_time_step() if time_step is None else time_step
        if not (isinstance(dt, (int, float, np.floating)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"time_step must be a finite number > 0, got {time_step!r}")
        self.time_step = float(dt)
        if not (isinstance(skin, (int, float, np.floating)) and math.isfinite(skin) and skin > 0):
            raise ValueError(f"skin must be a finite length > 0, got {skin!r}")
        self.skin = float(skin)
        if not (isinstance(overlap_limit, (int, float)) and 0 < overlap_limit < 1):
            raise ValueError(f"overlap_limit must be in (0, 1) diameters, got {overlap_limit!r}")
        self.overlap_limit = float(overlap_limit)
        if n_threads is None:
            n_threads = default_thread_count(n)
        if not isinstance(n_threads, (int, np.integer)) or isinstance(n_threads, bool) or not (
            1 <= n_threads <= numba.config.NUMBA_NUM_THREADS
        ):
            raise ValueError(
                f"n_threads must be an integer in [1, {numba.config.NUMBA_NUM_THREADS}] "
                f"(NUMBA_NUM_THREADS), got {n_threads!r}"
            )
        self.n_threads = int(n_threads)
        if driver is None:
            driver = "serial" if self.n_threads == 1 else "persistent"
        if driver not in DRIVERS:
            raise ValueError(f"driver must be one of {', '.join(DRIVERS)}, got {driver!r}")
        self._driver = driver
        if renumber_interval is None:
            renumber_interval = DEFAULT_RENUMBER_INTERVAL if self.n_threads > 1 else 0
        if (not isinstance(renumber_interval, (int, np.integer)) or isinstance(renumber_interval, bool)
                or renumber_interval < 0):
            raise ValueError(f"renumber_interval must be an integer >= 0 (0: never), got {renumber_interval!r}")
        self.renumber_interval = int(renumber_interval)
        self._set_order(None)
        self.cutoff = params.diameter + self.skin
        check_box_for_cutoff(self.box, self.cutoff)

        x = wrap(x, self.box)
        self._base = wrap(base, self.box)
        self._particles = Particles(
            x, as_particle_array("velocities", np.zeros((n, 3)) if velocities is None else velocities, n),
            as_particle_array("angular_velocities", np.zeros((n, 3)) if angular_velocities is None
                               else angular_velocities, n),
            np.zeros((n, 3)), np.zeros((n, 3)))
        self._law = Law(params.pair_parameters(False, self.time_step), params.pair_parameters(True, self.time_step))
        lx, ly = self.box
        self._settings = StepSettings(
            gx=float(g[0]), gy=float(g[1]), gz=float(g[2]), mass=float(params.mass),
            hm=0.5 * self.time_step / params.mass, hw=0.5 * self.time_step / params.moment_of_inertia,
            dt=self.time_step, lx=lx, ly=ly, cutoff=self.cutoff, half_skin_sq=(0.5 * self.skin) ** 2,
            min_rsq_allowed=(params.diameter * (1.0 - self.overlap_limit)) ** 2, diameter=float(params.diameter))
        self._last_selection = None  # see _advance
        self._fbuf = np.zeros((self.n_threads, n, 3))
        self._tbuf = np.zeros((self.n_threads, n, 3))
        self.step_count = 0
        self.n_rebuilds = 0
        ff_off, ff_j, ff_shift, fb_off, fb_j, fb_shift = build_neighbour_list(x, self._base, lx, ly, self.cutoff)
        self._lists = NeighbourLists(
            PairList(ff_off, row_index(ff_off), ff_j, ff_shift, np.zeros((ff_j.shape[0], 3)),
                     np.full(ff_j.shape[0], -1, dtype=np.int64)),
            PairList(fb_off, row_index(fb_off), fb_j, fb_shift, np.zeros((fb_j.shape[0], 3)),
                     np.full(fb_j.shape[0], -1, dtype=np.int64)),
            x.copy())
        self._row_split = self._balanced_row_split()
        worst = self.max_overlap()
        if worst > self.overlap_limit * params.diameter:
            raise ValueError(
                f"initial configuration has an overlap of {worst:.3g} d, above overlap_limit="
                f"{self.overlap_limit} d: particles must start (nearly) non-overlapping"
            )
        kernels.static_forces(self._particles, self._base, self._lists, self._law, self._settings, self.step_count)

    # ------------------------------------------------------------------ internals
    def _contact_table(self) -> ContactTable:
        return kernels.contact_table(self._particles, self._base, self._lists, self._law, self._settings,
                                     self.step_count)

    def _public(self, a: np.ndarray) -> np.ndarray:
        """A per-particle internal array in the caller's order, read-only (a view if not renumbered)."""
        if self._order is None:
            return read_only(a)
        return read_only(a[self._rank])

    # ------------------------------------------------------------------ public API
    @property
    def n_particles(self) -> int:
        return self._particles.x.shape[0]

    @property
    def time(self) -> float:
        """Simulated time, step_count · Δt."""
        return self.step_count * self.time_step

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) read-only flowing-particle positions (a view unless renumbered; see class notes on wrapping)."""
        return self._public(self._particles.x)

    @property
    def velocities(self) -> np.ndarray:
        return self._public(self._particles.v)

    @property
    def angular_velocities(self) -> np.ndarray:
        return self._public(self._particles.w)

    @property
    def forces(self) -> np.ndarray:
        """(N, 3) read-only total force (contacts + m g) of the last evaluation (a view unless renumbered)."""
        return self._public(self._particles.f)

    @property
    def torques(self) -> np.ndarray:
        return self._public(self._particles.tq)

    @property
    def base_positions(self) -> np.ndarray:
        return read_only(self._base)

    @property
    def driver(self) -> str:
        """The driver the next run uses (``DRIVERS``): ``"regions"`` once a ``"persistent"``
        run found that its threads could not meet."""
        return self._driver

    @property
    def work_split(self) -> np.ndarray:
        """(n_threads + 1,) read-only chunk bounds in the internal particle numbering: chunk c
        owns particles ``work_split[c]:work_split[c + 1]``."""
        return read_only(self._row_split)

    @property
    def neighbour_lists(self) -> NeighbourLists:
        """Read-only views of the neighbour lists (internal numbering), with histories."""
        return NeighbourLists(*(PairList(*map(read_only, plist)) for plist in self._lists[:2]),
                              read_only(self._lists.ref))

    @property
    def force_buffers(self) -> tuple[np.ndarray, np.ndarray]:
        """Read-only per-chunk force and torque buffers (n_threads, N, 3), in which each
        chunk's force pass sums its contacts' forces; each step's integration consumes them,
        so they hold zeros between runs."""
        return read_only(self._fbuf), read_only(self._tbuf)

    def kernel_arguments(self) -> tuple[Particles, np.ndarray, NeighbourLists, Law, StepSettings]:
        """The live structures (particles, base positions, lists, law, settings) that the
        kernels of :mod:`dem_reference.kernels` take, in the internal numbering, for timing or
        inspecting a kernel on this system's state (benchmarks). Writing to them changes the
        system; they are replaced at list rebuilds and renumberings."""
        return self._particles, self._base, self._lists, self._law, self._settings

    def run(self, n_steps: int) -> None:
        """Advance ``n_steps`` time steps (the whole loop runs in numba).

        Raises
        ------
        SimulationBlowUpError
            If an overlap exceeds ``overlap_limit`` d (the system is left one step after the
            step whose forces showed it, with its forces stored: with several threads the
            integration does not wait for every thread's overlap check) or a velocity becomes
            non-finite (left at the step where this was detected).
        """
        if not isinstance(n_steps, (int, np.integer)) or isinstance(n_steps, bool) or n_steps < 0:
            raise ValueError(f"n_steps must be an integer >= 0, got {n_steps!r}")
        if n_steps == 0:
            return
        interval = self.renumber_interval
        while n_steps > 0:
            if interval and self.step_count % interval == 0:
                self._renumber_by_height()
            k = n_steps if not interval else min(n_steps, interval - self.step_count % interval)
            self._advance(k)
            n_steps -= k

    def _renumber_by_height(self) -> None:
        """Renumber the particles internally in order of height (stable: deterministic)."""
        order = np.argsort(self._particles.x[:, 2], kind="stable")
        self._particles, self._lists = kernels.renumber(order, self._particles, self._base, self._lists,
                                                        self._settings, self.step_count)
        self._row_split = self._balanced_row_split()
        self._set_order(order if self._order is None else self._order[order])
        self.n_rebuilds += 1

    def _set_order(self, order: np.ndarray | None) -> None:
        """Internal row k holds the caller's particle ``order[k]`` (None: identity); keeps the
        inverse permutation for the public arrays."""
        self._order = order
        self._rank = None
        if order is not None:
            self._rank = np.empty_like(order)
            self._rank[order] = np.arange(order.size)

    def _balanced_row_split(self) -> np.ndarray:
        """Chunk boundaries (n_threads + 1,) in particle index: equal estimated force cost
        (list entries + CONTACT_COST_IN_LIST_ENTRIES × touching pairs) per chunk."""
        n, n_chunks = self.n_particles, self.n_threads
        if n_chunks == 1:
            return np.array([0, n], dtype=np.int64)
        cost = np.zeros(n)
        x = self._particles.x
        d2 = self.params.diameter ** 2
        for plist, partner in ((self._lists.ff, x), (self._lists.fb, self._base)):
            selected = np.empty(plist.i.shape[0], dtype=np.int64)
            count = kernels.select(x, partner, plist, selected, 0, plist.i.shape[0], d2)
            weights = np.ones(plist.i.shape[0])
            weights[selected[:count]] += CONTACT_COST_IN_LIST_ENTRIES
            cost += np.bincount(plist.i, weights=weights, minlength=n)
        cumulative = np.cumsum(cost)
        targets = cumulative[-1] * np.arange(1, n_chunks) / n_chunks
        inner = np.searchsorted(cumulative, targets, side="right")
        return np.concatenate(([0], np.clip(inner, 0, n), [n])).astype(np.int64)

    def _advance(self, n_steps: int) -> None:
        """``n_steps`` steps of the numba driver (no renumbering)."""
        args = (int(n_steps), int(self.step_count), self._particles, self._base, self._lists, self._law,
                self._settings, self._fbuf, self._tbuf, self._row_split)
        if self._driver == "serial":
            out = kernels.run_steps_serial(*args)
        else:
            previous = numba.get_num_threads()
            numba.set_num_threads(self.n_threads)
            try:
                out = None
                if self._driver == "persistent":
                    out = threaded.run_persistent(*args, threaded.HANDSHAKE_SPINS)
                    if out[0] == threaded.STATUS_NOT_CONCURRENT:  # (e.g. nested parallelism): nothing done
                        self._driver = "regions"
                        out = None
                if out is None:
                    out = threaded.run_steps_regions(*args)
            finally:
                numba.set_num_threads(previous)
        status, steps_done, n_rebuilds, worst, self._lists, selection = out
        self.step_count += int(steps_done)
        # the last force pass's selection of touching entries, valid for exactly this state
        # (these lists, this step) and reused by ``snapshot_view``
        self._last_selection = None
        if status == STATUS_OK and steps_done > 0:
            self._last_selection = (self.step_count, self._lists, selection)
        self.n_rebuilds += int(n_rebuilds)
        if status != STATUS_OK:
            raise SimulationBlowUpError(self._blow_up_message(status, worst))

    def _blow_up_message(self, status: int, worst: float) -> str:
        """What diverged (the pair with the largest overlap, or the particle whose velocity is
        non-finite), in the caller's numbering, and Δt only if it exceeds the law's default."""
        p = self.params
        particles, lists = self._particles, self._lists
        x, v, w = particles.x, particles.v, particles.w
        caller = (lambda k: int(k)) if self._order is None else (lambda k: int(self._order[k]))
        if status == STATUS_OVERLAP:
            gaps = []
            for pairs, partner in ((lists.ff, x), (lists.fb, self._base)):
                r = x[pairs.i] - partner[pairs.j]
                r[:, :2] += pairs.shift
                gaps.append(np.sqrt(np.einsum("ij,ij->i", r, r)) if pairs.i.size else np.full(1, np.inf))
            kind = 0 if gaps[0].min() <= gaps[1].min() else 1
            k = int(np.argmin(gaps[kind]))
            pairs = (lists.ff, lists.fb)[kind]
            i, j = pairs.i[k], pairs.j[k]
            pair = (f"flow particles {caller(i)} and {caller(j)}" if kind == 0
                    else f"flow particle {caller(i)} and base particle {int(j)}")
            speeds = f"speed {np.linalg.norm(v[i]):.3g}" + (f" and {np.linalg.norm(v[j]):.3g}" if kind == 0 else "")
            what = (f"{pair} overlap by {p.diameter - gaps[kind][k]:.3g} d (a step earlier {worst:.3g} d; "
                    f"overlap_limit {self.overlap_limit} d), {speeds}")
        else:
            bad = ~(np.isfinite(v).all(axis=1) & np.isfinite(w).all(axis=1)
                    & (np.abs(v).max(axis=1) <= 1e12) & (np.abs(w).max(axis=1) <= 1e12))
            i = int(np.flatnonzero(bad)[0]) if bad.any() else 0
            what = (f"flow particle {caller(i)} has velocity {np.array2string(v[i], precision=3)} and "
                    f"angular velocity {np.array2string(w[i], precision=3)} (non-finite or > 1e12)")
        linear = isinstance(p, ContactParams)
        law = f"k_n = {p.normal_stiffness:g}" if linear else type(p).__name__
        rule = "t_c/50" if linear else "default_time_step()"
        if self.time_step > p.default_time_step() * (1 + 1e-9):
            cause = (f"Δt = {self.time_step:.3g} is above the recommended {rule} = {p.default_time_step():.3g} "
                     f"for {law}")
        else:
            cause = (f"Δt = {self.time_step:.3g} ≤ {rule}, so look at the start (particles too close or too "
                     f"fast) or at contacts too soft for the load ({law})")
        return f"simulation blew up at step {self.step_count} (t = {self.time:.6g}): {what}; {cause}"

    def max_overlap(self) -> float:
        """Largest overlap d − r over all touching pairs (0 if none)."""
        return float(kernels.max_overlap(self._particles.x, self._base, self._lists, self.params.diameter))

    def contact_count(self) -> tuple[int, int]:
        """(flow–flow, flow–base) numbers of touching pairs."""
        cb = self._contact_table().is_base
        nb = int(cb.sum())
        return int(cb.size - nb), nb

    def snapshot(self) -> Snapshot:
        """Copy of the current state with the contact list.

        Contact forces are evaluated at this state: positions x(t), velocities v(t), ω(t)
        and the tangential histories of the last step, without advancing them. They equal
        the forces of the last step except for the dashpot terms, which the dynamics
        evaluated with the half-step velocities (velocity Verlet, as LAMMPS).
        """
        table = self._contact_table()
        ci, cj, cb = table.i, table.j, table.is_base
        x, v, w = self._particles.x, self._particles.v, self._particles.w
        if self._order is not None:  # back to the caller's numbering
            ci = self._order[ci]
            cj = np.where(cb, cj, self._order[cj])
            x, v, w = x[self._rank], v[self._rank], w[self._rank]
        contacts = Contacts(i=ci, j=cj, is_base=cb, force=table.force, branch=table.branch, contact_point=table.point)
        return Snapshot(
            time=self.time, positions=wrap(x, self.box), velocities=v.copy(),
            angular_velocities=w.copy(), contacts=contacts, box=self.box, mass=self.params.mass,
            diameter=self.params.diameter,
        )

    def snapshot_view(self, reuse_selection: bool = True) -> SnapshotView:
        """No-copy fast path of :meth:`snapshot` for accumulators that consume a snapshot at
        once (``run_chute`` uses it when every accumulator sets ``accepts_snapshot_views``).

        Same contacts and forces as :meth:`snapshot`, but every array is a read-only *view*
        of state or of contact buffers reused by the next call (valid only until the system
        advances or this is called again), positions are not wrapped in x, y, and nothing
        is allocated once the buffers are large enough. Particles are in the internal
        numbering (a permutation of the caller's when renumbered): fine for accumulators
        whose result does not depend on particle identity, such as coarse graining.

        Parameters
        ----------
        reuse_selection : bool
            Take the touching pairs from the last force pass when it evaluated exactly this
            state (same step, same lists) instead of selecting them again: the same table,
            less work. False always selects them here.
        """
        pairs = self._lists
        rows = pairs.ff.j.shape[0] + pairs.fb.j.shape[0]
        buffers = getattr(self, "_snapshot_buffers", None)
        if buffers is None or buffers.i.shape[0] < rows:
            rows = max(rows, 16) + rows // 4  # headroom: lists grow a little between rebuilds
            buffers = ContactTable(np.empty(rows, dtype=np.int64), np.empty(rows, dtype=np.int64),
                                   np.empty(rows, dtype=np.bool_), np.empty((rows, 3)), np.empty((rows, 3)),
                                   np.empty((rows, 3)), np.empty((0, 3)), np.empty(0))
            self._snapshot_buffers = buffers
            self._snapshot_scratch = (np.empty(rows, dtype=np.int64), np.empty((N_SCRATCH_ROWS, BLOCK)))
            # read-only aliases made once: a slice of one is read-only too (≈ 0.5 µs per view saved)
            self._snapshot_readonly = tuple(read_only(b) for b in buffers[:6])
        sel = self._snapshot_scratch[0]
        selection, starts = Selection(sel, sel, _NO_STARTS), _NO_STARTS  # select in the kernel
        last = self._last_selection
        if reuse_selection and last is not None and last[0] == self.step_count and last[1] is self._lists:
            # the last step's: same contacts, less work. A chunk's selection starts at its first
            # list entry (``kernels.chunk_forces``; the chunks are still those of that step: they
            # change only with the lists)
            first_rows = self._row_split[:-1]
            selection = last[2]
            starts = np.column_stack((pairs.ff.off[first_rows], pairs.fb.off[first_rows]))
        if starts.shape[0] > 1:  # and a chunk per thread, as the step had
            n_chunks = starts.shape[0]
            scratch = getattr(self, "_snapshot_chunk_scratch", None)
            if scratch is None or scratch.shape[0] != n_chunks:
                scratch = self._snapshot_chunk_scratch = np.empty((n_chunks, N_SCRATCH_ROWS, BLOCK))
            previous = numba.get_num_threads()
            wanted = min(n_chunks, numba.config.NUMBA_NUM_THREADS)
            if previous != wanted:  # (usually it is: each change costs ≈ 1 µs)
                numba.set_num_threads(wanted)
            try:
                m = threaded.contact_table_chunks(self._particles, self._base, pairs.ff, pairs.fb, self._law.ff,
                                                  self._law.fb, self.step_count, scratch, buffers, selection, starts)
            finally:
                if previous != wanted:
                    numba.set_num_threads(previous)
        else:
            m = kernels.contact_table_into(self._particles, self._base, pairs, self._law, self._settings,
                                           self.step_count, sel, self._snapshot_scratch[1], buffers, selection, starts)
        ci, cj, cb, force, branch, point = (b[:m] for b in self._snapshot_readonly)
        contacts = Contacts(i=ci, j=cj, is_base=cb, force=force, branch=branch, contact_point=point)
        state = getattr(self, "_state_readonly", None)
        if state is None or state[0] is not self._particles:
            # (renumbering replaces the arrays)
            state = (self._particles,) + tuple(read_only(a) for a in self._particles[:3])
            self._state_readonly = state
        return SnapshotView(
            time=self.time, positions=state[1], velocities=state[2], angular_velocities=state[3], contacts=contacts,
            box=self.box, mass=self.params.mass, diameter=self.params.diameter,
        )

    def energies(self) -> dict[str, float]:
        """Energies of the current state.

        Returns
        -------
        dict
            ``kinetic`` ½ m Σ v², ``rotational`` ½ I Σ ω², ``elastic`` (the contact law's stored
            energy, Σ (½ k_n δ² + ½ k_t |ξ|²) for the paper's law), ``potential`` −m g_z Σ z
            (relative to z = 0; the x, y components of gravity do work that is not counted,
            the box being periodic there) and ``total``.
        """
        p = self.params
        energy = self._contact_table().energy
        x, v, w = self._particles.x, self._particles.v, self._particles.w
        kinetic = 0.5 * p.mass * float(np.sum(v**2))
        rotational = 0.5 * p.moment_of_inertia * float(np.sum(w**2))
        elastic = float(np.sum(energy))
        potential = -p.mass * float(self.gravity[2]) * float(np.sum(x[:, 2]))
        return {
            "kinetic": kinetic, "rotational": rotational, "elastic": elastic, "potential": potential,
            "total": kinetic + rotational + elastic + potential,
        }

    def get_state(self) -> dict[str, np.ndarray]:
        """Everything needed to continue bit-identically (copies).

        Per-particle arrays are in the internal numbering; if the particles were renumbered
        (``renumber_interval``), ``particle_order[k]`` is the caller's index of row k.
        """
        P = self._particles
        state = {
            "positions": P.x.copy(), "velocities": P.v.copy(), "angular_velocities": P.w.copy(),
            "forces": P.f.copy(), "torques": P.tq.copy(), "reference_positions": self._lists.ref.copy(),
            "base_positions": self._base.copy(),
            "step_count": np.array(self.step_count, dtype=np.int64),
            "time": np.array(self.time), "time_step": np.array(self.time_step),
            "n_threads": np.array(self.n_threads, dtype=np.int64),
        }
        for kind, plist in zip(("ff", "fb"), self._lists[:2]):
            for name, array in zip(PairList._fields, plist):
                state[f"list_{kind}_{name}"] = array.copy()
        if self._order is not None:
            state["particle_order"] = self._order.copy()
        state["row_split"] = self._row_split.copy()
        return state

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        """Restore a :meth:`get_state` dictionary exactly (same N, base, box and Δt)."""
        required = ["positions", "velocities", "angular_velocities", "forces", "torques", "reference_positions",
                    "step_count"] + ["list_" + k for k in _LIST_KEYS]
        missing = [k for k in required if k not in state]
        if missing:
            raise ValueError(f"state is missing {missing}")
        n = self.n_particles
        for k in ("positions", "velocities", "angular_velocities", "forces", "torques", "reference_positions"):
            if np.shape(state[k]) != (n, 3):
                raise ValueError(f"state[{k!r}] must have shape ({n}, 3), got {np.shape(state[k])}")
        if "time_step" in state and float(state["time_step"]) != self.time_step:
            raise ValueError(f"state time_step {float(state['time_step'])} differs from this system's {self.time_step}")
        if "base_positions" in state and not np.array_equal(np.asarray(state["base_positions"]), self._base):
            raise ValueError("state base_positions differ from this system's base")
        lists = {k: np.ascontiguousarray(np.array(state["list_" + k], dtype=_LIST_DTYPES[k[3:]])) for k in _LIST_KEYS}
        for kind in ("ff", "fb"):
            m = lists[kind + "_j"].shape[0]
            if lists[kind + "_off"].shape != (n + 1,) or lists[kind + "_off"][-1] != m or any(
                lists[f"{kind}_{k}"].shape[0] != m for k in ("i", "shift", "hist", "last")
            ):
                raise ValueError(f"state neighbour list {kind!r} is inconsistent (offsets, rows, partners differ)")
        order = None
        if "particle_order" in state:
            order = np.array(state["particle_order"], dtype=np.int64).reshape(-1)
            if order.shape != (n,) or not np.array_equal(np.sort(order), np.arange(n)):
                raise ValueError(f"state['particle_order'] must be a permutation of 0..{n - 1}")
        split = None
        if "row_split" in state and np.size(state["row_split"]) == self.n_threads + 1:
            split = np.array(state["row_split"], dtype=np.int64).reshape(-1)
            if split[0] != 0 or split[-1] != n or np.any(np.diff(split) < 0):
                raise ValueError(f"state['row_split'] must be non-decreasing chunk bounds from 0 to {n}, "
                                 f"got {split.tolist()}")
        self._set_order(order)
        P = self._particles
        P.x[:] = state["positions"]
        P.v[:] = state["velocities"]
        P.w[:] = state["angular_velocities"]
        P.f[:] = state["forces"]
        P.tq[:] = state["torques"]
        ref = self._lists.ref
        ref[:] = state["reference_positions"]
        self._lists = _lists_from(lists, ref)
        # chunk bounds of the saved run; recomputed for a state of another thread count (or
        # one saved before chunks were balanced)
        self._row_split = split if split is not None else self._balanced_row_split()
        self._fbuf[:] = 0.0
        self._tbuf[:] = 0.0
        self.step_count = int(state["step_count"])
