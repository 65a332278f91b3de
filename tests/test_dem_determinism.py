"""Numba DEM against the naive reference; determinism; checkpoint/restart; blow-up guard; input checks."""

from __future__ import annotations

import numba
import numpy as np
import pytest

from dem_reference.params import ContactParams
from dem_reference.system import DEMSystem, SimulationBlowUpError

from naive import dem_random_packing, dem_run

THREADS = [1, 2] if numba.config.NUMBA_NUM_THREADS >= 2 else [1]


def _dense_gas(seed, n=40, box=(4.0, 3.5)):
    rng = np.random.default_rng(seed)
    # base: a square lattice with random heights (spacing >= d, no base-base overlap)
    gx, gy = np.meshgrid(np.arange(4) * box[0] / 4, np.arange(3) * box[1] / 3)
    xb = np.column_stack([gx.ravel(), gy.ravel(), rng.uniform(-0.3, 0.0, gx.size)])
    # minimum distance below d: many overlapping (touching) pairs from the start
    x = dem_random_packing(n, box, (0.6, 4.0), rng, min_distance=0.985, avoid=xb)
    v = rng.normal(size=(n, 3)) * 0.3
    w = rng.normal(size=(n, 3)) * 3.0
    return x, xb, box, v, w


def _history_by_pair(state, n):
    """Tangential histories of the pairs that touched at the last force evaluation."""
    out = {}
    step = int(state["step_count"])
    for key, is_base in (("ff", False), ("fb", True)):
        off, jj, hist, last = (state[f"list_{key}_{k}"] for k in ("off", "j", "hist", "last"))
        for i in range(n):
            for p in range(off[i], off[i + 1]):
                if last[p] == step:
                    out[(i, int(jj[p]), is_base)] = hist[p]
    return out


@pytest.mark.parametrize("n_threads", THREADS)
def test_forces_and_history_match_naive_reference(n_threads):
    x, xb, box, v, w = _dense_gas(0)
    p = ContactParams(friction_coefficient=0.2)  # small μ: some contacts slide at the cap
    gravity = np.array([0.4, 0.0, -0.9])
    s = DEMSystem(x, xb, box, gravity, params=p, velocities=v, angular_velocities=w, n_threads=n_threads)
    dt = s.time_step
    n_steps = 25
    s.run(n_steps)
    xr, vr, wr, fr, tr, hist_ref = dem_run(x, v, w, xb, box, gravity, p, dt, n_steps)
    dx = s.positions - xr
    dx[:, :2] -= np.round(dx[:, :2] / np.array(box)) * np.array(box)
    assert np.abs(dx).max() < 1e-12
    assert np.allclose(s.velocities, vr, rtol=1e-9, atol=1e-9)
    assert np.allclose(s.angular_velocities, wr, rtol=1e-9, atol=1e-8)
    assert np.allclose(s.forces, fr, rtol=1e-8, atol=1e-7)
    assert np.allclose(s.torques, tr, rtol=1e-8, atol=1e-7)
    hist = _history_by_pair(s.get_state(), len(x))
    assert set(hist) == set(hist_ref)
    assert len(hist) >= 5
    for key, xi in hist_ref.items():
        assert np.allclose(hist[key], xi, rtol=1e-8, atol=1e-13), key
    assert all(np.linalg.norm(xi) > 0 for xi in hist_ref.values())


@pytest.mark.parametrize("n_threads", THREADS)
def test_runs_are_bitwise_deterministic(n_threads):
    x, xb, box, v, w = _dense_gas(1)
    runs = []
    for _ in range(2):
        s = DEMSystem(x, xb, box, (0.4, 0.0, -0.9), velocities=v * 10, angular_velocities=w, n_threads=n_threads)
        s.run(1500)
        runs.append(s.get_state())
    assert s.n_rebuilds > 3
    for k in runs[0]:
        assert np.array_equal(runs[0][k], runs[1][k]), k


@pytest.mark.parametrize("n_threads", THREADS)
def test_split_run_equals_unbroken_run(n_threads):
    x, xb, box, v, w = _dense_gas(2)
    kw = dict(velocities=v * 10, angular_velocities=w, n_threads=n_threads)
    whole = DEMSystem(x, xb, box, (0.4, 0.0, -0.9), **kw)
    whole.run(1700)
    first = DEMSystem(x, xb, box, (0.4, 0.0, -0.9), **kw)
    first.run(1000)
    state = first.get_state()
    second = DEMSystem(np.zeros_like(x) + [[0.5, 0.5, 50.0]] + np.arange(len(x))[:, None] * [0, 0, 2.0], xb, box,
                       (0.4, 0.0, -0.9), n_threads=n_threads)
    second.set_state(state)
    second.run(700)
    assert whole.n_rebuilds > 3
    a, b = whole.get_state(), second.get_state()
    assert set(a) == set(b)
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    assert second.time == whole.time and second.step_count == 1700


def test_blow_up_guard_names_the_time_step():
    x, xb, box, v, w = _dense_gas(3)
    p = ContactParams()
    # Δt = t_c/2 > 2/ω: the explicit spring integration is unstable, overlaps grow
    s = DEMSystem(x, xb, box, (0.0, 0.0, -1.0), params=p, velocities=v, time_step=0.5 * p.collision_time(),
                  n_threads=1)
    with pytest.raises(SimulationBlowUpError, match=r"time step .*recommended Δt = t_c/50"):
        s.run(100000)
    assert s.step_count < 100000
    assert issubclass(SimulationBlowUpError, RuntimeError)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(positions=np.zeros((3, 2))), "positions must have shape"),
        (dict(positions=np.full((1, 3), np.nan)), "non-finite"),
        (dict(base_positions=np.zeros((2, 2))), "base_positions"),
        (dict(box=(0.5, 5.0)), "too small"),
        (dict(box=(-1.0, 5.0)), "box lx"),
        (dict(gravity=(0.0, 1.0)), "gravity"),
        (dict(time_step=-1e-4), "time_step"),
        (dict(velocities=np.zeros((2, 3))), "velocities"),
        (dict(skin=0.0), "skin"),
        (dict(n_threads=0), "n_threads"),
        (dict(params={"normal_stiffness": 1.0}), "ContactParams"),
        (dict(positions=np.array([[1.0, 1.0, 1.0], [1.5, 1.0, 1.0]])), "initial configuration has an overlap"),
    ],
)
def test_system_rejects_invalid_input(kwargs, match):
    args = dict(positions=np.array([[1.0, 1.0, 1.0]]), base_positions=np.zeros((0, 3)), box=(4.0, 4.0),
                gravity=(0.0, 0.0, -1.0))
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        DEMSystem(**args)


def test_run_and_set_state_reject_invalid_input():
    s = DEMSystem(np.array([[1.0, 1.0, 1.0]]), np.zeros((0, 3)), (4.0, 4.0), (0, 0, -1), n_threads=1)
    with pytest.raises(ValueError, match="n_steps"):
        s.run(-1)
    with pytest.raises(ValueError, match="missing"):
        s.set_state({"positions": np.zeros((1, 3))})
    state = s.get_state()
    state["positions"] = np.zeros((2, 3))
    with pytest.raises(ValueError, match="shape"):
        s.set_state(state)


def test_default_thread_count_is_one_for_small_systems():
    s = DEMSystem(np.array([[1.0, 1.0, 1.0]]), np.zeros((0, 3)), (4.0, 4.0), (0, 0, -1))
    assert s.n_threads == 1


@pytest.mark.parametrize("n_threads", THREADS)
def test_split_run_equals_unbroken_run_large(n_threads):
    """N >= 1500 also exercises the parallel reduction/integration region."""
    rng = np.random.default_rng(7)
    box = (10.5, 10.5)
    gx, gy, gz = np.meshgrid(np.arange(10) * 1.05, np.arange(10) * 1.05, 1.0 + np.arange(16) * 1.05, indexing="ij")
    x = np.column_stack([gx.ravel(), gy.ravel(), gz.ravel()])
    bx, by = np.meshgrid(np.arange(10) * 1.05, np.arange(10) * 1.05)
    xb = np.column_stack([bx.ravel(), by.ravel(), np.zeros(bx.size)])
    kw = dict(velocities=rng.normal(size=x.shape) * 2.0, n_threads=n_threads)
    gravity = (0.4, 0.0, -0.9)
    whole = DEMSystem(x, xb, box, gravity, **kw)
    whole.run(500)
    first = DEMSystem(x, xb, box, gravity, **kw)
    first.run(300)
    second = DEMSystem(x, xb, box, gravity, n_threads=n_threads)
    second.set_state(first.get_state())
    second.run(200)
    assert whole.n_rebuilds >= 2 and sum(whole.contact_count()) > 100
    a, b = whole.get_state(), second.get_state()
    for k in a:
        assert np.array_equal(a[k], b[k]), k


def test_snapshot_view_equals_snapshot():
    """The no-copy snapshot path used by run_chute gives the contacts of ``snapshot()``."""
    x, xb, box, v, w = _dense_gas(1)
    system = DEMSystem(x, xb, box=box, gravity=(0.3, 0.0, -1.0), velocities=v, angular_velocities=w,
                       n_threads=1)
    system.run(50)
    copy = system.snapshot()
    view = system._snapshot_view()
    assert copy.contacts.i.size > 0
    for name in ("i", "j", "is_base", "force", "branch", "contact_point"):
        np.testing.assert_array_equal(getattr(view.contacts, name), getattr(copy.contacts, name), err_msg=name)
    np.testing.assert_array_equal(view.velocities, copy.velocities)
    # positions of the view are not wrapped into the box; the wrapped ones agree modulo the box
    np.testing.assert_allclose(np.mod(view.positions[:, :2], box), copy.positions[:, :2], atol=1e-12)
    assert not view.contacts.force.flags.writeable
