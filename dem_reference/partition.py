"""Linked cells and Verlet neighbour lists with a skin, periodic in x and y (numba).

Two half lists in CSR form, both indexed by the flowing particle ``i``:

* flow–flow: row ``i`` holds partners ``j > i`` (each pair once), and
* flow–base: row ``i`` holds base particles ``b`` (base–base pairs are never needed).

Each entry carries the periodic shift ``S = (S_x, S_y)`` so that the separation is
``r_i − r_j + S``; positions are wrapped into the box only when the list is rebuilt and the
shifts stay valid between rebuilds. A pair closer than ``cutoff = d + skin`` at build time
is listed; the list stays complete while no particle has moved more than ``skin/2``.

Boxes with fewer than three cells per periodic direction are handled by visiting each
distinct (cell, image) combination once, so the same particle may appear with two
different shifts (two distinct periodic contacts) when ``l < 2·cutoff``. The only
requirement is ``l > cutoff`` in x and y (no particle can reach its own image).
The build is serial and its output order depends only on the input: deterministic. Its rows
are independent: :func:`scan_rows` scans a chunk of them, :func:`assemble_chunks` joins the
chunks into the serial build's lists (the persistent driver of ``DEMSystem`` scans the
chunks on its threads).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = [
    "NeighbourList",
    "assemble_chunks",
    "build_neighbour_list",
    "cell_grid",
    "chunk_scratch",
    "scan_chunk",
    "scan_rows",
    "check_box_for_cutoff",
    "row_index",
    "transfer_history",
    "wrap_positions_inplace",
]

# Upper bound on the number of cells, relative to the number of particles, so that a
# particle thrown far above the flow cannot make the grid huge.
_MAX_CELLS_PER_PARTICLE = 4


def check_box_for_cutoff(box: tuple[float, float], cutoff: float) -> None:
    """Reject boxes in which a particle could reach its own periodic image."""
    lx, ly = box
    for name, length in (("lx", lx), ("ly", ly)):
        if not length > cutoff:
            raise ValueError(
                f"box {name}={length} is too small: the periodic length must exceed the "
                f"neighbour cutoff d + skin = {cutoff} (minimum box {cutoff} x {cutoff})"
            )


@njit(cache=True)
def wrap_positions_inplace(x, lx, ly):
    """Wrap x, y of ``x`` (N, 3) into [0, lx) × [0, ly) in place."""
    for i in range(x.shape[0]):
        xi = x[i, 0] - lx * math.floor(x[i, 0] / lx)
        if xi >= lx or xi < 0.0:
            xi = 0.0
        x[i, 0] = xi
        yi = x[i, 1] - ly * math.floor(x[i, 1] / ly)
        if yi >= ly or yi < 0.0:
            yi = 0.0
        x[i, 1] = yi


@njit(cache=True)
def cell_grid(x, base, lx, ly, cutoff):
    """Linked cells of the flowing and base particles: (ncx, ncy, ncz, cell of each particle
    (N + Nb,), CSR start of each cell, items (particle indices, base ones as N + b))."""
    n = x.shape[0]
    nb = base.shape[0]
    ntot = n + nb
    ncx = max(1, int(math.floor(lx / cutoff)))
    ncy = max(1, int(math.floor(ly / cutoff)))
    zmin = np.inf
    zmax = -np.inf
    for i in range(n):
        zmin = min(zmin, x[i, 2])
        zmax = max(zmax, x[i, 2])
    for b in range(nb):
        zmin = min(zmin, base[b, 2])
        zmax = max(zmax, base[b, 2])
    zrange = zmax - zmin
    ncz = max(1, int(math.floor(zrange / cutoff)))
    max_cells = _MAX_CELLS_PER_PARTICLE * ntot + 64
    if ncx * ncy * ncz > max_cells:
        ncz = max(1, max_cells // (ncx * ncy))
    hx = lx / ncx
    hy = ly / ncy
    hz = zrange / ncz if zrange > 0.0 else 1.0
    ncell = ncx * ncy * ncz
    cell_of = np.empty(ntot, dtype=np.int64)
    counts = np.zeros(ncell + 1, dtype=np.int64)
    for k in range(ntot):
        if k < n:
            px = x[k, 0]
            py = x[k, 1]
            pz = x[k, 2]
        else:
            px = base[k - n, 0]
            py = base[k - n, 1]
            pz = base[k - n, 2]
        cx = min(max(int(px / hx), 0), ncx - 1)
        cy = min(max(int(py / hy), 0), ncy - 1)
        cz = min(max(int((pz - zmin) / hz), 0), ncz - 1)
        c = (cz * ncy + cy) * ncx + cx
        cell_of[k] = c
        counts[c + 1] += 1
    for c in range(ncell):
        counts[c + 1] += counts[c]
    fill = counts[:-1].copy()
    items = np.empty(ntot, dtype=np.int64)
    for k in range(ntot):  # ascending k within each cell: deterministic order
        c = cell_of[k]
        items[fill[c]] = k
        fill[c] += 1
    return ncx, ncy, ncz, cell_of, counts, items


@njit(cache=True)
def scan_rows(x, base, geometry, grid, r0, r1, fill_mode, out):
    """Count (fill_mode False) or fill (True) rows r0..r1-1 of the two half lists into the
    arrays ``out`` = (ff_off, ff_j, ff_shift, fb_off, fb_j, fb_shift), whose entries start
    with row r0's first entry (``ff_off[i]`` relative to it for i in [r0, r1)); ``geometry`` =
    (lx, ly, cutoff), ``grid`` from ``cell_grid``. Returns the true counts. Rows are
    independent, so chunks of rows can be scanned by different threads (:func:`scan_chunk`).

    In fill mode entries beyond the capacity of ``ff_j``/``fb_j`` are counted, not stored.
    """
    lx, ly, cutoff = geometry
    ff_off, ff_j, ff_shift, fb_off, fb_j, fb_shift = out
    n = x.shape[0]
    ncx, ncy, ncz, cell_of, start, items = grid
    rc2 = cutoff * cutoff
    nff = 0
    nfb = 0
    for i in range(r0, r1):
        c = cell_of[i]
        cx = c % ncx
        cy = (c // ncx) % ncy
        cz = c // (ncx * ncy)
        if fill_mode:
            ff_off[i] = nff
            fb_off[i] = nfb
        for dz in range(-1, 2):
            zc = cz + dz
            if zc < 0 or zc >= ncz:
                continue
            for dy in range(-1, 2):
                yc = cy + dy
                sy = 0.0
                if yc < 0:
                    yc += ncy
                    sy = ly
                elif yc >= ncy:
                    yc -= ncy
                    sy = -ly
                for dx in range(-1, 2):
                    xc = cx + dx
                    sx = 0.0
                    if xc < 0:
                        xc += ncx
                        sx = lx
                    elif xc >= ncx:
                        xc -= ncx
                        sx = -lx
                    cell = (zc * ncy + yc) * ncx + xc
                    for q in range(start[cell], start[cell + 1]):
                        k = items[q]
                        if k < n:
                            # branch-free: k > i and the distance are coin flips for the branch
                            # predictor; the entry is written at nff and kept by counting it
                            ddx = x[i, 0] - x[k, 0] + sx
                            ddy = x[i, 1] - x[k, 1] + sy
                            ddz = x[i, 2] - x[k, 2]
                            keep = (k > i) & (ddx * ddx + ddy * ddy + ddz * ddz < rc2)
                            if fill_mode and nff < ff_j.shape[0]:
                                ff_j[nff] = k
                                ff_shift[nff, 0] = sx
                                ff_shift[nff, 1] = sy
                            nff += keep
                        else:
                            b = k - n
                            ddx = x[i, 0] - base[b, 0] + sx
                            ddy = x[i, 1] - base[b, 1] + sy
                            ddz = x[i, 2] - base[b, 2]
                            if ddx * ddx + ddy * ddy + ddz * ddz < rc2:
                                if fill_mode and nfb < fb_j.shape[0]:
                                    fb_j[nfb] = b
                                    fb_shift[nfb, 0] = sx
                                    fb_shift[nfb, 1] = sy
                                nfb += 1
    return nff, nfb


@njit(cache=True)
def _scan(x, base, lx, ly, cutoff, fill_mode, ff_off, ff_j, ff_shift, fb_off, fb_j, fb_shift):
    """Count (fill_mode False) or fill (True) the two half lists; returns the true counts."""
    n = x.shape[0]
    grid = cell_grid(x, base, lx, ly, cutoff)
    lists = (ff_off, ff_j, ff_shift, fb_off, fb_j, fb_shift)
    nff, nfb = scan_rows(x, base, (lx, ly, cutoff), grid, np.int64(0), n, fill_mode, lists)
    if fill_mode:
        ff_off[n] = nff
        fb_off[n] = nfb
    return nff, nfb


@njit(cache=True)
def _sort_rows(off, jj, shift):
    # Sort each row by (j, shift) so the list order does not depend on the cell grid
    # (which depends on z-extent): insertion sort, rows are short.
    n = off.shape[0] - 1
    for i in range(n):
        a = off[i]
        b = off[i + 1]
        for p in range(a + 1, b):
            kj = jj[p]
            k0 = shift[p, 0]
            k1 = shift[p, 1]
            q = p - 1
            while q >= a and (
                jj[q] > kj
                or (jj[q] == kj and (shift[q, 0] > k0 or (shift[q, 0] == k0 and shift[q, 1] > k1)))
            ):
                jj[q + 1] = jj[q]
                shift[q + 1, 0] = shift[q, 0]
                shift[q + 1, 1] = shift[q, 1]
                q -= 1
            jj[q + 1] = kj
            shift[q + 1, 0] = k0
            shift[q + 1, 1] = k1


@njit(cache=True)
def build_neighbour_list(x, base, lx, ly, cutoff):
    """Build both half lists for wrapped positions.

    Parameters
    ----------
    x : (N, 3) float64
        Flowing-particle positions, x and y already wrapped into the box.
    base : (Nb, 3) float64
        Fixed base-particle positions, wrapped.
    lx, ly : float
        Periodic lengths; both must exceed ``cutoff``.
    cutoff : float
        d + skin.

    Returns
    -------
    ff_off (N+1,), ff_j (M,), ff_shift (M, 2), fb_off (N+1,), fb_j (Mb,), fb_shift (Mb, 2)
        CSR rows per flowing particle; rows sorted by partner index then shift.
    """
    n = x.shape[0]
    nb = base.shape[0]
    ff_off = np.zeros(n + 1, dtype=np.int64)
    fb_off = np.zeros(n + 1, dtype=np.int64)
    # One pass into generous capacities (a dense packing has ~4 half-list partners per
    # particle at cutoff 1.2 d); a second, exact pass only if they overflow.
    cap_ff = 8 * n + 64
    cap_fb = 8 * min(n, 4 * nb + 16) + 64
    ff_j = np.empty(cap_ff, dtype=np.int64)
    ff_shift = np.empty((cap_ff, 2), dtype=np.float64)
    fb_j = np.empty(cap_fb, dtype=np.int64)
    fb_shift = np.empty((cap_fb, 2), dtype=np.float64)
    nff, nfb = _scan(x, base, lx, ly, cutoff, True, ff_off, ff_j, ff_shift, fb_off, fb_j, fb_shift)
    if nff > cap_ff or nfb > cap_fb:
        ff_j = np.empty(nff, dtype=np.int64)
        ff_shift = np.empty((nff, 2), dtype=np.float64)
        fb_j = np.empty(nfb, dtype=np.int64)
        fb_shift = np.empty((nfb, 2), dtype=np.float64)
        _scan(x, base, lx, ly, cutoff, True, ff_off, ff_j, ff_shift, fb_off, fb_j, fb_shift)
    ff_j = ff_j[:nff].copy()
    ff_shift = ff_shift[:nff].copy()
    fb_j = fb_j[:nfb].copy()
    fb_shift = fb_shift[:nfb].copy()
    _sort_rows(ff_off, ff_j, ff_shift)
    _sort_rows(fb_off, fb_j, fb_shift)
    return ff_off, ff_j, ff_shift, fb_off, fb_j, fb_shift


@njit(cache=True)
def chunk_scratch(n, n_base, n_chunks):
    """Work arrays for scanning ``n`` rows in ``n_chunks`` chunks of equal numbers of particles
    (scanning a row costs about the same everywhere) with :func:`scan_rows`.

    Returns the tuple ``scan`` of :func:`scan_chunk` and :func:`assemble_chunks`: (split
    (n_chunks + 1,) row bounds, cap (n_chunks + 1, 2) cumulative capacities (flow-flow,
    flow-base; per chunk as :func:`build_neighbour_list`'s first pass), scratch flow-flow
    partners and shifts, scratch flow-base partners and shifts, ff_off and fb_off (n + 1,)
    zeros, counts (n_chunks, 2) zeros).
    """
    if n_chunks < 1:
        raise ValueError("n_chunks must be at least 1")
    split = np.empty(n_chunks + 1, dtype=np.int64)
    for c in range(n_chunks + 1):
        split[c] = (n * c) // n_chunks
    cap = np.zeros((n_chunks + 1, 2), dtype=np.int64)
    for c in range(n_chunks):
        rows = split[c + 1] - split[c]
        cap[c + 1, 0] = cap[c, 0] + 8 * rows + 64
        cap[c + 1, 1] = cap[c, 1] + 8 * min(rows, 4 * n_base + 16) + 64
    return (split, cap, np.empty(cap[n_chunks, 0], dtype=np.int64), np.empty((cap[n_chunks, 0], 2)),
            np.empty(cap[n_chunks, 1], dtype=np.int64), np.empty((cap[n_chunks, 1], 2)),
            np.zeros(n + 1, dtype=np.int64), np.zeros(n + 1, dtype=np.int64), np.zeros((n_chunks, 2), dtype=np.int64))


@njit(cache=True)
def scan_chunk(x, base, geometry, grid, scan, c):
    """Fill chunk c's rows into its share of the scratch ``scan`` of :func:`chunk_scratch`
    (its scratch slices from ``cap[c]`` on, its counts into ``counts[c]``); the chunks are
    independent (one per thread)."""
    split, cap, tmp_j, tmp_shift, tmp_bj, tmp_bshift, ff_off, fb_off, counts = scan
    a, b, p, q = cap[c, 0], cap[c, 1], cap[c + 1, 0], cap[c + 1, 1]
    counts[c, 0], counts[c, 1] = scan_rows(x, base, geometry, grid, split[c], split[c + 1], True,
                                           (ff_off, tmp_j[a:p], tmp_shift[a:p], fb_off, tmp_bj[b:q], tmp_bshift[b:q]))


@njit(cache=True)
def assemble_chunks(x, base, geometry, scan):
    """The lists of :func:`build_neighbour_list` from chunks of rows scanned separately by
    :func:`scan_chunk` into the arrays ``scan`` of :func:`chunk_scratch` (chunk c into the
    scratch arrays from ``cap[c]`` on, ``counts[c]`` entries, offsets relative to its first
    entry in ``ff_off``/``fb_off``): concatenated and sorted, entry for entry the serial
    build (a row does not depend on other rows). If a chunk overflowed its capacity the
    serial build is run instead."""
    lx, ly, cutoff = geometry
    split, cap, tmp_j, tmp_shift, tmp_bj, tmp_bshift, ff_off, fb_off, counts = scan
    n = x.shape[0]
    n_chunks = split.shape[0] - 1
    for c in range(n_chunks):
        if counts[c, 0] > cap[c + 1, 0] - cap[c, 0] or counts[c, 1] > cap[c + 1, 1] - cap[c, 1]:
            return build_neighbour_list(x, base, lx, ly, cutoff)
    n_ff = 0
    n_fb = 0
    for c in range(n_chunks):
        n_ff += counts[c, 0]
        n_fb += counts[c, 1]
    ff_j = np.empty(n_ff, dtype=np.int64)
    ff_shift = np.empty((n_ff, 2), dtype=np.float64)
    fb_j = np.empty(n_fb, dtype=np.int64)
    fb_shift = np.empty((n_fb, 2), dtype=np.float64)
    first_ff = 0
    first_fb = 0
    for c in range(n_chunks):
        for i in range(split[c], split[c + 1]):
            ff_off[i] += first_ff
            fb_off[i] += first_fb
        ff_j[first_ff:first_ff + counts[c, 0]] = tmp_j[cap[c, 0]:cap[c, 0] + counts[c, 0]]
        ff_shift[first_ff:first_ff + counts[c, 0]] = tmp_shift[cap[c, 0]:cap[c, 0] + counts[c, 0]]
        fb_j[first_fb:first_fb + counts[c, 1]] = tmp_bj[cap[c, 1]:cap[c, 1] + counts[c, 1]]
        fb_shift[first_fb:first_fb + counts[c, 1]] = tmp_bshift[cap[c, 1]:cap[c, 1] + counts[c, 1]]
        first_ff += counts[c, 0]
        first_fb += counts[c, 1]
    ff_off[n] = first_ff
    fb_off[n] = first_fb
    _sort_rows(ff_off, ff_j, ff_shift)
    _sort_rows(fb_off, fb_j, fb_shift)
    return ff_off, ff_j, ff_shift, fb_off, fb_j, fb_shift


@njit(cache=True)
def transfer_history(old, new, x_old, x_new, order, flow_partners, partner_old, partner_new, lx, ly, valid_stamp):
    """Carry tangential history of touching pairs from the old list into the new one.

    ``old`` and ``new`` are :class:`~dem_reference.state.PairList` s; ``new.hist`` and
    ``new.last`` are filled here. An old entry is alive if ``old.last == valid_stamp`` (it
    touched at the last force evaluation). New particle ``a`` is old particle ``order[a]``
    (the identity at a plain rebuild). A new entry is the same physical contact when its
    partner agrees and its x-y separation, evaluated with the pre-wrap positions ``x_old``
    (old numbering) and the old shift, agrees (to less than half a box) with the separation
    from ``x_new`` and the new shift; ``partner_old``/``partner_new`` are the partner
    positions (flow array or base array). For flow-flow lists after a renumbering
    (``flow_partners``) partners are renumbered too and a half-list pair may change rows: an
    entry (a, b) is first looked for as (order[a], order[b]) in old row order[a], then as
    (order[b], order[a]) in old row order[b], whose tangential spring is then negated
    (ξ_ba = −ξ_ab: the relative velocity changes sign). Base partners keep their index.
    Entries without a match get zero history and ``last = -1`` (never touched).
    """
    old_off, old_j, old_shift, old_hist, old_last = old.off, old.j, old.shift, old.hist, old.last
    new_off, new_j, new_shift, new_hist, new_last = new.off, new.j, new.shift, new.hist, new.last
    n = new_off.shape[0] - 1
    for a in range(n):
        i = order[a]
        for p in range(new_off[a], new_off[a + 1]):
            new_hist[p, 0] = 0.0
            new_hist[p, 1] = 0.0
            new_hist[p, 2] = 0.0
            new_last[p] = -1
            b = new_j[p]
            j = order[b] if flow_partners else b
            sx = x_new[a, 0] - partner_new[b, 0] + new_shift[p, 0]
            sy = x_new[a, 1] - partner_new[b, 1] + new_shift[p, 1]
            found = False
            for q in range(old_off[i], old_off[i + 1]):
                if old_j[q] != j or old_last[q] != valid_stamp:
                    continue
                ox = x_old[i, 0] - partner_old[j, 0] + old_shift[q, 0]
                oy = x_old[i, 1] - partner_old[j, 1] + old_shift[q, 1]
                if abs(ox - sx) < 0.5 * lx and abs(oy - sy) < 0.5 * ly:
                    new_hist[p, 0] = old_hist[q, 0]
                    new_hist[p, 1] = old_hist[q, 1]
                    new_hist[p, 2] = old_hist[q, 2]
                    new_last[p] = old_last[q]
                    found = True
                    break
            if found or not flow_partners:
                continue
            for q in range(old_off[j], old_off[j + 1]):  # the pair was listed from j's side
                if old_j[q] != i or old_last[q] != valid_stamp:
                    continue
                ox = x_old[j, 0] - x_old[i, 0] + old_shift[q, 0]
                oy = x_old[j, 1] - x_old[i, 1] + old_shift[q, 1]
                if abs(ox + sx) < 0.5 * lx and abs(oy + sy) < 0.5 * ly:
                    new_hist[p, 0] = -old_hist[q, 0]
                    new_hist[p, 1] = -old_hist[q, 1]
                    new_hist[p, 2] = -old_hist[q, 2]
                    new_last[p] = old_last[q]
                    break


@njit(cache=True)
def row_index(off):
    """Row (flowing particle) of each CSR entry: (M,) int64 from offsets (N+1,)."""
    n = off.shape[0] - 1
    rows = np.empty(off[n], dtype=np.int64)
    for i in range(n):
        for p in range(off[i], off[i + 1]):
            rows[p] = i
    return rows


class NeighbourList:
    """Python-side convenience wrapper: the half lists of one configuration.

    Parameters
    ----------
    positions : (N, 3) array
        Flowing particles (wrapped internally; the input is not modified).
    base_positions : (Nb, 3) array
        Fixed base particles.
    box : (lx, ly)
        Periodic lengths.
    cutoff : float
        Pairs closer than this are listed.

    Attributes
    ----------
    flow_pairs : (M, 2) int64
        ``(i, j)`` with ``i < j``, one row per listed periodic pair.
    flow_shifts : (M, 2) float64
        Shift S with separation ``r_i − r_j + S`` (wrapped positions).
    base_pairs : (Mb, 2) int64
        ``(i, b)`` flowing particle and base particle.
    base_shifts : (Mb, 2) float64
    """

    def __init__(self, positions, base_positions, box, cutoff: float):
        from .space import validate_box, wrap

        lx, ly = validate_box(box)
        if not (math.isfinite(cutoff) and cutoff > 0):
            raise ValueError(f"cutoff must be a finite length > 0, got {cutoff!r}")
        check_box_for_cutoff((lx, ly), cutoff)
        x = wrap(np.asarray(positions, dtype=np.float64).reshape(-1, 3), (lx, ly))
        base = wrap(np.asarray(base_positions, dtype=np.float64).reshape(-1, 3), (lx, ly))
        ff_off, ff_j, ff_shift, fb_off, fb_j, fb_shift = build_neighbour_list(x, base, lx, ly, float(cutoff))
        rows_ff = np.repeat(np.arange(x.shape[0]), np.diff(ff_off))
        rows_fb = np.repeat(np.arange(x.shape[0]), np.diff(fb_off))
        self.positions = x
        self.base_positions = base
        self.flow_pairs = np.stack([rows_ff, ff_j], axis=1)
        self.flow_shifts = ff_shift
        self.base_pairs = np.stack([rows_fb, fb_j], axis=1)
        self.base_shifts = fb_shift
