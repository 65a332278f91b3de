"""The threaded layer of the DEM: the serial step's chunks on several threads, same bits.

A ``DEMSystem`` with several work chunks runs them on as many threads with one of two
drivers, chosen by ``DEMSystem(driver=...)``; both give the bits of the serial reference
driver :func:`dem_reference.kernels.run_steps` on the same chunks (tested):

* ``"regions"`` (:data:`run_steps_regions`): that very function with its chunk loops run as
  ``prange`` regions, i.e. two parallel regions per step (force passes; integration);
* ``"persistent"`` (:func:`run_persistent`, the default with several threads): the threads
  stay in one parallel region from one list rebuild to the next and meet at spin barriers
  (:mod:`dem_reference.sync`). A parallel region costs ≈ 2 µs to start and join on these
  machines, a barrier ≈ 0.4–0.8 µs (``benchmarks/two_thread_ceiling.py``). If the threads
  do not all start (one numba thread, nested parallelism), nothing is done and the run
  falls back to ``"regions"``.

With several threads ``DEMSystem`` also renumbers the particles by height (a chunk is then
a horizontal slab whose partners are mostly its own) and sets the chunk bounds to equal
estimated force cost; see ``docs/dem.md``, "Threads".
"""

from __future__ import annotations

import math
import types
from typing import NamedTuple

import numpy as np
from numba import njit, prange

from . import kernels
from .kernels import (
    STATUS_NONFINITE, STATUS_OK, STATUS_OVERLAP, carry_over, chunk_forces, driver_scratch, every, finish, largest,
    new_selection, set_reference, smallest, table_segment, wrap_for_rebuild,
)
from .state import Law, NeighbourLists, Selection
from .integrate import half_kick_and_drift
from .partition import assemble_chunks, cell_grid, chunk_scratch, scan_chunk
from .sync import SYNC_SIZE, arrive, barrier, handshake, wait_for_arrivals

__all__ = ["STATUS_NOT_CONCURRENT", "HANDSHAKE_SPINS", "run_steps_regions", "run_persistent",
           "interior_starts", "contact_table_chunks"]

# A thread waits this many turns of the wait loop (≈ 50 µs of pauses, then yields of its
# core: ≈ 0.1 s in all) for the others at the start of a persistent run before the run
# falls back to two parallel regions per step.
HANDSHAKE_SPINS = 1 << 17
# run_persistent's status when the threads did not run concurrently (nothing was done).
STATUS_NOT_CONCURRENT = 3


# numba's parallel loops (``prange``) hand the loop body only arrays, scalars and flat
# tuples that are arguments of the function holding the loop (or made there by a
# NamedTuple constructor). The regions below therefore take the structures one level
# flatter than the kernels (``lists.ff``, ``lists.fb``, ``lists.ref``; ``law.ff``, ``law.fb``;
# the chunks' work arrays as one ``ChunkWork``) and rebuild them inside the loop body. An
# element written in the loop body itself must be of an array bound to a local name before
# the loop: written as ``work.dmax[c] = ...`` it is lost (numba 0.68).


class ChunkWork(NamedTuple):
    """The per-chunk work arrays of a parallel region: force buffers (n_chunks, N, 3), the
    force passes' selection, law scratch (n_chunks, 18, BLOCK), chunk bounds, and per-chunk
    results (smallest r², max displacement², all finite)."""

    fbuf: np.ndarray
    tbuf: np.ndarray
    sel_ff: np.ndarray
    sel_fb: np.ndarray
    counts: np.ndarray
    scratch: np.ndarray
    row_split: np.ndarray
    min_rsq: np.ndarray
    dmax: np.ndarray
    ok: np.ndarray


@njit(cache=True, parallel=True)
def _kick_region(particles, ref, settings, work):
    x, v, w, f, tq = particles
    split, dmax, ok = work.row_split, work.dmax, work.ok
    for c in prange(split.shape[0] - 1):
        dmax[c], ok[c] = half_kick_and_drift(split[c], split[c + 1], x, v, w, f, tq, ref, settings.hm, settings.hw,
                                             settings.dt)


@njit(cache=True, parallel=True)
def _force_region(particles, base, ff, fb, ref, law_ff, law_fb, settings, work, stamp):
    min_rsq = work.min_rsq
    for chunk in prange(work.row_split.shape[0] - 1):
        c = np.int64(chunk)  # (prange's index is unsigned: one more specialisation of the callee)
        min_rsq[c] = chunk_forces(c, work.row_split, particles, base, NeighbourLists(ff, fb, ref),
                                       Law(law_ff, law_fb), settings, Selection(work.sel_ff, work.sel_fb, work.counts),
                                       work.scratch[c], work.fbuf[c], work.tbuf[c], stamp)


@njit(cache=True, parallel=True)
def _finish_region(particles, ref, settings, work, more):
    # each thread integrates its own particles, even for small N: integrating them on one
    # thread moved every position and force buffer between the cores each step (N = 600,
    # 2 threads: 38 µs per step that way, 27 µs this way)
    split, dmax, ok = work.row_split, work.dmax, work.ok
    for chunk in prange(split.shape[0] - 1):
        c = np.int64(chunk)
        dmax[c], ok[c] = finish(particles, ref, work.fbuf, work.tbuf, split[c], split[c + 1], np.int64(0), c, settings,
                                more)


_NO_ROWS = np.empty(0, dtype=np.int64)
_NO_RESULTS = np.empty(0)
_NO_FLAGS = np.empty(0, dtype=np.bool_)
_NO_SCRATCH = np.empty((0, 0, 0))


@njit(inline="always")
def _kick_chunks(particles, ref, settings, row_split, dmax, ok):
    work = ChunkWork(_NO_SCRATCH, _NO_SCRATCH, _NO_ROWS, _NO_ROWS, np.empty((0, 2), dtype=np.int64), _NO_SCRATCH,
                     row_split, _NO_RESULTS, dmax, ok)
    _kick_region(particles, ref, settings, work)


@njit(inline="always")
def _force_chunks(row_split, particles, base, lists, law, settings, selection, scratch, fbuf, tbuf, stamp, min_rsq):
    work = ChunkWork(fbuf, tbuf, selection.ff, selection.fb, selection.counts, scratch, row_split, min_rsq,
                     _NO_RESULTS, _NO_FLAGS)
    _force_region(particles, base, lists.ff, lists.fb, lists.ref, law.ff, law.fb, settings, work, stamp)


@njit(inline="always")
def _finish_chunks(particles, ref, fbuf, tbuf, row_split, settings, more, dmax, ok):
    work = ChunkWork(fbuf, tbuf, _NO_ROWS, _NO_ROWS, np.empty((0, 2), dtype=np.int64), _NO_SCRATCH, row_split,
                     _NO_RESULTS, dmax, ok)
    _finish_region(particles, ref, settings, work, more)


def _threaded_driver(fn, name: str):
    """``fn`` (``kernels.run_steps``) with its chunk loops (kick, forces, integration) run on
    threads; its own name, so that its numba cache file is its own."""
    scope = dict(fn.__globals__, kick_chunks=_kick_chunks, force_chunks=_force_chunks, finish_chunks=_finish_chunks)
    out = types.FunctionType(fn.__code__, scope, name, fn.__defaults__, fn.__closure__)
    out.__qualname__ = name
    out.__doc__ = fn.__doc__
    return out


#: :func:`dem_reference.kernels.run_steps` with the chunks on threads (two parallel regions per step).
#: The regions are the parallel functions it calls; the driver itself is compiled serially.
run_steps_regions = njit(cache=True)(_threaded_driver(kernels.run_steps, "run_steps_regions"))

# What chunk_steps reports: the run stopped (last step), the lists must be rebuilt before
# the next step, the threads did not all start (nothing was done), the run stopped for an
# overlap beyond the limit, or for a non-finite or huge velocity.
_STOPPED, _REBUILD, _NOT_CONCURRENT, _OVERLAP, _NONFINITE = 0, 1, 2, 3, 4


class Meeting(NamedTuple):
    """What the threads of a persistent region share besides the chunk work: per-chunk values
    every thread reads to take the same decisions, (2, n_chunks) for even and odd steps;
    ``overlap`` = [seen, smallest r²] (kept across regions); each chunk's interior start; each
    thread's outcome (steps done, code); the barriers' ``sync`` array (SYNC_SIZE int64)."""

    dmax: np.ndarray
    ok: np.ndarray
    min_rsq: np.ndarray
    overlap: np.ndarray
    interior: np.ndarray
    done: np.ndarray
    code: np.ndarray
    sync: np.ndarray


@njit(cache=True)
def interior_starts(row_split, ff_off, ff_j):
    """(n_chunks,) for each chunk c the first of its particles that no lower chunk's list
    reaches: with the half list (partners j > i) only lower chunks add forces to a chunk's
    particles, so particles from there on have all their forces once chunk c's own force
    pass is done."""
    n_chunks = row_split.shape[0] - 1
    interior = np.empty(n_chunks, dtype=np.int64)
    reach = 0  # 1 + the highest partner of the chunks below
    for c in range(n_chunks):
        lo = row_split[c]
        hi = row_split[c + 1]
        interior[c] = min(max(lo, reach), hi)
        for p in range(ff_off[lo], ff_off[hi]):
            reach = max(reach, ff_j[p] + 1)
    return interior


@njit(cache=True)
def chunk_steps(c, first, n_max, step0, particles, base, lists, law, settings, work, meeting, max_spins):
    """Chunk c's share of up to ``n_max`` steps from ``step0``, every chunk on its own thread
    in one parallel region, the threads meeting at spin barriers where ``run_steps_regions``
    ends a parallel region.

    The arithmetic and its order are exactly the serial driver's (the same kernels on the
    same chunks), so results are bit-identical to it. After its force pass a thread
    integrates at once its particles from ``meeting.interior[c]`` on (no other thread adds
    forces to them), and only then waits for the other force passes (a split barrier)
    before integrating the rest; a full barrier ends the step. Every thread takes the same
    decisions from the shared per-chunk values, read after that barrier; each is
    (2, n_chunks), even and odd steps (the first half kick and drift: odd), because a thread
    that has nothing to wait for at the split barrier (the lowest chunk) may finish the
    next step and write its values while another thread, delayed after the barrier, still
    reads this step's: with one slot per chunk the two could take different decisions and
    the threads would wait for each other for ever (seen: a test hung). An overlap beyond
    the limit stops the run after the next step, as in the serial driver. With ``first``,
    the run's first half kick and drift come first. Returns (steps done, one of _STOPPED,
    _REBUILD, _NOT_CONCURRENT, _OVERLAP, _NONFINITE); _NOT_CONCURRENT if the threads did not
    all arrive within ``max_spins`` spins (then nothing was changed).
    """
    dmax, ok, min_rsq, overlap, sync = meeting.dmax, meeting.ok, meeting.min_rsq, meeting.overlap, meeting.sync
    n_chunks = work.fbuf.shape[0]
    if not handshake(sync, n_chunks, max_spins):
        return 0, _NOT_CONCURRENT
    x, v, w, f, tq = particles
    selection = Selection(work.sel_ff, work.sel_fb, work.counts)
    lo = work.row_split[c]
    hi = work.row_split[c + 1]
    mid = meeting.interior[c]
    generation = np.int64(0)
    overlapped = overlap[0] != 0.0
    if first:
        dmax[1, c], ok[1, c] = half_kick_and_drift(lo, hi, x, v, w, f, tq, lists.ref, settings.hm, settings.hw,
                                                   settings.dt)
        generation = barrier(sync, n_chunks, generation)
        if not every(ok[1]):
            return 0, _NONFINITE
        if largest(dmax[1]) > settings.half_skin_sq:
            return 0, _REBUILD
    for k in range(n_max):
        slot = k % 2
        more = k + 1 < n_max and not overlapped
        min_rsq[slot, c] = chunk_forces(c, work.row_split, particles, base, lists, law, settings, selection,
                                        work.scratch[c], work.fbuf[c], work.tbuf[c], step0 + k + 1)
        arrive(sync)
        # (only this chunk's buffer holds forces on these particles)
        inner_dmax, inner_ok = finish(particles, lists.ref, work.fbuf, work.tbuf, mid, hi, c, c, settings, more)
        outer_dmax, outer_ok = 0.0, True
        if mid > lo:  # particles the lower chunks' pairs reach: their forces must be complete
            wait_for_arrivals(sync, (k + 1) * n_chunks)
            outer_dmax, outer_ok = finish(particles, lists.ref, work.fbuf, work.tbuf, lo, mid, np.int64(0), c, settings,
                                          more)
        dmax[slot, c] = max(inner_dmax, outer_dmax)
        ok[slot, c] = inner_ok and outer_ok
        generation = barrier(sync, n_chunks, generation)
        if overlapped:
            return k + 1, _OVERLAP
        least = smallest(min_rsq[slot])
        if least < settings.min_rsq_allowed:
            overlapped = True
            if c == 0:
                overlap[1] = least
                overlap[0] = 1.0
        finite = every(ok[slot])
        if not more or not finite:
            if overlapped:
                return k + 1, _OVERLAP
            return k + 1, _STOPPED if finite else _NONFINITE
        if largest(dmax[slot]) > settings.half_skin_sq:
            return k + 1, _REBUILD
    return n_max, _STOPPED


@njit(cache=True, parallel=True)
def _steps_region(steps, particles, base, ff, fb, ref, law_ff, law_fb, settings, work, meeting, max_spins):
    first, n_max, step0 = steps
    done, code = meeting.done, meeting.code
    for chunk in prange(work.row_split.shape[0] - 1):
        c = np.int64(chunk)
        done[c], code[c] = chunk_steps(c, first, n_max, step0, particles, base, NeighbourLists(ff, fb, ref),
                                       Law(law_ff, law_fb), settings, work, meeting, max_spins)


@njit(cache=True, parallel=True)
def _scan_region(x, base, geometry, grid, scan):
    """The rows of the list build, an equal share per thread (``partition.scan_chunk``)."""
    for chunk in prange(scan[0].shape[0] - 1):
        scan_chunk(x, base, geometry, grid, scan, np.int64(chunk))


@njit(cache=True)
def _meeting(n_chunks, interior):
    """A persistent run's shared values (serial allocations: see ``kernels.driver_scratch``)."""
    return Meeting(np.zeros((2, n_chunks)), np.ones((2, n_chunks), dtype=np.bool_), np.full((2, n_chunks), np.inf),
                   np.zeros(2), interior, np.zeros(n_chunks, dtype=np.int64), np.zeros(n_chunks, dtype=np.int64),
                   np.zeros(SYNC_SIZE, dtype=np.int64))


# inlined into run_persistent: a serial function calling a parallel one can crash when loaded
# from the cache (numba issue #8578)
@njit(inline="always")
def _rebuild_threaded(x, base, lists, settings, valid_stamp, n_chunks):
    """``kernels.rebuild`` with the rows of the list build scanned by the threads: the same
    lists as the serial build (``partition.assemble_chunks``)."""
    x_old, order = wrap_for_rebuild(x, settings.lx, settings.ly)
    geometry = (settings.lx, settings.ly, settings.cutoff)
    grid = cell_grid(x, base, settings.lx, settings.ly, settings.cutoff)
    scan = chunk_scratch(x.shape[0], base.shape[0], n_chunks)
    _scan_region(x, base, geometry, grid, scan)
    built = assemble_chunks(x, base, geometry, scan)
    ff, fb = carry_over(lists, x_old, x, base, order, False, settings, valid_stamp, built)
    set_reference(lists.ref, x)
    return NeighbourLists(ff, fb, lists.ref)


@njit(cache=True, parallel=True)
def run_persistent(n_steps, step0, particles, base, lists, law, settings, fbuf, tbuf, row_split, max_spins):
    """``run_steps`` on threads with one parallel region per list rebuild instead of two per
    step (:func:`chunk_steps`); same arguments plus ``max_spins`` (the start-up handshake's
    patience), same returns, bit-identical results. Status ``STATUS_NOT_CONCURRENT``: the
    threads did not run concurrently and nothing was done (use ``run_steps_regions``).
    """
    n_chunks = fbuf.shape[0]
    selection, scratch, _, _, _ = driver_scratch(n_chunks, lists)
    meeting = _meeting(n_chunks, interior_starts(row_split, lists.ff.off, lists.ff.j))
    status = STATUS_OK
    steps_done = 0
    n_rebuilds = 0
    worst = 0.0
    first = True
    patience = max_spins
    sync = meeting.sync  # (a local name: see the note on writes above)
    while steps_done < n_steps:
        sync[:] = 0
        work = ChunkWork(fbuf, tbuf, selection.ff, selection.fb, selection.counts, scratch, row_split, _NO_RESULTS,
                         _NO_RESULTS, _NO_FLAGS)
        _steps_region((first, n_steps - steps_done, step0 + steps_done), particles, base, lists.ff, lists.fb,
                      lists.ref, law.ff, law.fb, settings, work, meeting, patience)
        code = meeting.code[0]
        if code == _NOT_CONCURRENT:
            status = STATUS_NOT_CONCURRENT  # only possible at the first region: concurrency, once shown, stays
            break
        first = False
        patience = 1 << 62  # the threads have met: later regions wait for them without bound
        steps_done += meeting.done[0]
        if code == _OVERLAP:
            status = STATUS_OVERLAP
            worst = settings.diameter - math.sqrt(meeting.overlap[1])
            break
        if code == _NONFINITE:
            status = STATUS_NONFINITE
            break
        if code == _STOPPED:
            break
        lists = _rebuild_threaded(particles.x, base, lists, settings, step0 + steps_done, n_chunks)
        selection = new_selection(lists, selection.counts)
        meeting = Meeting(meeting.dmax, meeting.ok, meeting.min_rsq, meeting.overlap,
                          interior_starts(row_split, lists.ff.off, lists.ff.j), meeting.done, meeting.code,
                          meeting.sync)
        n_rebuilds += 1
    return status, steps_done, n_rebuilds, worst, lists, selection


@njit(cache=True, parallel=True)
def contact_table_chunks(particles, base, ff, fb, law_ff, law_fb, stamp, scratch, table, selection, starts):
    """``kernels.contact_table_into`` from the last force pass's ``selection`` (chunk c's
    entries from ``starts[c]`` on; the lists ``ff``, ``fb`` and the law's ``law_ff``,
    ``law_fb`` one level flatter, see above), one chunk per thread (``scratch``:
    (n_chunks, 18, BLOCK)): chunk c writes its rows where the serial table has them (after
    the other chunks' rows, flow-flow before flow-base), so the table is the same. Returns M."""
    n_chunks = selection.counts.shape[0]
    first = np.zeros((n_chunks, 2), dtype=np.int64)  # first row of chunk c's contacts of each kind
    total_ff = 0
    for c in range(n_chunks):
        first[c, 0] = total_ff
        total_ff += selection.counts[c, 0]
    k = total_ff
    for c in range(n_chunks):
        first[c, 1] = k
        k += selection.counts[c, 1]
    for c in prange(n_chunks):
        s0 = starts[c, 0]
        table_segment(particles, particles.x, ff, law_ff, selection.ff, s0, s0 + selection.counts[c, 0],
                      first[c, 0], np.bool_(False), stamp, scratch[c], table)
        s0 = starts[c, 1]
        table_segment(particles, base, fb, law_fb, selection.fb, s0, s0 + selection.counts[c, 1], first[c, 1],
                      np.bool_(True), stamp, scratch[c], table)
    return k
