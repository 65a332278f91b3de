"""The serial time step of the DEM: the reference path every other driver must equal (numba).

Forces come from two half neighbour lists (flow–flow, flow–base; :mod:`dem_reference.partition`)
in two passes per work chunk: a branch-free pass over the chunk's list entries that
selects the touching pairs (:func:`select`), then a pass over those contacts only, in blocks
of ``BLOCK``: gather the pair data, run the contact law on the block
(:func:`dem_reference.contact.contact_block`, SIMD), scatter forces, torques and histories
(:func:`contacts_pass`). Chunk ``c`` owns a contiguous range of particles
``row_split[c]:row_split[c+1]`` (its list rows and its integration) and its own force and
torque buffer; the buffers are summed in chunk order (:func:`finish`). One thread uses one
chunk. With several chunks :func:`run_steps` computes them one after the other; the
threaded layer (:mod:`dem_reference.threaded`) runs the same kernels on the same chunks on
several threads, with the same bits.

State travels as the named structures of :mod:`dem_reference.state`. Tangential histories
are keyed to list entries and carry the step of the last force evaluation in which the pair
touched; a history is alive only if that step is the previous one. At a list rebuild (a
particle moved more than skin/2) positions are wrapped into the box and live histories are
carried over to the new entries (:func:`~dem_reference.partition.transfer_history`).

Velocity Verlet (:mod:`dem_reference.integrate`): a step is the force pass, then per
particle the second half kick and, unless it is the run's last step, the next step's first
half kick and drift (:func:`finish`), so a step touches every particle once.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .contact import (
    DX, DY, DZ, FX, FY, FZ, HX, HY, HZ, N_SCRATCH_ROWS, TX, TY, TZ, VX, VY, VZ, WX, WY, WZ, contact_block,
    contact_block_evaluate,
)
from .integrate import VELOCITY_LIMIT, half_kick_and_drift
from .laws import pair_energy
from .partition import build_neighbour_list, row_index, transfer_history, wrap_positions_inplace
from .state import ContactTable, NeighbourLists, PairList, Particles, Selection

__all__ = [
    "BLOCK", "STATUS_OK", "STATUS_OVERLAP", "STATUS_NONFINITE", "select", "contacts_pass", "chunk_forces", "finish",
    "rebuild", "carry_over", "wrap_for_rebuild", "set_reference", "renumber", "new_selection", "driver_scratch",
    "kick_chunks", "force_chunks", "finish_chunks", "run_steps", "run_steps_serial", "contact_table",
    "contact_table_into", "table_segment", "static_forces", "max_overlap", "largest", "smallest", "every",
]

# Contacts processed per block (scratch of 18 x BLOCK doubles per chunk: fits in L1).
BLOCK = 128
# What a driver returns as its status: the steps were done, an overlap beyond the limit
# stopped the run, a velocity became non-finite (or huge).
STATUS_OK, STATUS_OVERLAP, STATUS_NONFINITE = 0, 1, 2


@njit(cache=True)
def select(x, partner, plist, sel, p_lo, p_hi, d2):
    """Branch-free selection of the touching entries p in [p_lo, p_hi) of ``plist`` into
    sel[p_lo:] (``partner``: x for flow-flow, the base positions for flow-base; ``d2`` =
    diameter²); returns their number."""
    ii, jj, shift = plist.i, plist.j, plist.shift
    nc = 0
    for entry in range(p_lo, p_hi):
        # unsigned indices (here and in the per-contact loops): numba then emits no
        # negative-index wrap-around for each access
        p = np.uint64(entry)
        i = np.uint64(ii[p])
        j = np.uint64(jj[p])
        dx = x[i, 0] - partner[j, 0] + shift[p, 0]
        dy = x[i, 1] - partner[j, 1] + shift[p, 1]
        dz = x[i, 2] - partner[j, 2]
        sel[np.uint64(p_lo + nc)] = entry
        nc += dx * dx + dy * dy + dz * dz < d2
    return nc


@njit(inline="always")
def _gather(x, v, w, partner, ii, jj, shift, hist, p, c, s, is_base, alive):
    """Column c of the law's scratch block for list entry p (the history if ``alive``, else
    zero: a new contact); returns r². Arrays, not the structures: the callers take them out
    once, before their loops (read out of a NamedTuple inside the loop, each contact paid
    reference counts)."""
    i = np.uint64(ii[p])
    j = np.uint64(jj[p])
    dx = x[i, 0] - partner[j, 0] + shift[p, 0]
    dy = x[i, 1] - partner[j, 1] + shift[p, 1]
    dz = x[i, 2] - partner[j, 2]
    s[DX, c] = dx
    s[DY, c] = dy
    s[DZ, c] = dz
    if is_base:
        s[VX, c] = v[i, 0]
        s[VY, c] = v[i, 1]
        s[VZ, c] = v[i, 2]
        s[WX, c] = 0.5 * w[i, 0]
        s[WY, c] = 0.5 * w[i, 1]
        s[WZ, c] = 0.5 * w[i, 2]
    else:
        s[VX, c] = v[i, 0] - v[j, 0]
        s[VY, c] = v[i, 1] - v[j, 1]
        s[VZ, c] = v[i, 2] - v[j, 2]
        s[WX, c] = 0.5 * (w[i, 0] + w[j, 0])
        s[WY, c] = 0.5 * (w[i, 1] + w[j, 1])
        s[WZ, c] = 0.5 * (w[i, 2] + w[j, 2])
    s[HX, c] = hist[p, 0] if alive else 0.0
    s[HY, c] = hist[p, 1] if alive else 0.0
    s[HZ, c] = hist[p, 2] if alive else 0.0
    return dx * dx + dy * dy + dz * dz


@njit(cache=True)
def contacts_pass(particles, partner, plist, pair, sel, s0, nc, scratch, fbuf, tbuf, is_base, stamp):
    """Forces of the selected contacts sel[s0:s0+nc] of ``plist`` (law constants ``pair``) in
    blocks: gather, law, scatter into the chunk's buffers, histories advanced and stamped
    ``stamp``; returns the smallest r²."""
    x, v, w = particles.x, particles.v, particles.w
    ii, jj, shift, hist, last = plist.i, plist.j, plist.shift, plist.hist, plist.last
    min_rsq = np.inf
    for b0 in range(s0, s0 + nc, BLOCK):
        m = min(BLOCK, s0 + nc - b0)
        for c in range(m):  # gather
            p = np.uint64(sel[np.uint64(b0 + c)])
            min_rsq = min(min_rsq, _gather(x, v, w, partner, ii, jj, shift, hist, p, c, scratch, is_base,
                                           last[p] == stamp - 1))
            last[p] = stamp
        contact_block(pair, scratch, m)
        for c in range(m):  # scatter
            p = np.uint64(sel[np.uint64(b0 + c)])
            i = np.uint64(ii[p])
            hist[p, 0] = scratch[HX, c]
            hist[p, 1] = scratch[HY, c]
            hist[p, 2] = scratch[HZ, c]
            fbuf[i, 0] += scratch[FX, c]
            fbuf[i, 1] += scratch[FY, c]
            fbuf[i, 2] += scratch[FZ, c]
            tbuf[i, 0] += scratch[TX, c]
            tbuf[i, 1] += scratch[TY, c]
            tbuf[i, 2] += scratch[TZ, c]
            if not is_base:
                j = np.uint64(jj[p])
                fbuf[j, 0] -= scratch[FX, c]
                fbuf[j, 1] -= scratch[FY, c]
                fbuf[j, 2] -= scratch[FZ, c]
                tbuf[j, 0] += scratch[TX, c]
                tbuf[j, 1] += scratch[TY, c]
                tbuf[j, 2] += scratch[TZ, c]
    return min_rsq


@njit(cache=True)
def chunk_forces(c, row_split, particles, base, lists, law, settings, selection, scratch, fbuf, tbuf, stamp):
    """Contact forces of chunk c (the list rows of particles row_split[c]:row_split[c+1]) into
    its buffers ``fbuf``/``tbuf`` (N, 3); returns the smallest r². The touching entries are
    left in ``selection`` from the chunk's first list entry on, their numbers in
    ``selection.counts[c]``: a snapshot of the state just stepped reuses them."""
    d2 = settings.diameter * settings.diameter
    x = particles.x
    lo = lists.ff.off[row_split[c]]
    hi = lists.ff.off[row_split[c + 1]]
    nc = select(x, x, lists.ff, selection.ff, lo, hi, d2)
    selection.counts[c, 0] = nc
    r1 = contacts_pass(particles, x, lists.ff, law.ff, selection.ff, lo, nc, scratch, fbuf, tbuf, False, stamp)
    lo = lists.fb.off[row_split[c]]
    hi = lists.fb.off[row_split[c + 1]]
    nc = select(x, base, lists.fb, selection.fb, lo, hi, d2)
    selection.counts[c, 1] = nc
    r2 = contacts_pass(particles, base, lists.fb, law.fb, selection.fb, lo, nc, scratch, fbuf, tbuf, True, stamp)
    return min(r1, r2)


@njit(cache=True)
def finish(particles, ref, fbuf, tbuf, lo, hi, first_buffer, last_buffer, settings, more):
    """Per particle in [lo, hi): F = m g + Σ_t buffer_t for t = first_buffer..last_buffer
    (those buffers zeroed), T likewise; second half kick; if ``more``, the first half kick and
    the drift of the next step (else F and T are stored for a later run).

    The buffers left out must hold zeros for these particles: then the sum is bit-for-bit
    the sum over all buffers (a buffer entry is +0.0 or a nonzero sum, never −0.0, so adding
    it is exact). With the half list, chunk c's buffer holds forces only on its own particles
    and the higher ones its pairs reach; so chunk c's particles need buffers 0..c.

    Returns (max squared displacement since the list build ``ref``, all velocities finite).
    The arithmetic per particle is exactly that of half_kick + half_kick_and_drift, so a run
    split into two calls is bit-identical to one call.
    """
    x, v, w, f, tq = particles
    hm, hw, dt = settings.hm, settings.hw, settings.dt
    ok = True
    dmax = 0.0
    mgx, mgy, mgz = settings.mass * settings.gx, settings.mass * settings.gy, settings.mass * settings.gz
    b0 = first_buffer
    for i in range(lo, hi):
        # F = m g + buffer_b0 + ..., T = 0 + buffer_b0 + ...: the first buffer written out (with
        # one buffer there is then no inner loop)
        fx = mgx + fbuf[b0, i, 0]
        fy = mgy + fbuf[b0, i, 1]
        fz = mgz + fbuf[b0, i, 2]
        tx = 0.0 + tbuf[b0, i, 0]
        ty = 0.0 + tbuf[b0, i, 1]
        tz = 0.0 + tbuf[b0, i, 2]
        fbuf[b0, i, 0] = 0.0
        fbuf[b0, i, 1] = 0.0
        fbuf[b0, i, 2] = 0.0
        tbuf[b0, i, 0] = 0.0
        tbuf[b0, i, 1] = 0.0
        tbuf[b0, i, 2] = 0.0
        for t in range(b0 + 1, last_buffer + 1):
            fx += fbuf[t, i, 0]
            fy += fbuf[t, i, 1]
            fz += fbuf[t, i, 2]
            tx += tbuf[t, i, 0]
            ty += tbuf[t, i, 1]
            tz += tbuf[t, i, 2]
            fbuf[t, i, 0] = 0.0
            fbuf[t, i, 1] = 0.0
            fbuf[t, i, 2] = 0.0
            tbuf[t, i, 0] = 0.0
            tbuf[t, i, 1] = 0.0
            tbuf[t, i, 2] = 0.0
        vx = v[i, 0] + hm * fx
        vy = v[i, 1] + hm * fy
        vz = v[i, 2] + hm * fz
        wx = w[i, 0] + hw * tx
        wy = w[i, 1] + hw * ty
        wz = w[i, 2] + hw * tz
        if more:
            vx += hm * fx
            vy += hm * fy
            vz += hm * fz
            wx += hw * tx
            wy += hw * ty
            wz += hw * tz
            px = x[i, 0] + dt * vx
            py = x[i, 1] + dt * vy
            pz = x[i, 2] + dt * vz
            x[i, 0] = px
            x[i, 1] = py
            x[i, 2] = pz
            ex = px - ref[i, 0]
            ey = py - ref[i, 1]
            ez = pz - ref[i, 2]
            dmax = max(dmax, ex * ex + ey * ey + ez * ez)
        else:  # F and T are only read by the first half kick of a later run()
            f[i, 0] = fx
            f[i, 1] = fy
            f[i, 2] = fz
            tq[i, 0] = tx
            tq[i, 1] = ty
            tq[i, 2] = tz
        v[i, 0] = vx
        v[i, 1] = vy
        v[i, 2] = vz
        w[i, 0] = wx
        w[i, 1] = wy
        w[i, 2] = wz
        ok &= abs(vx) + abs(vy) + abs(vz) + abs(wx) + abs(wy) + abs(wz) < VELOCITY_LIMIT  # (no branch)
    return dmax, ok


@njit(cache=True)
def carry_over(lists, x_old, x_new, base, order, renumbered, settings, valid_stamp, built):
    """The lists ``built`` by :func:`~dem_reference.partition.build_neighbour_list` for the
    wrapped positions ``x_new`` (particle ``a`` = old ``order[a]``), with the live histories
    carried over from ``lists`` (pre-wrap positions ``x_old``, old numbering; ``renumbered``
    lets flow-flow pairs change rows). Returns (flow-flow, flow-base) :class:`PairList` s."""
    n_off, n_j, n_shift, nb_off, nb_j, nb_shift = built
    ff = PairList(n_off, row_index(n_off), n_j, n_shift, np.empty((n_j.shape[0], 3), dtype=np.float64),
                  np.empty(n_j.shape[0], dtype=np.int64))
    transfer_history(lists.ff, ff, x_old, x_new, order, renumbered, x_old, x_new, settings.lx, settings.ly,
                     valid_stamp)
    fb = PairList(nb_off, row_index(nb_off), nb_j, nb_shift, np.empty((nb_j.shape[0], 3), dtype=np.float64),
                  np.empty(nb_j.shape[0], dtype=np.int64))
    transfer_history(lists.fb, fb, x_old, x_new, order, False, base, base, settings.lx, settings.ly, valid_stamp)
    return ff, fb


@njit(cache=True)
def wrap_for_rebuild(x, lx, ly):
    """Wrap ``x`` into the box in place; returns (its pre-wrap copy, the identity order)."""
    x_old = x.copy()
    wrap_positions_inplace(x, lx, ly)
    return x_old, np.arange(x.shape[0])


@njit(cache=True)
def set_reference(ref, x):
    """``ref[:] = x``: the positions of the list build, from which displacements count."""
    ref[:, :] = x


@njit(cache=True)
def rebuild(x, base, lists, settings, valid_stamp):
    """Wrap positions, rebuild both lists, carry the live histories over; returns the new
    :class:`NeighbourLists` (the same ``ref`` array, now equal to the wrapped ``x``)."""
    x_old, order = wrap_for_rebuild(x, settings.lx, settings.ly)
    built = build_neighbour_list(x, base, settings.lx, settings.ly, settings.cutoff)
    ff, fb = carry_over(lists, x_old, x, base, order, False, settings, valid_stamp, built)
    set_reference(lists.ref, x)
    return NeighbourLists(ff, fb, lists.ref)


@njit(cache=True)
def renumber(order, particles, base, lists, settings, valid_stamp):
    """Renumber the flowing particles (new ``a`` is old ``order[a]``): permuted copies of the
    particle arrays (positions wrapped), both lists rebuilt, live histories carried over.
    Returns (:class:`Particles`, :class:`NeighbourLists`) in the new numbering."""
    n = particles.x.shape[0]
    moved = Particles(np.empty_like(particles.x), np.empty_like(particles.v), np.empty_like(particles.w),
                      np.empty_like(particles.f), np.empty_like(particles.tq))
    for a in range(n):
        i = order[a]
        for c in range(3):
            moved.x[a, c] = particles.x[i, c]
            moved.v[a, c] = particles.v[i, c]
            moved.w[a, c] = particles.w[i, c]
            moved.f[a, c] = particles.f[i, c]
            moved.tq[a, c] = particles.tq[i, c]
    wrap_positions_inplace(moved.x, settings.lx, settings.ly)
    built = build_neighbour_list(moved.x, base, settings.lx, settings.ly, settings.cutoff)
    ff, fb = carry_over(lists, particles.x, moved.x, base, order, True, settings, valid_stamp, built)
    return moved, NeighbourLists(ff, fb, moved.x.copy())


@njit(cache=True)
def largest(a):
    """max of a small array; a call, not ``a.max()``, which a parallel build of a driver
    would turn into a parallel reduction — one more parallel region (~2 µs) per step."""
    out = a[0]
    for k in range(1, a.shape[0]):
        out = max(out, a[k])
    return out


@njit(cache=True)
def smallest(a):
    """min of a small array (serial, see :func:`largest`)."""
    out = a[0]
    for k in range(1, a.shape[0]):
        out = min(out, a[k])
    return out


@njit(cache=True)
def every(a):
    """all() of a small boolean array (serial, see :func:`largest`)."""
    for k in range(a.shape[0]):
        if not a[k]:
            return False
    return True


@njit(cache=True)
def new_selection(lists, counts):
    """A :class:`Selection` sized for ``lists`` (``counts``: the per-chunk numbers, kept)."""
    return Selection(np.empty(lists.ff.j.shape[0], dtype=np.int64), np.empty(lists.fb.j.shape[0], dtype=np.int64),
                     counts)


@njit(cache=True)
def driver_scratch(n_chunks, lists):
    """A driver's work arrays: a selection for ``lists``, per-chunk law scratch, and the
    per-chunk max displacement², all-finite flag and min r² (start: 0, True, inf). (Serial
    allocations, not array expressions in a parallel build: each would be a parallel region.)"""
    return (new_selection(lists, np.zeros((n_chunks, 2), dtype=np.int64)), np.empty((n_chunks, N_SCRATCH_ROWS, BLOCK)),
            np.zeros(n_chunks), np.ones(n_chunks, dtype=np.bool_), np.full(n_chunks, np.inf))


@njit(cache=True)
def kick_chunks(particles, ref, settings, row_split, dmax, ok):
    """The first half kick and drift of a run, chunk by chunk: chunk c's max squared
    displacement since the build ``ref`` into dmax[c], all velocities finite into ok[c]."""
    x, v, w, f, tq = particles
    for c in range(row_split.shape[0] - 1):
        dmax[c], ok[c] = half_kick_and_drift(row_split[c], row_split[c + 1], x, v, w, f, tq, ref, settings.hm,
                                             settings.hw, settings.dt)


@njit(cache=True)
def force_chunks(row_split, particles, base, lists, law, settings, selection, scratch, fbuf, tbuf, stamp, min_rsq):
    """Every chunk's force pass (:func:`chunk_forces`, scratch (n_chunks, 18, BLOCK), buffers
    (n_chunks, N, 3)); chunk c's smallest r² into min_rsq[c]."""
    for c in range(row_split.shape[0] - 1):
        min_rsq[c] = chunk_forces(c, row_split, particles, base, lists, law, settings, selection, scratch[c],
                                  fbuf[c], tbuf[c], stamp)


@njit(cache=True)
def finish_chunks(particles, ref, fbuf, tbuf, row_split, settings, more, dmax, ok):
    """Every chunk's integration (:func:`finish`, buffers 0..c for chunk c), results as
    :func:`kick_chunks`."""
    for c in range(row_split.shape[0] - 1):
        dmax[c], ok[c] = finish(particles, ref, fbuf, tbuf, row_split[c], row_split[c + 1], np.int64(0), c, settings,
                                more)


def run_steps(n_steps, step0, particles, base, lists, law, settings, fbuf, tbuf, row_split):
    """Advance ``n_steps`` steps from step ``step0``: the reference driver.

    Work chunk c (of ``fbuf.shape[0]``, buffers (n_chunks, N, 3)) owns particles
    ``row_split[c]:row_split[c+1]``: their list rows in the force pass and their
    integration. An overlap beyond the limit stops the run after the *next* step (forces
    then stored), in every driver: the threaded ones need not wait for every thread's
    overlap check before integrating. Returns (status, steps done, rebuilds, worst overlap,
    lists, the last force pass's :class:`Selection`). The threaded layer compiles this same
    function with :func:`kick_chunks`, :func:`force_chunks` and :func:`finish_chunks` run on
    threads (``dem_reference.threaded.run_steps_regions``).
    """
    selection, scratch, dmax, ok, min_rsq = driver_scratch(fbuf.shape[0], lists)
    status = STATUS_OK
    steps_done = 0
    n_rebuilds = 0
    worst = 0.0
    overlapped = False
    if n_steps > 0:
        kick_chunks(particles, lists.ref, settings, row_split, dmax, ok)
    for step in range(n_steps):
        stamp = step0 + step + 1
        if not every(ok):
            status = STATUS_NONFINITE
            break
        if largest(dmax) > settings.half_skin_sq:
            lists = rebuild(particles.x, base, lists, settings, stamp - 1)
            selection = new_selection(lists, selection.counts)
            n_rebuilds += 1
        force_chunks(row_split, particles, base, lists, law, settings, selection, scratch, fbuf, tbuf, stamp, min_rsq)
        more = step + 1 < n_steps and not overlapped
        finish_chunks(particles, lists.ref, fbuf, tbuf, row_split, settings, more, dmax, ok)
        steps_done = step + 1
        if overlapped:
            break
        if smallest(min_rsq) < settings.min_rsq_allowed:
            overlapped = True
            worst = settings.diameter - math.sqrt(smallest(min_rsq))
    if overlapped:
        status = STATUS_OVERLAP
    elif status == STATUS_OK and not every(ok):
        status = STATUS_NONFINITE
    return status, steps_done, n_rebuilds, worst, lists, selection


run_steps_serial = njit(cache=True)(run_steps)


@njit(cache=True)
def table_segment(particles, partner, plist, pair, selected, s0, s1, k, is_base, stamp, scratch, table):
    """Rows from k on of the contact ``table`` for the selected entries ``selected[s0:s1]`` of
    one list (flow-flow, or flow-base with ``is_base``), in blocks: gather, the law without
    advancing the histories (those of the last force evaluation, ``last == stamp``, else
    zero), write. Torques and energies only if the table has rows for them. Returns the next
    free row."""
    x, v, w = particles.x, particles.v, particles.w
    ii, jj, shift, hist, last = plist.i, plist.j, plist.shift, plist.hist, plist.last
    ci, cj, cb, force, branch, point, torque, energy = table
    with_extras = energy.shape[0] > 0
    scale = 0.5 if is_base else 1.0
    for b0 in range(s0, s1, BLOCK):
        m = min(BLOCK, s1 - b0)
        for c in range(m):  # gather
            p = selected[b0 + c]
            _gather(x, v, w, partner, ii, jj, shift, hist, p, c, scratch, is_base, last[p] == stamp)
        contact_block_evaluate(pair, scratch, m)
        for c in range(m):  # write the table
            p = selected[b0 + c]
            i = ii[p]
            dx = scratch[DX, c]
            dy = scratch[DY, c]
            dz = scratch[DZ, c]
            ci[k] = i
            cj[k] = jj[p]
            cb[k] = is_base
            force[k, 0] = scratch[FX, c]
            force[k, 1] = scratch[FY, c]
            force[k, 2] = scratch[FZ, c]
            branch[k, 0] = scale * dx
            branch[k, 1] = scale * dy
            branch[k, 2] = scale * dz
            point[k, 0] = x[i, 0] - 0.5 * dx
            point[k, 1] = x[i, 1] - 0.5 * dy
            point[k, 2] = x[i, 2] - 0.5 * dz
            if with_extras:
                torque[k, 0] = scratch[TX, c]
                torque[k, 1] = scratch[TY, c]
                torque[k, 2] = scratch[TZ, c]
                h = (scratch[HX, c], scratch[HY, c], scratch[HZ, c])  # the history evaluated (zero if new)
                energy[k] = pair_energy(pair, (dx, dy, dz), h)
            k += 1
    return k


@njit(cache=True)
def contact_table_into(particles, base, lists, law, settings, stamp, sel, scratch, table, selection, starts):
    """The contact table of the current state into the preallocated ``table`` (at least as
    many rows as list entries); returns the number M of contacts written (rows [0, M)).

    As a step does it: branch-free selection of the touching entries (into ``sel``, scratch
    of at least as many rows as the longer list), then the law in blocks (``scratch``:
    (18, BLOCK)) without advancing the histories. If ``starts`` (n_chunks, 2) has rows, the
    selection is not made here but taken from the last force pass: ``selection`` holds chunk
    c's touching entries of each list from ``starts[c]`` on, ``selection.counts[c]`` of them
    (valid only for the state that pass evaluated); the chunks' segments in order are what
    the selection here would give, so the table is the same."""
    d2 = settings.diameter * settings.diameter
    k = np.int64(0)
    for kind in range(2):
        is_base = kind == 1
        plist = lists.fb if is_base else lists.ff
        partner = base if is_base else particles.x
        pair = law.fb if is_base else law.ff
        if starts.shape[0] == 0:
            nc = select(particles.x, partner, plist, sel, np.int64(0), plist.j.shape[0], d2)
            k = table_segment(particles, partner, plist, pair, sel, np.int64(0), nc, k, is_base, stamp, scratch, table)
            continue
        chosen = selection.fb if is_base else selection.ff
        for c in range(starts.shape[0]):
            s0 = starts[c, kind]
            k = table_segment(particles, partner, plist, pair, chosen, s0, s0 + selection.counts[c, kind], k, is_base,
                              stamp, scratch, table)
    return k


@njit(cache=True)
def contact_table(particles, base, lists, law, settings, stamp):
    """All touching pairs of the current state, forces evaluated at this state without
    advancing the histories (those of the last force evaluation, ``last == stamp``, else
    zero): a :class:`ContactTable` with torques and elastic energies."""
    d2 = settings.diameter * settings.diameter
    sel = np.empty(max(lists.ff.j.shape[0], lists.fb.j.shape[0]), dtype=np.int64)
    m = (select(particles.x, particles.x, lists.ff, sel, np.int64(0), lists.ff.j.shape[0], d2)
         + select(particles.x, base, lists.fb, sel, np.int64(0), lists.fb.j.shape[0], d2))
    table = ContactTable(np.empty(m, dtype=np.int64), np.empty(m, dtype=np.int64), np.empty(m, dtype=np.bool_),
                         np.empty((m, 3)), np.empty((m, 3)), np.empty((m, 3)), np.empty((m, 3)), np.empty(m))
    no_starts = np.empty((0, 2), dtype=np.int64)  # (a global would be read-only: one more specialisation)
    contact_table_into(particles, base, lists, law, settings, stamp, sel, np.empty((N_SCRATCH_ROWS, BLOCK)), table,
                       Selection(sel, sel, no_starts), no_starts)
    return table


@njit(cache=True)
def static_forces(particles, base, lists, law, settings, stamp):
    """Forces and torques of the current state into ``particles.f``/``tq`` without advancing
    the histories (set-up)."""
    table = contact_table(particles, base, lists, law, settings, stamp)
    f, tq = particles.f, particles.tq
    for i in range(f.shape[0]):
        f[i, 0] = settings.mass * settings.gx
        f[i, 1] = settings.mass * settings.gy
        f[i, 2] = settings.mass * settings.gz
        tq[i, 0] = 0.0
        tq[i, 1] = 0.0
        tq[i, 2] = 0.0
    for k in range(table.i.shape[0]):
        i = table.i[k]
        for a in range(3):
            f[i, a] += table.force[k, a]
            tq[i, a] += table.torque[k, a]
            if not table.is_base[k]:
                f[table.j[k], a] -= table.force[k, a]
                tq[table.j[k], a] += table.torque[k, a]


@njit(cache=True)
def max_overlap(x, base, lists, diameter):
    """Largest overlap d − r over the listed pairs (0 if none touches)."""
    min_rsq = diameter * diameter
    for plist, partner in ((lists.ff, x), (lists.fb, base)):
        for p in range(plist.j.shape[0]):
            i = plist.i[p]
            j = plist.j[p]
            dx = x[i, 0] - partner[j, 0] + plist.shift[p, 0]
            dy = x[i, 1] - partner[j, 1] + plist.shift[p, 1]
            dz = x[i, 2] - partner[j, 2]
            min_rsq = min(min_rsq, dx * dx + dy * dy + dz * dz)
    return diameter - math.sqrt(min_rsq)
