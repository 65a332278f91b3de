"""Coarse-grained fields on hand-made particle and contact data (Sec. III, V A)."""

import h5py
import numba
import numpy as np
import pytest

from dem_reference.coarse_graining import HEAVISIDE, LUCY, CoarseGraining, CoarseGrainingParams
from dem_reference.snapshot import Contacts, Snapshot, SnapshotAccumulator
from naive import cg_snapshot_fields, cg_time_average


def make_snapshot(positions, velocities, i, j, is_base, force, branch, box, time=0.0, mass=1.0):
    positions = np.asarray(positions, float)
    branch = np.asarray(branch, float).reshape(-1, 3)
    i = np.asarray(i, np.int64)
    contacts = Contacts(i=i, j=np.asarray(j, np.int64), is_base=np.asarray(is_base, bool),
                        force=np.asarray(force, float).reshape(-1, 3), branch=branch,
                        contact_point=np.zeros_like(branch))
    return Snapshot(time=time, positions=positions, velocities=np.asarray(velocities, float),
                    angular_velocities=np.zeros_like(positions), contacts=contacts,
                    box=tuple(box), mass=mass)


def random_snapshot(rng, n=10, m=14, box=(3.0, 2.0), z_range=(0.0, 2.5), time=0.0, mass=1.0):
    """Random particles; contacts between random pairs (branch = r_i − r_j, exactly
    horizontal and nearly horizontal ones included) and with base points below."""
    x = np.column_stack([rng.uniform(0, box[0], n), rng.uniform(0, box[1], n),
                         rng.uniform(*z_range, n)])
    v = rng.normal(size=(n, 3))
    i = rng.integers(0, n, m)
    j = (i + rng.integers(1, n, m)) % n
    is_base = np.zeros(m, bool)
    is_base[: m // 3] = True
    # a flat contact and a nearly flat one exercise the small-segment path
    x[j[-1], 2] = x[i[-1], 2]
    x[j[-2], 2] = x[i[-2], 2] - 1e-7
    branch = x[i] - x[j]
    branch[is_base] = rng.normal(0, 0.3, (is_base.sum(), 3)) + [0, 0, 0.4]
    force = rng.normal(size=(m, 3))
    return make_snapshot(x, v, i, j, is_base, force, branch, box, time, mass)


def test_matches_direct_sum_reference_over_two_snapshots():
    rng = np.random.default_rng(11)
    box = (3.0, 2.0)
    snaps = [random_snapshot(rng, box=box, time=t) for t in (0.0, 0.5)]
    z = np.arange(-1.5, 4.0 + 1e-9, 0.25)
    cg = CoarseGraining(box=box, z_min=-1.5, z_max=4.0, dz=0.25, widths=(0.05, 1.0))
    for s in snaps:
        cg.accumulate(s)
    for w in (0.05, 1.0):
        ours = cg.fields(w)
        reference = cg_time_average([cg_snapshot_fields(s.positions, s.velocities, s.contacts,
                                                        box, z, w) for s in snaps])
        scale = {key: np.abs(val).max() for key, val in reference.items()}
        for key in ("density", "momentum_density", "momentum_flux", "contact_stress",
                    "base_contact_stress", "traction", "fabric", "kinetic_stress"):
            np.testing.assert_allclose(ours[key], reference[key], rtol=0,
                                       atol=1e-8 * scale[key], err_msg=f"{key}, w={w}")
        occupied = reference["density"] > 1e-6 * scale["density"]
        np.testing.assert_allclose(ours["velocity"][occupied], reference["velocity"][occupied],
                                   rtol=1e-6, atol=1e-9)
        assert np.isnan(ours["velocity"][reference["density"] == 0]).all()


@pytest.mark.parametrize("w", (0.05, 1.0))
@pytest.mark.parametrize("kernel", ("lucy", "heaviside"))
def test_mass_and_contact_sum_rules(w, kernel):
    """∫ρ dz = N m/(l_x l_y) and ∫σ^c dz = Σ f r/(l_x l_y) for any width (fine grid)."""
    rng = np.random.default_rng(5)
    box = (4.0, 3.0)
    snap = random_snapshot(rng, n=40, m=60, box=box, z_range=(0, 3), mass=1.7)
    dz = 0.005 if w < 0.1 else 0.02
    cg = CoarseGraining(box=box, z_min=-4, z_max=7, dz=dz, widths=(w,), kernel=kernel,
                        mass=1.7, descriptors=False)
    cg.accumulate(snap)
    f = cg.fields(w)
    area = box[0] * box[1]
    mass = np.trapezoid(f["density"], f["z"])
    # trapezoid error: O(h^5) for Lucy's smooth W1, O(h^2) for Heaviside's kinked one
    rel = 1e-6 if kernel == "lucy" else 3e-4
    assert mass == pytest.approx(40 * 1.7 / area, rel=rel)
    fr = np.einsum("ka,kb->ab", snap.contacts.force, snap.contacts.branch) / area
    np.testing.assert_allclose(np.trapezoid(f["contact_stress"], f["z"], axis=0), fr,
                               atol=rel * np.abs(fr).max())
    base = snap.contacts.is_base
    np.testing.assert_allclose(np.trapezoid(f["traction"], f["z"], axis=0),
                               snap.contacts.force[base].sum(axis=0) / area, atol=rel * 10)


@pytest.mark.parametrize("kernel", [LUCY, HEAVISIDE], ids=lambda k: k.name)
@pytest.mark.parametrize("w", (0.05, 0.5, 1.0))
def test_exact_momentum_balance_identity(kernel, w):
    """For any contact forces, ∂σ^c_αz/∂z = −(1/A) Σ_i F_iα W1(z − z_i) + t_α exactly, i.e.
    σ^c_αz(z) = (1/A) Σ_i F_iα [1 − G(z − z_i)] − (1/A) Σ_base f_α [1 − G(z − c_z)]."""
    rng = np.random.default_rng(8)
    box = (2.0, 2.5)
    snap = random_snapshot(rng, n=30, m=70, box=box)
    cg = CoarseGraining(box=box, z_min=-3, z_max=6, dz=0.05, widths=(w,), kernel=kernel.name,
                        descriptors=False)
    cg.accumulate(snap)
    f = cg.fields(w)
    z = f["z"]
    c = snap.contacts
    net = np.zeros((snap.positions.shape[0], 3))
    np.add.at(net, c.i, c.force)
    np.add.at(net, c.j[~c.is_base], -c.force[~c.is_base])
    area = box[0] * box[1]
    expected = np.zeros((z.size, 3))
    for zi, F in zip(snap.positions[:, 2], net):
        expected += np.outer(1 - kernel.w1_antiderivative(z - zi, w), F) / area
    for k in np.flatnonzero(c.is_base):
        contact_z = snap.positions[c.i[k], 2] - c.branch[k, 2]
        expected -= np.outer(1 - kernel.w1_antiderivative(z - contact_z, w), c.force[k]) / area
    np.testing.assert_allclose(f["contact_stress"][:, :, 2], expected, rtol=0,
                               atol=1e-10 * np.abs(expected).max())


def static_column(n=5, box=(1.0, 1.0)):
    """n spheres stacked on a base sphere, each contact carrying the weight above it (g = 1)."""
    x = np.column_stack([np.zeros(n), np.zeros(n), 0.5 + np.arange(n)])
    i = np.arange(n)
    j = np.concatenate([[0], np.arange(n - 1)])  # base particle 0, then the particle below
    is_base = np.zeros(n, bool)
    is_base[0] = True
    force = np.column_stack([np.zeros(n), np.zeros(n), n - np.arange(n, dtype=float)])
    branch = np.tile([0.0, 0.0, 1.0], (n, 1))
    branch[0] = [0.0, 0.0, 0.5]  # centre minus contact point with the base
    return make_snapshot(x, np.zeros((n, 3)), i, j, is_base, force, branch, box)


@pytest.mark.parametrize("w", (0.05, 1.0))
def test_static_column_contact_stress_equals_weight(w):
    n, box = 5, (1.2, 0.8)
    snap = static_column(n, box)
    cg = CoarseGraining(box=box, z_min=-2.5, z_max=8, dz=0.05, widths=(w,))
    cg.accumulate(snap)
    f = cg.fields(w)
    z, area = f["z"], box[0] * box[1]
    sigma_zz = f["contact_stress"][:, 2, 2]
    # lithostatic: σ_zz(z) = g ∫_z^∞ ρ dz' − ∫_z^∞ t_z dz' (exact antiderivatives)
    weight_above = sum(1 - LUCY.w1_antiderivative(z - zi, w) for zi in snap.positions[:, 2])
    traction_above = n * (1 - LUCY.w1_antiderivative(z - 0.0, w))
    # σ_zz ≤ 5.2 from ≤ 10 kernel terms, each within ≲ 2e-14 relative (the offset tables):
    # ≲ 1e-13 (seen: 2e-14)
    np.testing.assert_allclose(sigma_zz, (weight_above - traction_above) / area, atol=1e-12)
    if w == 0.05:
        for k in range(1, n):  # the contact between particles k-1 and k carries n - k
            for at in (k - 0.25, k, k + 0.25):
                assert sigma_zz[np.isclose(z, at)] == pytest.approx((n - k) / area, rel=1e-12)
        assert np.allclose(sigma_zz[(z < -0.1) | (z > n - 0.4)], 0.0, atol=1e-12)
        assert sigma_zz[np.isclose(z, 0.25)] == pytest.approx(n / area, rel=1e-12)
        assert np.allclose(f["contact_stress"][:, :2, :], 0) and np.allclose(
            f["contact_stress"][:, :, :2], 0)
    else:  # Eq 13: the traction integral is the base load (grid fine relative to c = 2)
        assert np.trapezoid(f["traction"][:, 2], z) == pytest.approx(n / area, rel=1e-6)


def shear_flow_snapshots(rng, n_snapshots, n=3000, box=(10.0, 10.0), height=30.0,
                         shear_rate=1.0, thermal=0.1):
    """Uniform random particles in a slab with u = γ̇ z plus Gaussian thermal velocities."""
    out = []
    for t in range(n_snapshots):
        x = np.column_stack([rng.uniform(0, box[0], n), rng.uniform(0, box[1], n),
                             rng.uniform(0, height, n)])
        v = rng.normal(0, thermal, (n, 3))
        v[:, 0] += shear_rate * x[:, 2]
        out.append(make_snapshot(x, v, [], [], [], np.zeros((0, 3)), np.zeros((0, 3)), box,
                                 time=float(t)))
    return out


def test_eq34_removes_w2_growth_of_kinetic_stress_and_bulk_density_agrees():
    rng = np.random.default_rng(2)
    widths = (0.05, 0.5, 1.0)
    shear_rate, thermal, height, n, box = 1.0, 0.1, 30.0, 3000, (10.0, 10.0)
    cg = CoarseGraining(box=box, z_min=0, z_max=height, dz=0.05, widths=widths)
    for s in shear_flow_snapshots(rng, 150, n, box, height, shear_rate, thermal):
        cg.accumulate(s)
    bulk = None
    density = n / (box[0] * box[1] * height)
    results = {}
    for w in widths:
        f = cg.fields(w)
        bulk = (f["z"] > 5) & (f["z"] < height - 5)
        results[w] = {key: f[key][bulk].mean(axis=0) for key in
                      ("density", "kinetic_stress", "reduced_kinetic_stress", "shear_rate",
                       "shear_rate_analytic", "granular_temperature",
                       "reduced_granular_temperature")}
    for w in widths:
        r = results[w]
        assert r["density"] == pytest.approx(density, rel=0.01)  # w = 0.05 and w = 1 agree
        assert r["shear_rate"] == pytest.approx(shear_rate, rel=0.02)
        assert r["shear_rate_analytic"] == pytest.approx(shear_rate, rel=0.02)
        thermal_stress = density * thermal**2
        # the scale-dependent part ρ γ̇² w²/3 of σ^k_xx (Sec. V A)
        growth = density * shear_rate**2 * w**2 / 3
        assert r["kinetic_stress"][0, 0] == pytest.approx(thermal_stress + growth, rel=0.05)
        assert r["reduced_kinetic_stress"][0, 0] == pytest.approx(thermal_stress, rel=0.05)
        for a in (1, 2):  # no shear-induced growth in the other normal components
            assert r["kinetic_stress"][a, a] == pytest.approx(thermal_stress, rel=0.05)
        assert r["reduced_granular_temperature"] == pytest.approx(thermal**2, rel=0.05)
    assert results[1.0]["kinetic_stress"][0, 0] > 10 * results[0.05]["kinetic_stress"][0, 0]


def test_shear_rate_analytic_equals_derivative_of_velocity_profile():
    rng = np.random.default_rng(4)
    snap = shear_flow_snapshots(rng, 1, n=400, box=(4.0, 4.0), height=6.0)[0]
    cg = CoarseGraining(box=(4, 4), z_min=0, z_max=6, dz=0.01, widths=(1.0,), descriptors=False)
    cg.accumulate(snap)
    f = cg.fields(1.0)
    inner = slice(5, -5)
    np.testing.assert_allclose(f["shear_rate_analytic"][inner], f["shear_rate"][inner],
                               rtol=1e-4, atol=1e-4)


def test_streaming_state_roundtrip_and_compute(tmp_path):
    rng = np.random.default_rng(9)
    box = (3.0, 2.0)
    snaps = [random_snapshot(rng, box=box, time=0.1 * t) for t in range(3)]
    kwargs = dict(box=box, z_min=-2, z_max=5, dz=0.05, widths=(0.05, 1.0))
    full = CoarseGraining(**kwargs)
    for s in snaps:
        full.accumulate(s)
    first = CoarseGraining(**kwargs)
    first.accumulate(snaps[0])
    assert isinstance(first, SnapshotAccumulator)
    state = first.get_state()
    with h5py.File(tmp_path / "checkpoint.h5", "w") as f:  # as a checkpoint would store it
        for key, value in state.items():
            f[key] = value
    with h5py.File(tmp_path / "checkpoint.h5") as f:
        state = {key: f[key][()] for key in f}
    resumed = CoarseGraining(**kwargs)
    resumed.set_state(state)
    for s in snaps[1:]:
        resumed.accumulate(s)
    assert resumed.n_snapshots == 3
    # the same sums, continued from a state stored and read back exactly, regrouped at most:
    # values ≲ 10, ≲ 10 eps relative
    for w in (0.05, 1.0):
        a, b = full.fields(w), resumed.fields(w)
        for key in ("density", "contact_stress", "kinetic_stress", "fabric"):
            np.testing.assert_allclose(a[key], b[key], rtol=1e-12, atol=1e-13)
    single = full.compute(snaps[1])
    assert full.n_snapshots == 3
    alone = CoarseGraining(**kwargs)
    alone.accumulate(snaps[1])
    np.testing.assert_allclose(single.width(1.0)["stress"], alone.fields(1.0)["stress"],
                               rtol=1e-12, atol=1e-13)
    prov = full.profiles(provenance={"seed": 3}).provenance
    assert prov["n_snapshots"] == 3 and prov["seed"] == 3
    assert prov["snapshot_interval"] == pytest.approx(0.1)
    # a checkpoint of the earlier layout (one g_moments, full step histogram) still resumes
    from dem_reference.coarse_graining.accumulator import _OLD_CONTACT_ORDER

    order = _OLD_CONTACT_ORDER
    g = np.concatenate([state["g_flow_moments"], state["g_base_moments"]], axis=2)
    old = {k: v for k, v in state.items()
           if k not in ("w_moments", "s_moments", "g_flow_moments", "g_base_moments")}
    old["w_moments"] = np.concatenate([state["w_moments"], state["s_moments"][:, :, order]],
                                      axis=2)
    old["d2_moments"] = state["d2_moments"][:, :, order]
    old["g_moments"] = g[:, :, order]
    old["steps"] = (state["steps"] + g[:, 0, :])[:, order]
    upgraded = CoarseGraining(**kwargs)
    upgraded.set_state(old)
    # (the old layout's sums, regrouped: values ≲ 10 within ≲ 10 eps)
    for s in snaps[1:]:
        upgraded.accumulate(s)
    np.testing.assert_allclose(upgraded.fields(1.0)["contact_stress"],
                               full.fields(1.0)["contact_stress"], rtol=1e-12, atol=1e-12)
    other = CoarseGraining(**{**kwargs, "widths": (0.05,)})
    with pytest.raises(ValueError, match="different configuration"):
        other.set_state(state)
    with pytest.raises(ValueError, match="missing"):
        resumed.set_state({"config": state["config"]})


def test_added_states_equal_one_accumulation_over_all_snapshots():
    """Ensemble averaging by summed states (add_state): three accumulations of 2, 1 and 2
    snapshots give the profiles of one accumulation over all five, ratios included."""
    rng = np.random.default_rng(21)
    box = (3.0, 2.0)
    kwargs = dict(box=box, z_min=-2, z_max=5, dz=0.05, widths=(0.05, 1.0))
    groups = [[random_snapshot(rng, box=box, time=t) for t in times]
              for times in ((10.0, 10.5), (3.0,), (7.0, 7.25))]
    whole = CoarseGraining(**kwargs)
    states = []
    for group in groups:
        part = CoarseGraining(**kwargs)
        for snapshot in group:
            whole.accumulate(snapshot)
            part.accumulate(snapshot)
        states.append(part.get_state())
    merged = CoarseGraining(**kwargs)
    for state in states:
        merged.add_state(state)
    restored = CoarseGraining(**kwargs)
    restored.set_state(merged.get_state())
    assert merged.n_snapshots == restored.n_snapshots == 5
    assert merged.n_accumulations == restored.n_accumulations == 3
    for w in (0.05, 1.0):
        a, b = whole.fields(w), restored.fields(w)
        # the same sums in another grouping: values ≲ 10 agree within a few eps of the largest
        for key in ("density", "momentum_density", "contact_stress", "kinetic_stress", "stress",
                    "fabric", "traction"):
            np.testing.assert_allclose(b[key], a[key], rtol=0, atol=1e-12 * np.abs(a[key]).max(),
                                       err_msg=f"{key}, w={w}")
        occupied = a["density"] > 1e-6 * a["density"].max()
        for key in ("velocity", "granular_temperature"):
            np.testing.assert_allclose(b[key][occupied], a[key][occupied], rtol=1e-9, atol=1e-12,
                                       err_msg=f"{key}, w={w}")
    prov = restored.profiles().provenance
    # the windows' lengths summed (0.5 + 0 + 0.25), spacing over the 5 − 3 gaps inside them
    assert prov["n_accumulations"] == 3 and prov["n_snapshots"] == 5
    assert prov["averaging_window"] == pytest.approx(0.75)
    assert prov["snapshot_interval"] == pytest.approx(0.375)
    assert (prov["time_first"], prov["time_last"]) == (3.0, 10.5)
    assert "n_accumulations" not in whole.profiles().provenance
    with pytest.raises(ValueError, match="several accumulations"):
        merged.accumulate(groups[0][0])
    with pytest.raises(ValueError, match="different configuration"):
        CoarseGraining(**{**kwargs, "dz": 0.1}).add_state(states[0])
    with pytest.raises(ValueError, match="holds no snapshot"):
        merged.add_state(CoarseGraining(**kwargs).get_state())
    fewer = CoarseGraining(**kwargs)
    fewer.accumulate(random_snapshot(rng, n=9, box=box))
    with pytest.raises(ValueError, match="9 flow particles, this accumulation 10"):
        merged.add_state(fewer.get_state())


def test_derived_fields_are_consistent():
    rng = np.random.default_rng(6)
    box = (3.0, 2.0)
    cg = CoarseGraining(box=box, z_min=-1, z_max=4, dz=0.05, widths=(1.0,))
    cg.accumulate(random_snapshot(rng, n=30, m=60, box=box))
    f = cg.fields(1.0)
    ok = f["density"] > 1e-3
    np.testing.assert_allclose(f["volume_fraction"], f["density"] * np.pi / 6)
    np.testing.assert_allclose(f["stress"], f["contact_stress"] + f["reduced_kinetic_stress"])
    np.testing.assert_allclose(f["pressure"], np.trace(f["stress"], axis1=1, axis2=2) / 3)
    np.testing.assert_allclose(f["stress_pressure"][ok], f["pressure"][ok], rtol=1e-10)
    np.testing.assert_allclose(f["coordination_number"][ok],
                               np.trace(f["fabric"][ok], axis1=1, axis2=2)
                               / f["volume_fraction"][ok])
    np.testing.assert_allclose(f["granular_temperature"][ok],
                               np.trace(f["kinetic_stress"][ok], axis1=1, axis2=2)
                               / (3 * f["density"][ok]))
    p = f["pressure"]
    good = ok & (p > 0) & np.isfinite(f["shear_rate"])
    np.testing.assert_allclose(f["inertial_number"][good],
                               f["shear_rate"][good] * np.sqrt(6 / np.pi / p[good]))
    assert np.isnan(f["inertial_number"][~ok]).all()


def test_bad_configuration_and_snapshots():
    with pytest.raises(ValueError, match="box lx must be > 0"):
        CoarseGraining(box=(0, 1), z_min=0, z_max=1)
    with pytest.raises(ValueError, match="z_max must exceed z_min"):
        CoarseGraining(box=(1, 1), z_min=1, z_max=0)
    with pytest.raises(ValueError, match="multiple of dz"):
        CoarseGraining(box=(1, 1), z_min=0, z_max=1.01, dz=0.05)
    with pytest.raises(ValueError, match="not commensurate"):
        CoarseGraining(box=(1, 1), z_min=0, z_max=1, widths=(0.05 * np.pi,))
    with pytest.raises(ValueError, match="width w must be > 0"):
        CoarseGraining(box=(1, 1), z_min=0, z_max=1, widths=(-1.0,))
    with pytest.raises(ValueError, match="unknown kernel"):
        CoarseGraining(box=(1, 1), z_min=0, z_max=1, kernel="gauss")
    with pytest.raises(ValueError, match="theta must be in radians"):
        CoarseGraining(box=(1, 1), z_min=0, z_max=1, theta=28.0)
    with pytest.raises(ValueError, match="dz must be > 0"):
        CoarseGrainingParams(box=(1, 1), z_min=0, z_max=1, dz=0)
    rng = np.random.default_rng(0)
    cg = CoarseGraining(box=(3, 2), z_min=0, z_max=3)
    with pytest.raises(ValueError, match="no snapshot accumulated"):
        cg.fields(0.05)
    with pytest.raises(ValueError, match="differs from the coarse-graining box"):
        cg.accumulate(random_snapshot(rng, box=(3.0, 2.5)))
    good = random_snapshot(rng, box=(3.0, 2.0))
    bad = make_snapshot(good.positions, good.velocities, good.contacts.i + 100, good.contacts.j,
                        good.contacts.is_base, good.contacts.force, good.contacts.branch, (3, 2))
    with pytest.raises(ValueError, match="contacts.i must index flow particles"):
        cg.accumulate(bad)
    nan = make_snapshot(good.positions * np.nan, good.velocities, [], [], [], np.zeros((0, 3)),
                        np.zeros((0, 3)), (3, 2))
    with pytest.raises(ValueError, match="NaN"):
        cg.accumulate(nan)
    with pytest.raises(TypeError, match="expects a dem_reference Snapshot"):
        cg.accumulate(object())
    cg.accumulate(good)
    with pytest.raises(ValueError, match="width 0.3 was not configured"):
        cg.fields(0.3)


def test_two_threads_match_one_thread():
    rng = np.random.default_rng(12)
    box = (3.0, 2.0)
    snaps = [random_snapshot(rng, n=40, m=70, box=box, time=t) for t in range(3)]
    results = []
    for threads in (1, 2):
        cg = CoarseGraining(box=box, z_min=-2, z_max=5, widths=(0.05, 1.0), n_threads=threads)
        for s in snaps:
            cg.accumulate(s)
        results.append(cg.fields(1.0))
    # the 210 contact terms (3 snapshots × 70) of a bin summed in per-thread groups: a
    # difference ≲ 2·210 eps·Σ|terms|, Σ|terms| ≈ √210 max|field| for forces of random sign,
    # ≈ 1.4e-12 max (seen: 2e-15)
    for key in ("density", "momentum_flux", "contact_stress", "fabric", "traction"):
        np.testing.assert_allclose(results[0][key], results[1][key], rtol=1e-12,
                                   atol=2e-12 * np.abs(results[0][key]).max())
    with pytest.raises(ValueError, match="n_threads must be an integer"):
        CoarseGraining(box=box, z_min=0, z_max=1, n_threads=0)


def test_eq33_kinetic_stress_star_is_scale_independent():
    """Two passes: V(z) from a first pass, then v* = v_i − V(z_i) (Eq 33): σ^k*_xx is the
    thermal ρ T for every w, while σ^k_xx grows by ρ γ̇² w²/3."""
    rng = np.random.default_rng(21)
    box, height, thermal = (10.0, 10.0), 30.0, 0.1
    snaps = shear_flow_snapshots(rng, 60, 3000, box, height, 1.0, thermal)
    kwargs = dict(box=box, z_min=0, z_max=height, widths=(0.05, 1.0), descriptors=False)
    first = CoarseGraining(**kwargs)
    for s in snaps:
        first.accumulate(s)
    second = CoarseGraining(**kwargs, reference_velocity=first.profiles())
    for s in snaps:
        second.accumulate(s)
    density = 3000 / (box[0] * box[1] * height)
    for w in (0.05, 1.0):
        f = second.fields(w)
        bulk = (f["z"] > 5) & (f["z"] < height - 5)
        star = f["kinetic_stress_star"][bulk].mean(axis=0)
        assert star[0, 0] == pytest.approx(density * thermal**2, rel=0.05)
        assert star[2, 2] == pytest.approx(density * thermal**2, rel=0.05)
        assert abs(star[0, 2]) < 0.05 * density * thermal**2
    state = second.get_state()
    again = CoarseGraining(**kwargs, reference_velocity=first.profiles())
    again.set_state(state)
    # exact: the same operations on the same state (an in-memory copy)
    np.testing.assert_array_equal(again.fields(1.0)["kinetic_stress_star"],
                                  second.fields(1.0)["kinetic_stress_star"])
    with pytest.raises(ValueError, match="different configuration"):
        CoarseGraining(**kwargs).set_state(state)
    with pytest.raises(ValueError, match="reference_velocity must be Profiles"):
        CoarseGraining(**kwargs, reference_velocity=object())


def test_contacts_below_the_grid_still_count():
    """End points below z_min − c (bin 0 of the step histogram) keep G = 1 on the grid."""
    n, box = 5, (1.0, 1.0)
    snap = static_column(n, box)
    full = CoarseGraining(box=box, z_min=-2.5, z_max=8, widths=(0.05, 1.0))
    cut = CoarseGraining(box=box, z_min=3.0, z_max=8, widths=(0.05, 1.0))
    for cg in (full, cut):
        cg.accumulate(snap)
    for w in (0.05, 1.0):
        a, b = full.fields(w), cut.fields(w)
        overlap = a["z"] >= 3.0 - 1e-9
        # the same terms from bins counted from z_min = 3 and −2.5 (offsets rounded
        # differently): ≲ 6 terms ≤ 5, each within ≲ 2e-14 relative, ≲ 6e-13
        np.testing.assert_allclose(b["contact_stress"], a["contact_stress"][overlap],
                                   atol=1e-12)
        np.testing.assert_allclose(b["density"], a["density"][overlap], atol=1e-12)


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs two numba threads")
def test_two_thread_state_roundtrip_is_bit_identical():
    """With several threads each thread's partial sums go into the state: a run split by
    get_state/set_state gives the unbroken run's profiles bit for bit (from another thread
    count, the same sums continue in other groupings: equal to rounding)."""
    rng = np.random.default_rng(12)
    box = (3.0, 2.0)
    snaps = [random_snapshot(rng, box=box, time=0.1 * t) for t in range(4)]
    kwargs = dict(box=box, z_min=-2, z_max=5, dz=0.05, widths=(0.05, 1.0), n_threads=2)
    full = CoarseGraining(**kwargs)
    for s in snaps:
        full.accumulate(s)
    first = CoarseGraining(**kwargs)
    for s in snaps[:2]:
        first.accumulate(s)
    state = first.get_state()
    resumed, other = CoarseGraining(**kwargs), CoarseGraining(**{**kwargs, "n_threads": 1})
    resumed.set_state(state)
    other.set_state(state)
    for s in snaps[2:]:
        resumed.accumulate(s)
        other.accumulate(s)
    # a, b: the per-thread partial sums go through the state, the same sums in the same order
    # (exact); c: 56 terms per bin regrouped, ≲ 2·56 eps·Σ|terms| (≲ 30 here) ≈ 7e-13
    for w in (0.05, 1.0):
        a, b, c = full.fields(w), resumed.fields(w), other.fields(w)
        for key in ("density", "velocity", "contact_stress", "kinetic_stress", "fabric", "traction"):
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
            np.testing.assert_allclose(a[key], c[key], rtol=1e-12, atol=1e-12, err_msg=key)
    # the one-thread layout of a state is unchanged (no per-thread arrays)
    assert not any(k.endswith("_per_thread") for k in CoarseGraining(**{**kwargs, "n_threads": 1}).get_state())
