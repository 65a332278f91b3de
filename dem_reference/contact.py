"""Contact forces of many pairs at once, for any contact law (numba).

The law itself is one function of scalars per law (:mod:`dem_reference.laws`; the paper's
spring–dashpot law is :mod:`dem_reference.laws.linear`), inlined into the kernels here:
the SIMD block kernel that the time step uses (:func:`contact_block`), the same block
without advancing the histories for snapshots and energies (:func:`contact_block_evaluate`)
and a single pair (:func:`contact_force`, a block of one, for tests).

Contact point and torques: all particles have the same diameter, so the contact point is
the middle of the overlap, c = r_j + d/2 = r_i − d/2 with d = r_i − r_j, and the torque on
either particle is ``(c − r_centre) × F`` = −½ d × f_t (the same vector on i and j, which
makes the total angular momentum exactly conserved). LAMMPS uses the lever arm d/2 instead
of r/2, a relative difference δ/d ~ 1e-4 in dense flow. Accordingly the rotational part of
the contact velocity is ``d × (ω_i + ω_j)/2``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .laws import pair_force
from .laws import linear  # noqa: F401  (registers the paper's law)

__all__ = ["contact_force", "contact_block", "contact_block_evaluate", "N_SCRATCH_ROWS"]

# Rows of the per-thread scratch block of the block kernels.
DX, DY, DZ, VX, VY, VZ, WX, WY, WZ, HX, HY, HZ, FX, FY, FZ, TX, TY, TZ = range(18)
N_SCRATCH_ROWS = 18


@njit(inline="always")
def _block(pair, s, m, update):
    for c in range(m):
        f, t, h = pair_force(pair, (s[DX, c], s[DY, c], s[DZ, c]), (s[VX, c], s[VY, c], s[VZ, c]),
                             (s[WX, c], s[WY, c], s[WZ, c]), (s[HX, c], s[HY, c], s[HZ, c]), update)
        if update:
            s[HX, c], s[HY, c], s[HZ, c] = h
        s[FX, c], s[FY, c], s[FZ, c] = f
        s[TX, c], s[TY, c], s[TZ, c] = t


# error_model="numpy": a division by zero gives inf instead of raising, which removes the
# branch that keeps LLVM from vectorising the loop. No fast-math flags: fused multiply-adds
# chosen by LLVM depend on the target CPU, and the trajectory must not.
@njit(cache=True, error_model="numpy")
def contact_block(pair, s, m):
    """The law with ``update=True`` on ``m`` contacts at once (SIMD: the loop has no branches).

    ``pair``: the law's constants for this kind of pair (``params.pair_parameters``). ``s`` is
    an (18, B) scratch array with rows DX..HZ as inputs (d, v_i − v_j, (ω_i + ω_j)/2, ξ) and
    rows HX..HZ, FX..TZ as outputs (new ξ, force on i, torque).
    """
    _block(pair, s, m, True)


@njit(cache=True, error_model="numpy")
def contact_block_evaluate(pair, s, m):
    """The law with ``update=False`` on ``m`` contacts: rows DX..HZ inputs (ξ the stored
    history), rows FX..TZ outputs; rows HX..HZ are left unchanged."""
    _block(pair, s, m, False)


@njit(cache=True)
def contact_force(pair, d, v, w, hist, p, update):
    """Force on i and torque on each particle of one touching pair.

    Parameters
    ----------
    pair : NamedTuple
        The law's constants for this kind of pair, ``params.pair_parameters(base, time_step)``.
    d, v, w : 3-tuples of float
        r_i − r_j (periodic image applied, |d| < diameter), v_i − v_j, (ω_i + ω_j)/2 (for a
        fixed base partner ω_j = 0).
    hist : (M, 3) float64
        Tangential history ξ of each pair; row ``p`` is read and, if ``update``, advanced by
        one step (increment, projection, truncation) in place.
    update : bool
        Advance the history (dynamics) or only evaluate (snapshots, energies).

    Returns
    -------
    fx, fy, fz, tx, ty, tz : float
        Force on i from j (the force on j is its negative) and the torque on i, which is
        also the torque on j.
    """
    s = np.empty((N_SCRATCH_ROWS, 1))  # a block of one: the kernels' own code
    s[DX, 0], s[DY, 0], s[DZ, 0] = d
    s[VX, 0], s[VY, 0], s[VZ, 0] = v
    s[WX, 0], s[WY, 0], s[WZ, 0] = w
    s[HX, 0], s[HY, 0], s[HZ, 0] = hist[p, 0], hist[p, 1], hist[p, 2]
    if update:
        contact_block(pair, s, s.shape[1])
        hist[p, 0], hist[p, 1], hist[p, 2] = s[HX, 0], s[HY, 0], s[HZ, 0]
    else:
        contact_block_evaluate(pair, s, s.shape[1])
    return s[FX, 0], s[FY, 0], s[FZ, 0], s[TX, 0], s[TY, 0], s[TZ, 0]
