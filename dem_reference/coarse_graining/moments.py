"""Binned polynomial moments: the numba kernels behind the coarse graining.

Why moments: every laterally averaged field is a sum Σ q_i K(z − z_i) over particles (or
contact end points) with K one of W1, W1', W1'' or G, all piecewise polynomials with
breakpoints at 0 and ±c (see ``kernels.py``). Split the z axis into bins of size b with
c = K b and the grid points on bin edges; then for a particle in bin j at fractional position
δ, K(z_grid − z_i) at each bin offset is a polynomial of degree ≤ 7 in δ. Hence

    field(z_k) = Σ_s Σ_m T[s, m] M[k − s, m],   M[j, m] = Σ_{i in bin j} q_i δ_i^m

exactly. Per snapshot we only add q_i δ_i^m (8 powers) into bin j — O(N + contacts),
independent of the widths and of the kernel support — and the (linear) time average of
Eq 32 is the sum of these moments; the convolution with the kernel tables is done once, at
the end, for every width.

Contact line integrals (Eqs 10d-e, 15) use
``∫_0^1 W1(z − z_i + s z_ij) ds = [G(z − z_j) − G(z − z_i)]/z_ij``: a charge +Q/z_ij at
z_j and −Q/z_ij at z_i with kernel G, where G = 1 beyond the support is a step histogram
(cumulative sum at the end) — for end points inside the binned range that histogram is
just the δ^0 moment of the G set, so ``steps`` only holds end points below the range.
Flow-flow end points (and the fabric charge of the particle end of base contacts) are
particle centres, so these charges are first summed per particle (``scatter_contacts``) and
deposited once per particle (``gather_particles``): O(M) scalar adds plus O(N) moment
deposits. Near-horizontal segments (|z_ij| < tau) instead add Q at
the midpoint with kernel W1 and Q z_ij²/24 with kernel W1'' (Taylor series), avoiding the
cancellation of the difference quotient.

Layout of the moment buffers (per thread t, bin j, power m, quantity q):

* ``w_moments[t, j, m, q]`` (kernel W1, also W1' for gradients; m < 7), q =
  0 mass, 1-3 momentum m v, 4-9 momentum flux m v v (xx, yy, zz, xy, xz, yz),
  10-12 base force f_ik at the contact point (traction, Eq 12).
* ``s_moments`` (kernel W1) and ``d2_moments`` (kernel W1''; m < 7) for near-horizontal
  segments, ``g_flow`` and ``g_base`` (kernel G, m < 8; quantities 0-14 and 15-23) and
  ``steps[t, j, q]`` (charges of end points below the binned range, all in bin 0): the
  24 contact quantities, q = 0-8 flow-flow f_a r_b (row-major a, b), 9-14 fabric 𝒱 n n (xx, yy, zz,
  xy, xz, yz; flow-flow pairs counted twice as Eq 15 sums over ordered pairs), 15-23
  flow-base f_a a_b.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

__all__ = [
    "N_POWERS",
    "N_POWERS_W",
    "N_PARTICLE_QUANTITIES",
    "N_CONTACT_QUANTITIES",
    "Q_MASS",
    "Q_MOMENTUM",
    "Q_FLUX",
    "Q_TRACTION",
    "C_FLOW",
    "C_BASE",
    "C_FABRIC",
    "N_FLOW_CHARGES",
    "SYMMETRIC_PAIRS",
    "accumulate_snapshot",
    "accumulate_snapshot_serial",
    "scatter_contacts",
    "check_snapshot",
    "accumulate_fluctuations",
    "gather_particles",
    "convolve",
    "convolve_serial",
]

#: Powers of δ kept: 8 for kernel G (degree 7 for Lucy), 7 for W1, W1', W1'' (degree ≤ 6).
N_POWERS = 8
N_POWERS_W = 7
Q_MASS, Q_MOMENTUM, Q_FLUX, Q_TRACTION = 0, 1, 4, 10
N_CONTACT_QUANTITIES = 24
N_PARTICLE_QUANTITIES = 13
# flow-flow stress and fabric first: what most particles carry is contiguous (cache)
C_FLOW, C_FABRIC, C_BASE = 0, 9, 15
#: Per-particle charges of flow-flow end points: stress (0-8) and fabric (9-14).
N_FLOW_CHARGES = 15
#: (a, b) index pairs of the 6 stored components of a symmetric tensor.
SYMMETRIC_PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


@njit(cache=True)
def _locate(z, z_lo, inv_b, nb):
    """Bin index j (−1 below, nb above the binned range) and fractional position δ."""
    t = (z - z_lo) * inv_b
    if not (t >= 0.0):  # also catches NaN
        return -1, 0.0
    j = int(t)
    if j >= nb:
        return nb, 0.0
    return j, t - j


@njit(cache=True)
def _add_moments(buffer, j, delta, values, scale, offset, count):
    """buffer[j, m, offset + q] += scale * values[q] * δ^m for m < buffer.shape[1]."""
    p = scale
    for m in range(buffer.shape[1]):
        for q in range(count):
            buffer[j, m, offset + q] += p * values[q]
        p *= delta


@njit(cache=True)
def check_snapshot(positions, velocities, contact_i, contact_j, is_base, force, branch,
                   tolerance):
    """One pass of input checks; returns (code, index), code 0 if all is well.

    1 non-finite particle data, 2 non-finite contact data, 3 ``i`` out of range,
    4 flow partner ``j`` out of range, 5 flow-flow branch z ≠ z_i − z_j (beyond tolerance).
    """
    n = positions.shape[0]
    for p in range(n):
        for a in range(3):
            if not (np.isfinite(positions[p, a]) and np.isfinite(velocities[p, a])):
                return 1, p
    for k in range(contact_i.shape[0]):
        for a in range(3):
            if not (np.isfinite(force[k, a]) and np.isfinite(branch[k, a])):
                return 2, k
        i = contact_i[k]
        if i < 0 or i >= n:
            return 3, k
        if not is_base[k]:
            j = contact_j[k]
            if j < 0 or j >= n:
                return 4, k
            if abs(positions[i, 2] - branch[k, 2] - positions[j, 2]) > tolerance:
                return 5, k
    return 0, -1


@njit(cache=True)
def _add_endpoint(g_moments, g_offset, steps, step_offset, j, delta, values, scale, count):
    """Charge ``scale * values[:count]`` with kernel G at (bin j, δ)."""
    nb = g_moments.shape[0]
    if j >= nb:
        return  # G(z_grid − z) = 0 at every grid point
    if j < 0:  # G = 1 at every grid point: bin 0 lies below all grid supports
        for q in range(count):
            steps[0, step_offset + q] += scale * values[q]
        return
    # no step entry needed: the step histogram is the δ^0 moment (see ``steps`` above)
    _add_moments(g_moments, j, delta, values, scale, g_offset, count)


@njit(cache=True)
def _contact_values(f, bx, by, bz, base, particle_volume, values):
    """values[0:9] = f_a b_b, values[9:15] = 𝒱 n n (× 2 for a flow-flow pair, Eq 15)."""
    b = (bx, by, bz)
    for a in range(3):
        for c in range(3):
            values[3 * a + c] = f[a] * b[c]
    length2 = bx * bx + by * by + bz * bz
    factor = 0.0
    if length2 > 0.0:
        factor = particle_volume / length2 * (1.0 if base else 2.0)
    values[9] = factor * bx * bx
    values[10] = factor * by * by
    values[11] = factor * bz * bz
    values[12] = factor * bx * by
    values[13] = factor * bx * bz
    values[14] = factor * by * bz


@njit(cache=True)
def scatter_contacts(z, contact_i, contact_j, is_base, force, branch, particle_volume, z_lo,
                     inv_b, small_segment, charges, w_moments, s_moments, d2_moments, g_flow,
                     g_base, steps, start, stop):
    """Contacts [start, stop): flow-flow end-point charges ±Q/z_ij go to
    ``charges[particle, 15]`` (deposited once per particle by ``gather_particles``), as does
    the fabric charge of the particle end of base contacts; their other charges, the
    traction and near-horizontal segments are deposited directly."""
    nb = w_moments.shape[0]
    values = np.empty(15)
    for k in range(start, stop):
        i = contact_i[k]
        zi = z[i]
        bx, by, bz = branch[k, 0], branch[k, 1], branch[k, 2]
        base = is_base[k]
        if not base and abs(bz) >= small_segment:
            # the common case, written out in scalars (it dominates the cost)
            j = contact_j[k]
            inverse = 1.0 / bz
            fx, fy, fz = force[k, 0] * inverse, force[k, 1] * inverse, force[k, 2] * inverse
            length2 = bx * bx + by * by + bz * bz
            fab = 2.0 * particle_volume * inverse / length2 if length2 > 0.0 else 0.0
            ri = charges[i]
            rj = charges[j]
            v = fx * bx
            ri[0] -= v
            rj[0] += v
            v = fx * by
            ri[1] -= v
            rj[1] += v
            v = fx * bz
            ri[2] -= v
            rj[2] += v
            v = fy * bx
            ri[3] -= v
            rj[3] += v
            v = fy * by
            ri[4] -= v
            rj[4] += v
            v = fy * bz
            ri[5] -= v
            rj[5] += v
            v = fz * bx
            ri[6] -= v
            rj[6] += v
            v = fz * by
            ri[7] -= v
            rj[7] += v
            v = fz * bz
            ri[8] -= v
            rj[8] += v
            v = fab * bx * bx
            ri[9] -= v
            rj[9] += v
            v = fab * by * by
            ri[10] -= v
            rj[10] += v
            v = fab * bz * bz
            ri[11] -= v
            rj[11] += v
            v = fab * bx * by
            ri[12] -= v
            rj[12] += v
            v = fab * bx * bz
            ri[13] -= v
            rj[13] += v
            v = fab * by * bz
            ri[14] -= v
            rj[14] += v
            continue
        f = force[k]
        _contact_values(f, bx, by, bz, base, particle_volume, values)
        offset = C_BASE if base else C_FLOW
        z_end = zi - bz  # particle j, or the contact point with the base
        if base:
            jt, dt = _locate(z_end, z_lo, inv_b, nb)
            if 0 <= jt < nb:
                _add_moments(w_moments, jt, dt, f, 1.0, Q_TRACTION, 3)
        if abs(bz) < small_segment:
            jm, dm = _locate(zi - 0.5 * bz, z_lo, inv_b, nb)
            if 0 <= jm < nb:
                _add_moments(s_moments, jm, dm, values, 1.0, offset, 9)
                _add_moments(s_moments, jm, dm, values[9:], 1.0, C_FABRIC, 6)
                scale = bz * bz / 24.0
                _add_moments(d2_moments, jm, dm, values, scale, offset, 9)
                _add_moments(d2_moments, jm, dm, values[9:], scale, C_FABRIC, 6)
            continue
        # base contact: the particle-centre end point joins the particle's other charges
        # (deposited once per particle by ``gather_particles``), the contact point is
        # deposited directly
        inverse = 1.0 / bz
        ri = charges[i]
        for q in range(6):
            ri[C_FABRIC + q] -= inverse * values[9 + q]
        jp, dp = _locate(zi, z_lo, inv_b, nb)
        _add_endpoint(g_base, 0, steps, C_BASE, jp, dp, values, -inverse, 9)
        jp, dp = _locate(z_end, z_lo, inv_b, nb)
        _add_endpoint(g_base, 0, steps, C_BASE, jp, dp, values, inverse, 9)
        _add_endpoint(g_flow, C_FABRIC, steps, C_FABRIC, jp, dp, values[9:], inverse, 6)


@njit(cache=True)
def gather_particles(z, velocity, mass, z_lo, inv_b, charges, w_moments, g_flow, steps,
                     start, stop):
    """Particles [start, stop): mass, momentum and momentum-flux moments (kernel W1) and the
    summed end-point charges of all threads (kernel G); the charges are reset to zero."""
    nb = w_moments.shape[0]
    n_slots = charges.shape[0]
    n_w = w_moments.shape[1]
    n_g = g_flow.shape[1]
    total = np.empty(N_FLOW_CHARGES)
    powers = np.empty(max(n_w, n_g))
    for i in range(start, stop):
        j, delta = _locate(z[i], z_lo, inv_b, nb)
        p = 1.0
        for m in range(powers.shape[0]):
            powers[m] = p
            p *= delta
        if 0 <= j < nb:
            # scalars, not a scratch array: lets LLVM keep them in registers (~30 % faster)
            vx, vy, vz = velocity[i, 0], velocity[i, 1], velocity[i, 2]
            mx, my, mz = mass * vx, mass * vy, mass * vz
            fxx, fyy, fzz = mx * vx, my * vy, mz * vz
            fxy, fxz, fyz = mx * vy, mx * vz, my * vz
            row = w_moments[j]
            for m in range(n_w):
                pm = powers[m]
                row[m, 0] += pm * mass
                row[m, 1] += pm * mx
                row[m, 2] += pm * my
                row[m, 3] += pm * mz
                row[m, 4] += pm * fxx
                row[m, 5] += pm * fyy
                row[m, 6] += pm * fzz
                row[m, 7] += pm * fxy
                row[m, 8] += pm * fxz
                row[m, 9] += pm * fyz
        # the end-point charges summed over the threads' slots (one slot: no inner loop,
        # ~15 % of the deposit); 0.0 + c keeps the sum's bits those of the general loop
        occupied = False
        if n_slots == 1:
            charge = charges[0, i]
            for q in range(N_FLOW_CHARGES):
                acc = 0.0 + charge[q]
                charge[q] = 0.0
                total[q] = acc
                occupied |= acc != 0.0
        else:
            for q in range(N_FLOW_CHARGES):
                acc = 0.0
                for t in range(n_slots):
                    acc += charges[t, i, q]
                    charges[t, i, q] = 0.0
                total[q] = acc
                occupied |= acc != 0.0
        if not occupied or j >= nb:
            continue  # nothing to deposit, or G(z_grid − z) = 0 everywhere
        if j < 0:  # G = 1 at every grid point
            for q in range(N_FLOW_CHARGES):
                steps[0, q] += total[q]
            continue
        # scalars again (registers), as for the particle quantities above
        t0, t1, t2, t3, t4 = total[0], total[1], total[2], total[3], total[4]
        t5, t6, t7, t8, t9 = total[5], total[6], total[7], total[8], total[9]
        t10, t11, t12, t13, t14 = total[10], total[11], total[12], total[13], total[14]
        row = g_flow[j]
        for m in range(n_g):
            pm = powers[m]
            row[m, 0] += pm * t0
            row[m, 1] += pm * t1
            row[m, 2] += pm * t2
            row[m, 3] += pm * t3
            row[m, 4] += pm * t4
            row[m, 5] += pm * t5
            row[m, 6] += pm * t6
            row[m, 7] += pm * t7
            row[m, 8] += pm * t8
            row[m, 9] += pm * t9
            row[m, 10] += pm * t10
            row[m, 11] += pm * t11
            row[m, 12] += pm * t12
            row[m, 13] += pm * t13
            row[m, 14] += pm * t14


@njit(cache=True)
def accumulate_fluctuations(z, fluctuation, mass, z_lo, inv_b, moments):
    """moments[j, m, q] += m v*_a v*_b δ^m (q: xx, yy, zz, xy, xz, yz) for Eq 33.

    ``fluctuation`` (N, 3) is v_i − V(z_i) against a reference velocity profile.
    """
    nb = moments.shape[0]
    values = np.empty(6)
    for i in range(z.shape[0]):
        j, delta = _locate(z[i], z_lo, inv_b, nb)
        if j < 0 or j >= nb:
            continue
        ux, uy, uz = fluctuation[i, 0], fluctuation[i, 1], fluctuation[i, 2]
        values[0] = ux * ux
        values[1] = uy * uy
        values[2] = uz * uz
        values[3] = ux * uy
        values[4] = ux * uz
        values[5] = uy * uz
        _add_moments(moments, j, delta, values, mass, 0, 6)


@njit(parallel=True, cache=True)
def accumulate_snapshot(z, velocity, mass, contact_i, contact_j, is_base, force, branch,
                        particle_volume, z_lo, inv_b, small_segment, charges, w_moments,
                        s_moments, d2_moments, g_flow, g_base, steps):
    """Add one snapshot's moments; thread t owns buffer slot t and fixed index ranges.

    Parameters
    ----------
    z : ndarray, shape (N,)
        Particle heights.
    velocity : ndarray, shape (N, 3)
    mass : float
    contact_i, contact_j : ndarray, shape (M,), int64
        Flow particle, partner (flow index; ignored for base contacts).
    is_base : ndarray, shape (M,), bool
    force, branch : ndarray, shape (M, 3)
        f_ij (on i from j) and r_i − r_j (or a_ik = r_i − c_ik).
    particle_volume : float
        𝒱 = π d³/6 (fabric prefactor).
    z_lo, inv_b : float
        Lower edge of bin 0 and 1 / bin size.
    small_segment : float
        |z_ij| below which the midpoint Taylor series is used.
    charges : ndarray, shape (T, N, 15)
        Zero on entry and on return (scratch for the end-point charges).
    w_moments : ndarray, shape (T, nb, 7, 13)
    s_moments, d2_moments : ndarray, shape (T, nb, 7, 24)
    g_flow, g_base : ndarray, shape (T, nb, 8, 15) and (T, nb, 8, 9)
        Kernel-G moments of contact quantities 0-14 and 15-23 (split: cache locality).
    steps : ndarray, shape (T, nb, 24)
        Updated in place; the result for a given T does not depend on scheduling.
    """
    n_slots = w_moments.shape[0]
    n = z.shape[0]
    m = contact_i.shape[0]
    for t in prange(n_slots):
        scatter_contacts(z, contact_i, contact_j, is_base, force, branch, particle_volume, z_lo,
                         inv_b, small_segment, charges[t], w_moments[t], s_moments[t],
                         d2_moments[t], g_flow[t], g_base[t], steps[t], (m * t) // n_slots,
                         (m * (t + 1)) // n_slots)
    for t in prange(n_slots):
        gather_particles(z, velocity, mass, z_lo, inv_b, charges, w_moments[t], g_flow[t],
                         steps[t], (n * t) // n_slots, (n * (t + 1)) // n_slots)


@njit(cache=True)
def accumulate_snapshot_serial(z, velocity, mass, contact_i, contact_j, is_base, force, branch,
                               particle_volume, z_lo, inv_b, small_segment, charges, w_moments,
                               s_moments, d2_moments, g_flow, g_base, steps):
    """Single-threaded ``accumulate_snapshot`` (same arguments, same slot ranges)."""
    n_slots = w_moments.shape[0]
    n = z.shape[0]
    m = contact_i.shape[0]
    for t in range(n_slots):
        scatter_contacts(z, contact_i, contact_j, is_base, force, branch, particle_volume, z_lo,
                         inv_b, small_segment, charges[t], w_moments[t], s_moments[t],
                         d2_moments[t], g_flow[t], g_base[t], steps[t], (m * t) // n_slots,
                         (m * (t + 1)) // n_slots)
    for t in range(n_slots):
        gather_particles(z, velocity, mass, z_lo, inv_b, charges, w_moments[t], g_flow[t],
                         steps[t], (n * t) // n_slots, (n * (t + 1)) // n_slots)


@njit(cache=True)
def _convolve_rows(moments, table, grid_bins, bins_per_range, out, k):
    K = bins_per_range
    for row in range(2 * K):
        j = grid_bins[k] - (row - (K - 1))
        for m in range(moments.shape[1]):
            coef = table[row, m]
            if coef == 0.0:
                continue
            for q in range(moments.shape[2]):
                out[k, q] += coef * moments[j, m, q]


@njit(cache=True)
def convolve_serial(moments, table, grid_bins, bins_per_range):
    """Single-threaded ``convolve``."""
    out = np.zeros((grid_bins.shape[0], moments.shape[2]))
    for k in range(grid_bins.shape[0]):
        _convolve_rows(moments, table, grid_bins, bins_per_range, out, k)
    return out


@njit(parallel=True, cache=True)
def convolve(moments, table, grid_bins, bins_per_range):
    """field[k, q] = Σ_s Σ_m table[s + K − 1, m] moments[grid_bins[k] − s, m, q].

    Parameters
    ----------
    moments : ndarray, shape (nb, 8, Q)
        Thread-reduced moments.
    table : ndarray, shape (2K, 8)
        ``Kernel.offset_tables``.
    grid_bins : ndarray, shape (n,), int64
        Bin index whose lower edge is grid point k.
    bins_per_range : int
        K = c / b.

    Returns
    -------
    ndarray, shape (n, Q)
    """
    out = np.zeros((grid_bins.shape[0], moments.shape[2]))
    for k in prange(grid_bins.shape[0]):
        _convolve_rows(moments, table, grid_bins, bins_per_range, out, k)
    return out
