"""Snapshot and contact data handed from the DEM to coarse graining (docs/architecture.md)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["Contacts", "Snapshot", "SnapshotView", "SnapshotAccumulator", "read_only"]


def read_only(array: np.ndarray) -> np.ndarray:
    """A read-only view of ``array`` (no copy). The arrays of a :class:`SnapshotView` are
    such views, and kernels given snapshot data take them in that one form: numba compiles a
    kernel once per writability of its array arguments."""
    view = array.view()
    view.flags.writeable = False
    return view


@dataclass(frozen=True)
class Contacts:
    """M contacts, each physical contact exactly once.

    Attributes
    ----------
    i : (M,) int64
        Flowing particle index.
    j : (M,) int64
        Partner: flowing-particle index, or base-particle index where ``is_base``.
    is_base : (M,) bool
        True for contacts with a fixed base particle.
    force : (M, 3) float64
        Force on i from j (f_ij), normal + tangential.
    branch : (M, 3) float64
        r_i − r_j (minimum image) for flow–flow; a_ik = r_i − c_ik for base contacts.
    contact_point : (M, 3) float64
        c_ij in the box frame (x, y may lie outside [0, l) by less than d).
    """

    i: np.ndarray
    j: np.ndarray
    is_base: np.ndarray
    force: np.ndarray
    branch: np.ndarray
    contact_point: np.ndarray

    def __len__(self) -> int:
        return int(self.i.shape[0])


@dataclass(frozen=True)
class Snapshot:
    """State of the flowing particles at one time (copies; safe to keep).

    Attributes
    ----------
    time : float
    positions : (N, 3) float64
        x and y wrapped into [0, lx) × [0, ly).
    velocities : (N, 3) float64
    angular_velocities : (N, 3) float64
    contacts : Contacts
    box : (lx, ly)
    mass : float
        Particle mass m (monodisperse), or a reference mass where ``masses`` is given.
    diameter : float
        Particle diameter d (monodisperse), or a reference diameter where ``diameters`` is
        given.
    masses : (N,) float64 or None
        Per-particle masses m_i of a polydisperse snapshot (None: every particle has
        ``mass``).
    diameters : (N,) float64 or None
        Per-particle diameters d_i of a polydisperse snapshot (None: every particle has
        ``diameter``).
    """

    time: float
    positions: np.ndarray
    velocities: np.ndarray
    angular_velocities: np.ndarray
    contacts: Contacts
    box: tuple[float, float]
    mass: float = 1.0
    diameter: float = 1.0
    masses: np.ndarray | None = None
    diameters: np.ndarray | None = None


@dataclass(frozen=True)
class SnapshotView(Snapshot):
    """A :class:`Snapshot` whose arrays are read-only views of a running ``DEMSystem``.

    Made by ``DEMSystem.snapshot_view()`` for accumulators that consume a snapshot at once
    (``accepts_snapshot_views``): valid only until the system advances, positions not
    wrapped in x, y, particles in the system's internal numbering. The system's invariants
    hold for it (finite state — a step stops on a non-finite or runaway velocity —, contact
    indices in range, flow-flow branch z = z_i − z_j by construction), so a consumer may skip
    re-checking them.
    """


@runtime_checkable
class SnapshotAccumulator(Protocol):
    """Consumer of snapshots (e.g. coarse graining); its state goes into checkpoints."""

    def accumulate(self, snapshot: Snapshot) -> None: ...

    def get_state(self) -> dict[str, np.ndarray]: ...

    def set_state(self, state: dict[str, np.ndarray]) -> None: ...
