"""Momentum balance of coarse-grained DEM data (Eqs 13, 36; Sec. V B).

A small pile (5 × 5 box, N = 150) on the rough base, inclined at θ = 15° (below the arrest
angle θ_1^stop = 17.6°), settled from a random insertion until it is at rest: a steady,
uniform state in exact static balance, so the lithostatic relation must hold at every z
up to the (tiny) residual accelerations.
"""

import math

import numpy as np
import pytest
from scipy.integrate import cumulative_trapezoid

from dem_reference import DEMSystem, insert_flow_particles, make_rough_base
from dem_reference.coarse_graining import CoarseGraining

THETA = math.radians(15.0)
N_FLOW = 150
BOX = (5.0, 5.0)
WIDTHS = (0.05, 1.0)


@pytest.fixture(scope="module")
def settled_pile():
    rng = np.random.default_rng(1)
    base = make_rough_base(BOX, rng)
    flow = insert_flow_particles(N_FLOW, BOX, base, rng, volume_fraction=0.35)
    gravity = (math.sin(THETA), 0.0, -math.cos(THETA))
    # one thread: robust on a loaded machine, and deterministic
    system = DEMSystem(flow, base, BOX, gravity, n_threads=1)
    # falls, piles up and comes to rest: t ≈ 12-20 (KE/N < 1e-8)
    system.run(100_000)
    kinetic = math.inf
    for _ in range(25):
        system.run(10_000)
        kinetic = system.energies()["kinetic"] / N_FLOW
        if kinetic < 1e-8:
            break
    assert kinetic < 1e-7, f"pile did not settle: kinetic energy per particle {kinetic:.3g}"
    cg = CoarseGraining(box=BOX, z_min=-2.0, z_max=9.0, dz=0.01, widths=WIDTHS,
                        theta=THETA)
    snapshots = []
    # the rested pile still rings slowly (base load ±1 % over ~2 time units): averaging over
    # one time unit makes the residual ∂j/∂t = Δj/T negligible (~1e-4 of the load)
    for _ in range(40):
        system.run(250)
        snapshot = system.snapshot()
        snapshots.append(snapshot)
        cg.accumulate(snapshot)
    return cg, snapshots


def weight_per_area():
    return N_FLOW * 1.0 * 1.0 / (BOX[0] * BOX[1])  # N m g / (l_x l_y)


@pytest.mark.parametrize("w", WIDTHS)
def test_traction_integral_carries_the_weight_eq13(settled_pile, w):
    cg, _ = settled_pile
    f = cg.fields(w)
    integral = np.trapezoid(f["traction"], f["z"], axis=0)
    expected = weight_per_area() * np.array([-math.sin(THETA), 0.0, math.cos(THETA)])
    np.testing.assert_allclose(integral, expected, rtol=0, atol=2e-3 * weight_per_area())


@pytest.mark.parametrize("w", WIDTHS)
def test_lithostatic_relation_eq36_at_every_height(settled_pile, w):
    """σ_αz(z) = −∫_z^∞ (ρ g_α + t_α) dz' (architecture.md sign), α = x, y, z."""
    cg, _ = settled_pile
    f = cg.fields(w)
    z = f["z"]
    gravity = np.array([math.sin(THETA), 0.0, -math.cos(THETA)])
    source = f["density"][:, None] * gravity + f["traction"]
    from_top = -cumulative_trapezoid(source[::-1], -z[::-1], axis=0, initial=0)[::-1]
    scale = weight_per_area()
    np.testing.assert_allclose(f["stress"][:, :, 2], from_top, rtol=0, atol=2e-3 * scale)
    # nothing is carried below the base
    below = z < -1.0 - 2 * w
    assert np.allclose(f["stress"][below], 0.0, atol=1e-9 * scale)


def base_contact_top(snapshots):
    """Highest flow-base contact point: t = 0 above it plus the kernel range 2w."""
    return max(float(np.max(s.positions[s.contacts.i[s.contacts.is_base], 2]
                            - s.contacts.branch[s.contacts.is_base, 2])) for s in snapshots)


def test_sigma_zz_at_base_is_the_weight(settled_pile):
    """At the base b (just above the traction layer, w = 0.05 as in Fig 6) σ_zz carries
    N m g cos θ/(l_x l_y), less only the weight of the particles sitting in the hollows of
    the rough base below b (~5 %), which the base supports directly."""
    cg, snapshots = settled_pile
    w = 0.05
    f = cg.fields(w)
    z = f["z"]
    load = weight_per_area() * math.cos(THETA)
    at_b = np.argmin(np.abs(z - (base_contact_top(snapshots) + 2 * w)))
    assert np.abs(f["traction"][at_b:]).max() < 1e-3
    mass_fraction_above = np.trapezoid(f["density"][at_b:], z[at_b:]) / weight_per_area()
    assert 0.9 < mass_fraction_above < 1.0
    assert f["stress"][at_b, 2, 2] == pytest.approx(load * mass_fraction_above, rel=2e-3)


@pytest.mark.parametrize("w", WIDTHS)
def test_bulk_friction_is_tan_theta(settled_pile, w):
    cg, snapshots = settled_pile
    f = cg.fields(w)
    z = f["z"]
    contact_top = base_contact_top(snapshots)
    surface = max(float(s.positions[:, 2].max()) for s in snapshots)
    bulk = (z > contact_top + 2 * w) & (z < surface - 1.0)
    assert bulk.sum() > 100
    friction = -f["stress"][bulk, 0, 2] / f["stress"][bulk, 2, 2]
    np.testing.assert_allclose(friction, math.tan(THETA), rtol=2e-3)
