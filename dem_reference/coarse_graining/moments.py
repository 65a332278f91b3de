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
* ``v_moments[t, j, m, q]`` (kernel W1; polydisperse snapshots only), q = 0 particle volume
  𝒱_i (Eq 6 with each sphere's own volume), 1 particle count (number density).

Polydisperse snapshots pass per-particle arrays where a monodisperse one passes a scalar:
``mass`` (m_i) and ``particle_volume`` (𝒱_i), and a ``v_moments`` buffer instead of None.
``per_particle`` and ``contact_volume`` resolve this at compile time (numba ``overload``), so
the scalar specialisation is the monodisperse arithmetic unchanged. The fabric of a contact
uses 𝒱_i + 𝒱_j for a flow-flow pair (the ordered pairs ij and ji of Eq 15, each with its own
particle's volume) and 𝒱_i for a base contact.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange, types
from numba.extending import overload

from ..simd import (add_scaled, add_values, prefetch, subtract_scaled, subtract_values, take_and_add,
                    take_and_clear)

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
    "N_VOLUME_QUANTITIES",
    "PREFETCH_CONTACTS",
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
#: Quantities of the polydisperse buffer ``v_moments``: particle volume, particle count.
N_VOLUME_QUANTITIES = 2
#: How many contacts ahead ``scatter_contacts`` prefetches the charge rows it will update.
PREFETCH_CONTACTS = 16
#: (a, b) index pairs of the 6 stored components of a symmetric tensor.
SYMMETRIC_PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


def per_particle(value, i):
    """``value[i]`` for a per-particle array, ``value`` for a scalar shared by all."""
    return value[i] if isinstance(value, np.ndarray) else value


@overload(per_particle, inline="always")
def _per_particle(value, i):
    if isinstance(value, types.Array):
        return lambda value, i: value[i]
    return lambda value, i: value


def contact_volume(volume, i, j, base):
    """The volume that weighs a contact's fabric, halved for a flow-flow pair (which counts
    twice): 𝒱_i for a base contact, (𝒱_i + 𝒱_j)/2 for a flow-flow pair; a scalar 𝒱 as is."""
    if not isinstance(volume, np.ndarray):
        return volume
    return volume[i] if base else 0.5 * (volume[i] + volume[j])


@overload(contact_volume, inline="always")
def _contact_volume(volume, i, j, base):
    if isinstance(volume, types.Array):
        def impl(volume, i, j, base):
            if base:
                return volume[i]
            return 0.5 * (volume[i] + volume[j])
        return impl
    return lambda volume, i, j, base: volume


def _slot(buffer, t):
    """Thread slot ``t`` of a buffer, or None for an absent (None) buffer."""
    return None if buffer is None else buffer[t]


@overload(_slot, inline="always")
def _slot_impl(buffer, t):
    if isinstance(buffer, types.NoneType):
        return lambda buffer, t: None
    return lambda buffer, t: buffer[t]


def _deposit_volume(v_moments, j, powers, volume):
    """Polydisperse only: add 𝒱_i δ^m and δ^m to ``v_moments[j]``."""


@overload(_deposit_volume, inline="always")
def _deposit_volume_impl(v_moments, j, powers, volume):
    if isinstance(v_moments, types.NoneType):
        return lambda v_moments, j, powers, volume: None

    def impl(v_moments, j, powers, volume):
        for m in range(v_moments.shape[1]):
            v_moments[j, m, 0] += powers[m] * volume
            v_moments[j, m, 1] += powers[m]
    return impl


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
def _add_moments(buffer, j, delta, values, scale, offset):
    """buffer[j, m, offset + q] += (scale δ^m) * values[q] for m < buffer.shape[1].

    ``values`` is a tuple of floats; the update of a row is one SIMD operation (``simd``),
    bit-identical to the scalar loop.
    """
    n_powers, n_quantities = buffer.shape[1], buffer.shape[2]
    row = (j * n_powers) * n_quantities + offset
    p = scale
    for m in range(n_powers):
        add_scaled(buffer, row + m * n_quantities, p, values)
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
def _contact_values(fx, fy, fz, bx, by, bz, base, particle_volume):
    """(f_a b_b (row-major a, b), 𝒱 n n (xx, yy, zz, xy, xz, yz) × 2 for a flow-flow pair,
    Eq 15) as two tuples."""
    stress = (fx * bx, fx * by, fx * bz, fy * bx, fy * by, fy * bz, fz * bx, fz * by, fz * bz)
    length2 = bx * bx + by * by + bz * bz
    factor = 0.0
    if length2 > 0.0:
        factor = particle_volume / length2 * (1.0 if base else 2.0)
    fabric = (factor * bx * bx, factor * by * by, factor * bz * bz, factor * bx * by,
              factor * bx * bz, factor * by * bz)
    return stress, fabric


@njit(cache=True)
def scatter_contacts(z, contact_i, contact_j, is_base, force, branch, particle_volume, z_lo,
                     inv_b, small_segment, charges, w_moments, s_moments, d2_moments, g_flow,
                     g_base, steps, start, stop):
    """Contacts [start, stop): flow-flow end-point charges ±Q/z_ij go to
    ``charges[particle, 15]`` (deposited once per particle by ``gather_particles``), as does
    the fabric charge of the particle end of base contacts; their other charges, the
    traction and near-horizontal segments are deposited directly."""
    nb = w_moments.shape[0]
    n_charges = charges.shape[1]
    for k in range(start, stop):
        ahead = k + PREFETCH_CONTACTS
        if ahead < stop:
            # charge rows of random particles, evicted by the DEM steps between snapshots:
            # asked for early
            prefetch(charges, contact_i[ahead] * n_charges, n_charges)
            if not is_base[ahead]:
                prefetch(charges, contact_j[ahead] * n_charges, n_charges)
        i = contact_i[k]
        zi = z[i]
        bx, by, bz = branch[k, 0], branch[k, 1], branch[k, 2]
        base = is_base[k]
        if not base and abs(bz) >= small_segment:
            # the common case: 15 charges −Q/z_ij on particle i and +Q/z_ij on j
            j = contact_j[k]
            inverse = 1.0 / bz
            fx, fy, fz = force[k, 0] * inverse, force[k, 1] * inverse, force[k, 2] * inverse
            length2 = bx * bx + by * by + bz * bz
            fab = (2.0 * contact_volume(particle_volume, i, j, False) * inverse / length2
                   if length2 > 0.0 else 0.0)
            values = (fx * bx, fx * by, fx * bz, fy * bx, fy * by, fy * bz, fz * bx, fz * by,
                      fz * bz, fab * bx * bx, fab * by * by, fab * bz * bz, fab * bx * by,
                      fab * bx * bz, fab * by * bz)
            subtract_values(charges, i * n_charges, values)
            add_values(charges, j * n_charges, values)
            continue
        fx, fy, fz = force[k, 0], force[k, 1], force[k, 2]
        stress, fabric = _contact_values(fx, fy, fz, bx, by, bz, base,
                                         contact_volume(particle_volume, i, contact_j[k], base))
        offset = C_BASE if base else C_FLOW
        z_end = zi - bz  # particle j, or the contact point with the base
        if base:
            jt, dt = _locate(z_end, z_lo, inv_b, nb)
            if 0 <= jt < nb:
                _add_moments(w_moments, jt, dt, (fx, fy, fz), 1.0, np.int64(Q_TRACTION))
        if abs(bz) < small_segment:
            jm, dm = _locate(zi - 0.5 * bz, z_lo, inv_b, nb)
            if 0 <= jm < nb:
                _add_moments(s_moments, jm, dm, stress, 1.0, offset)
                _add_moments(s_moments, jm, dm, fabric, 1.0, np.int64(C_FABRIC))
                scale = bz * bz / 24.0
                _add_moments(d2_moments, jm, dm, stress, scale, offset)
                _add_moments(d2_moments, jm, dm, fabric, scale, np.int64(C_FABRIC))
            continue
        # base contact: the particle-centre end point joins the particle's other charges
        # (deposited once per particle by ``gather_particles``), the contact point is
        # deposited directly
        inverse = 1.0 / bz
        subtract_scaled(charges, i * n_charges + C_FABRIC, inverse, fabric)
        # kernel G at both ends: moments inside the binned range; below it G = 1 at every
        # grid point (bin 0 lies below all grid supports: ``steps``); above it G = 0.
        # Written out: through a helper with these branches (array arguments) numba keeps
        # reference counting (atomic increfs and decrefs) per call on this per-contact path
        jp, dp = _locate(zi, z_lo, inv_b, nb)
        if 0 <= jp < nb:
            _add_moments(g_base, jp, dp, stress, -inverse, np.int64(0))
        elif jp < 0:
            add_scaled(steps, C_BASE, -inverse, stress)
        jp, dp = _locate(z_end, z_lo, inv_b, nb)
        if 0 <= jp < nb:
            _add_moments(g_base, jp, dp, stress, inverse, np.int64(0))
            _add_moments(g_flow, jp, dp, fabric, inverse, np.int64(C_FABRIC))
        elif jp < 0:
            add_scaled(steps, C_BASE, inverse, stress)
            add_scaled(steps, C_FABRIC, inverse, fabric)


@njit(cache=True, inline="always")
def _take_charges(charges, i):
    """(Σ_t charges[t, i] as 0.0 + slot 0 + slot 1 + ..., any non-zero), zeroing them."""
    n_slots, n_particles = charges.shape[0], charges.shape[1]
    charge, occupied = take_and_clear(charges, i * N_FLOW_CHARGES, N_FLOW_CHARGES)
    for t in range(1, n_slots):
        charge, occupied = take_and_add(charges, (t * n_particles + i) * N_FLOW_CHARGES, charge)
    return charge, occupied


@njit(cache=True)
def gather_particles(z, velocity, mass, particle_volume, z_lo, inv_b, charges, w_moments,
                     g_flow, steps, v_moments, start, stop):
    """Particles [start, stop): mass, momentum and momentum-flux moments (kernel W1) and the
    summed end-point charges of all threads (kernel G); the charges are reset to zero.
    Polydisperse (``v_moments`` not None): also the volume and count moments."""
    nb, n_w, n_wq = w_moments.shape
    n_slots = charges.shape[0]
    n_g, n_gq = g_flow.shape[1], g_flow.shape[2]
    powers = np.empty(max(n_w, n_g))
    for i in range(start, stop):
        j, delta = _locate(z[i], z_lo, inv_b, nb)
        p = 1.0
        for m in range(powers.shape[0]):
            powers[m] = p
            p *= delta
        if 0 <= j < nb:
            # scalars and a tuple, not a scratch array: registers, one SIMD update per row
            vx, vy, vz = velocity[i, 0], velocity[i, 1], velocity[i, 2]
            mi = per_particle(mass, i)
            mx, my, mz = mi * vx, mi * vy, mi * vz
            quantities = (mi, mx, my, mz, mx * vx, my * vy, mz * vz, mx * vy, mx * vz,
                          my * vz)
            row = (j * n_w) * n_wq + Q_MASS
            for m in range(n_w):
                add_scaled(w_moments, row + m * n_wq, powers[m], quantities)
            _deposit_volume(v_moments, j, powers, per_particle(particle_volume, i))
        # the end-point charges summed over the threads' slots (0.0 + slot 0 + slot 1 + ...)
        # and reset, each slot one SIMD read
        if n_slots == 1:
            charge, occupied = take_and_clear(charges, i * N_FLOW_CHARGES, N_FLOW_CHARGES)
        else:  # (inlined by numba; written here, the slot loop slowed the one-slot case a little)
            charge, occupied = _take_charges(charges, i)
        if not occupied or j >= nb:
            continue  # nothing to deposit, or G(z_grid − z) = 0 everywhere
        if j < 0:  # G = 1 at every grid point
            add_values(steps, 0, charge)
            continue
        row = (j * n_g) * n_gq
        for m in range(n_g):
            add_scaled(g_flow, row + m * n_gq, powers[m], charge)


@njit(cache=True)
def accumulate_fluctuations(z, fluctuation, mass, z_lo, inv_b, moments):
    """moments[j, m, q] += m v*_a v*_b δ^m (q: xx, yy, zz, xy, xz, yz) for Eq 33.

    ``fluctuation`` (N, 3) is v_i − V(z_i) against a reference velocity profile; ``mass``
    a scalar or per-particle masses (N,).
    """
    nb = moments.shape[0]
    for i in range(z.shape[0]):
        j, delta = _locate(z[i], z_lo, inv_b, nb)
        if j < 0 or j >= nb:
            continue
        ux, uy, uz = fluctuation[i, 0], fluctuation[i, 1], fluctuation[i, 2]
        _add_moments(moments, j, delta, (ux * ux, uy * uy, uz * uz, ux * uy, ux * uz, uy * uz),
                     per_particle(mass, i), np.int64(0))


@njit(parallel=True, cache=True)
def accumulate_snapshot(z, velocity, mass, contact_i, contact_j, is_base, force, branch,
                        particle_volume, z_lo, inv_b, small_segment, charges, w_moments,
                        s_moments, d2_moments, g_flow, g_base, steps, v_moments):
    """Add one snapshot's moments; thread t owns buffer slot t and fixed index ranges.

    Parameters
    ----------
    z : ndarray, shape (N,)
        Particle heights.
    velocity : ndarray, shape (N, 3)
    mass : float or ndarray, shape (N,)
        Particle mass m, or per-particle masses m_i (polydisperse).
    contact_i, contact_j : ndarray, shape (M,), int64
        Flow particle, partner (flow index; ignored for base contacts).
    is_base : ndarray, shape (M,), bool
    force, branch : ndarray, shape (M, 3)
        f_ij (on i from j) and r_i − r_j (or a_ik = r_i − c_ik).
    particle_volume : float or ndarray, shape (N,)
        𝒱 = π d³/6 (fabric prefactor), or per-particle volumes 𝒱_i (polydisperse).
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
    v_moments : ndarray, shape (T, nb, 7, 2), or None
        Polydisperse: volume and count moments; None for a monodisperse snapshot.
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
        gather_particles(z, velocity, mass, particle_volume, z_lo, inv_b, charges, w_moments[t],
                         g_flow[t], steps[t], _slot(v_moments, t), (n * t) // n_slots,
                         (n * (t + 1)) // n_slots)


@njit(cache=True)
def accumulate_snapshot_serial(z, velocity, mass, contact_i, contact_j, is_base, force, branch,
                               particle_volume, z_lo, inv_b, small_segment, charges, w_moments,
                               s_moments, d2_moments, g_flow, g_base, steps, v_moments):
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
        gather_particles(z, velocity, mass, particle_volume, z_lo, inv_b, charges, w_moments[t],
                         g_flow[t], steps[t], _slot(v_moments, t), (n * t) // n_slots,
                         (n * (t + 1)) // n_slots)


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
        _convolve_rows(moments, table, grid_bins, bins_per_range, out, np.int64(k))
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
        # (np.int64: the unsigned prange index would compile a second specialisation)
        _convolve_rows(moments, table, grid_bins, bins_per_range, out, np.int64(k))
    return out
