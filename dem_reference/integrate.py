"""Velocity Verlet for translation and rotation (numba), as LAMMPS ``fix nve/sphere``.

One step Δt with h = Δt/2, force F and torque T (moment of inertia I = m d²/10)::

    v += h F/m ;  ω += h T/I          (first half kick, forces of the previous step)
    x += Δt v                          (drift)
    F, T = forces(x, v, ω)             (velocities at the half step, as in LAMMPS)
    v += h F/m ;  ω += h T/I          (second half kick)

The rotation uses the same half-step scheme as the translation (LAMMPS ``fix nve/sphere``);
the paper mentions an Euler step for the rotation, which differs at O(Δt) per step in ω
only. Spheres need no orientation. Each function works on a particle range [lo, hi) so
that a thread can own one range.
"""

from __future__ import annotations

from numba import njit

__all__ = ["half_kick", "half_kick_and_drift"]

# Any |v| or |ω| component above this is treated as a blow-up (also catches NaN/inf).
VELOCITY_LIMIT = 1e12


@njit(cache=True)
def half_kick(lo, hi, v, w, f, tq, h_over_m, h_over_inertia):
    """v += h F/m, ω += h T/I on particles [lo, hi); returns False on a non-finite velocity."""
    ok = True
    for i in range(lo, hi):
        for a in range(3):
            v[i, a] += h_over_m * f[i, a]
            w[i, a] += h_over_inertia * tq[i, a]
            if not (abs(v[i, a]) < VELOCITY_LIMIT and abs(w[i, a]) < VELOCITY_LIMIT):
                ok = False
    return ok


@njit(cache=True)
def half_kick_and_drift(lo, hi, x, v, w, f, tq, ref, h_over_m, h_over_inertia, dt):
    """First half kick and drift on [lo, hi).

    Returns ``(max_sq_displacement_since_ref, ok)`` where ``ref`` (N, 3) holds the
    positions at the last neighbour-list build.
    """
    ok = True
    dmax = 0.0
    for i in range(lo, hi):
        d2 = 0.0
        for a in range(3):
            v[i, a] += h_over_m * f[i, a]
            w[i, a] += h_over_inertia * tq[i, a]
            if not (abs(v[i, a]) < VELOCITY_LIMIT and abs(w[i, a]) < VELOCITY_LIMIT):
                ok = False
            x[i, a] += dt * v[i, a]
            e = x[i, a] - ref[i, a]
            d2 += e * e
        dmax = max(dmax, d2)
    return dmax, ok

