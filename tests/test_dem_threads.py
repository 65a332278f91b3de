"""Threads in one parallel region (spin barriers, ``dem_reference.sync``) against the
two-regions-per-step driver: same bits, same stops, a safe fall-back."""

from __future__ import annotations

import random
import threading
import types

import numba
import numpy as np
import pytest
from numba import njit, prange

from dem_reference import sync, threaded
from dem_reference.params import ContactParams
from dem_reference.system import DEMSystem, SimulationBlowUpError

from naive import dem_random_packing

two_threads = pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs 2 numba threads")
# steps of the interleaving test (each one a few Python calls per chunk), and the bound on any
# wait of its threads
STEPS = 400
THREAD_TIMEOUT = 60.0


def _lattice(seed=7):
    """1600 particles on a loose lattice over a flat base, random velocities: many contacts
    and list rebuilds within a few hundred steps."""
    rng = np.random.default_rng(seed)
    gx, gy, gz = np.meshgrid(np.arange(10) * 1.05, np.arange(10) * 1.05, 1.0 + np.arange(16) * 1.05, indexing="ij")
    x = np.column_stack([gx.ravel(), gy.ravel(), gz.ravel()])
    bx, by = np.meshgrid(np.arange(10) * 1.05, np.arange(10) * 1.05)
    xb = np.column_stack([bx.ravel(), by.ravel(), np.zeros(bx.size)])
    return x, xb, (10.5, 10.5), rng.normal(size=x.shape) * 2.0


@njit(parallel=True)
def _exchange(data, seen, rounds, sync_array, split):
    """Each thread publishes its round number, meets the other (a barrier, or with ``split``
    the two halves of a split barrier), reads the other's; a barrier ends the round."""
    # (typed arguments, as the engine passes them: literals would compile other specialisations)
    n_chunks, max_spins = np.int64(2), np.int64(1 << 40)
    for c in prange(2):
        if not sync.handshake(sync_array, n_chunks, max_spins):
            seen[c] = -1
            continue
        generation = np.int64(0)
        wrong = 0
        for r in range(1, rounds + 1):
            data[8 * c] = r
            if split:
                sync.arrive(sync_array)
                sync.wait_for_arrivals(sync_array, 2 * r)
            else:
                generation = sync.barrier(sync_array, n_chunks, generation)
            wrong += data[8 * (1 - c)] != r
            generation = sync.barrier(sync_array, n_chunks, generation)
        seen[c] = wrong


@njit
def _serial_handshakes(sync_array, max_spins):
    """Two 'threads' that run one after the other (what a single numba thread does)."""
    n_chunks = np.int64(2)
    return sync.handshake(sync_array, n_chunks, max_spins), sync.handshake(sync_array, n_chunks, max_spins)


@two_threads
@pytest.mark.parametrize("split", [False, True])
def test_barriers_make_each_threads_writes_visible_to_the_other(split):
    data = np.zeros(16, dtype=np.int64)
    seen = np.zeros(2, dtype=np.int64)
    sync_array = np.zeros(sync.SYNC_SIZE, dtype=np.int64)
    previous = numba.get_num_threads()
    numba.set_num_threads(2)
    try:
        _exchange(data, seen, 20000, sync_array, split)
    finally:
        numba.set_num_threads(previous)
    assert seen.tolist() == [0, 0]  # met, and never read a stale value
    assert sync_array[sync.ARRIVALS] == 0
    if split:
        assert sync_array[sync.ARRIVED_TOTAL] == 40000 and sync_array[sync.GENERATION] == 20000
    else:
        assert sync_array[sync.GENERATION] == 40000 and sync_array[sync.ARRIVED_TOTAL] == 0


@pytest.mark.parametrize("n_chunks", [2, 3])
def test_interior_particles_receive_no_forces_from_lower_chunks(n_chunks):
    """Particles from ``_interior_starts`` on are partners of no lower chunk's list entry, and
    the bound is tight: the particle just below it is one (when the chunk has a boundary)."""
    x, xb, box, v = _lattice()
    order = np.argsort(x[:, 2], kind="stable")  # height order, as with threads
    system = DEMSystem(x[order], xb, box, (0.0, 0.0, -1.0), velocities=v[order], n_threads=1)
    ff = system.neighbour_lists.ff
    split = np.linspace(0, x.shape[0], n_chunks + 1).astype(np.int64)
    interior = threaded.interior_starts(split, ff.off.copy(), ff.j.copy())
    row_chunk = np.searchsorted(split[1:], ff.i, side="right")
    partner_chunk = np.searchsorted(split[1:], ff.j, side="right")
    for c in range(n_chunks):
        reached = ff.j[(row_chunk < c) & (partner_chunk == c)]
        assert split[c] <= interior[c] <= split[c + 1]
        assert np.all(reached < interior[c])
        if reached.size:
            assert reached.max() == interior[c] - 1
    assert interior[0] == 0 and np.all(ff.j > ff.i)  # the half list: j > i
    assert interior[1] > split[1]  # slabs of a lattice touch: the upper one has a boundary


def test_handshake_of_threads_that_cannot_meet_is_cancelled_for_all():
    sync_array = np.zeros(sync.SYNC_SIZE, dtype=np.int64)
    # long enough to pass from pausing to yielding the core before it gives up
    first, second = _serial_handshakes(sync_array, 3 * sync.SPINS_BEFORE_YIELD)
    assert not first and not second  # the late arrival sees the cancellation too
    assert sync_array[sync.HANDSHAKE] < 0


def _states_equal(a, b):
    sa, sb = a.get_state(), b.get_state()
    assert set(sa) == set(sb)
    for k in sa:
        assert np.array_equal(sa[k], sb[k]), k


@two_threads
@pytest.mark.parametrize("renumber_interval", [0, 97])
def test_threaded_drivers_are_bit_identical_to_the_serial_reference(renumber_interval):
    """The threaded layer (one region per rebuild; two regions per step) against the serial
    driver running the same two chunks one after the other."""
    x, xb, box, v = _lattice()
    kw = dict(velocities=5.0 * v, n_threads=2, renumber_interval=renumber_interval)
    systems = [DEMSystem(x, xb, box, (0.4, 0.0, -0.9), driver=d, **kw) for d in ("serial", "persistent", "regions")]
    for steps in (1, 25, 140, 333):  # list rebuilds (and renumberings) inside and between calls
        for s in systems:
            s.run(steps)
    serial, one, two = systems
    assert one.driver == "persistent"  # the one-region path ran (its threads met)
    assert serial.n_rebuilds == one.n_rebuilds == two.n_rebuilds >= 4
    _states_equal(serial, one)
    _states_equal(serial, two)


@two_threads
def test_blow_up_stops_at_the_same_step_in_one_region():
    x, xb, box, v = _lattice()
    p = ContactParams()
    systems = []
    for persistent in (True, False):
        # Δt = 0.55 t_c: unstable spring integration, overlaps grow until the guard stops the
        # run after ~20 steps and several rebuilds (at t_c/2 only after ~14000 steps, slow to
        # step on two threads of a loaded machine)
        s = DEMSystem(x, xb, box, (0.0, 0.0, -1.0), params=p, velocities=v,
                      time_step=0.55 * p.collision_time(), n_threads=2,
                      driver="persistent" if persistent else "regions")
        with pytest.raises(SimulationBlowUpError, match="overlap|non-finite"):
            s.run(100000)
        systems.append(s)
    assert 0 < systems[0].step_count == systems[1].step_count < 100000
    _states_equal(*systems)


@two_threads
def test_threads_that_do_not_meet_fall_back_with_nothing_lost(monkeypatch):
    """One numba thread for two chunks: the one-region start-up handshake times out, nothing
    has been changed, and the run continues with two regions per step — same bits."""
    x, xb, box, v = _lattice()
    reference = DEMSystem(x, xb, box, (0.4, 0.0, -0.9), velocities=v, n_threads=2, driver="regions")
    reference.run(300)
    system = DEMSystem(x, xb, box, (0.4, 0.0, -0.9), velocities=v, n_threads=2)
    previous = numba.get_num_threads()
    numba.set_num_threads(1)
    monkeypatch.setattr(numba, "set_num_threads", lambda n: None)  # keep the chunks on one thread
    monkeypatch.setattr(threaded, "HANDSHAKE_SPINS", 1000)
    try:
        system.run(300)
    finally:
        monkeypatch.undo()
        numba.set_num_threads(previous)
    assert system.driver == "regions"
    _states_equal(system, reference)


@two_threads
@pytest.mark.parametrize("persistent", [True, False])
def test_each_step_consumes_every_force_a_thread_adds_to_the_other_chunk(persistent):
    """The integration sums, per particle, only the force buffers that can hold forces on it
    (a chunk's own, and lower chunks' for the particles their pairs reach): after every run
    all buffers are zero again (nothing carried into a later step), and the trajectory is
    that of one thread up to rounding."""
    x, xb, box, v = _lattice()
    kw = dict(velocities=5.0 * v, renumber_interval=97)
    threads = DEMSystem(x, xb, box, (0.4, 0.0, -0.9), n_threads=2, driver="persistent" if persistent else "regions",
                        **kw)
    single = DEMSystem(x, xb, box, (0.4, 0.0, -0.9), n_threads=1, **kw)
    for steps in (1, 60, 140):
        threads.run(steps)
        single.run(steps)
        assert threads.driver == ("persistent" if persistent else "regions")
        assert not any(buffer.any() for buffer in threads.force_buffers)
        ff, split = threads.neighbour_lists.ff, threads.work_split
        interior = threaded.interior_starts(split.copy(), ff.off.copy(), ff.j.copy())
        assert interior[1] > split[1]  # the upper chunk has particles the lower one reaches
    assert threads.n_rebuilds >= 2
    for name in ("positions", "velocities", "angular_velocities"):
        np.testing.assert_allclose(getattr(threads, name), getattr(single, name), rtol=0, atol=1e-8, err_msg=name)


class _OneAtATime:
    """Runs the chunks of the one-region driver on Python threads, one thread at a time,
    switching only where they synchronise (stand-ins for ``dem_reference.sync``'s handshake
    and barriers, same counters in the same ``sync`` array). ``pick`` chooses which of the
    threads free to go runs next: a deterministic interleaving. A wait that no thread can end
    (the threads took different decisions) is reported at once instead of waited for."""

    def __init__(self, pick):
        self._pick = pick
        self._cv = threading.Condition()
        self._waits = {}  # chunk -> the condition it waits for
        self._local = threading.local()  # .chunk: the chunk of the calling thread
        self._turn = None
        self._stuck = None
        self.regions = 0

    def _dispatch(self):
        ready = [c for c, condition in self._waits.items() if condition()]
        self._turn = self._pick(ready) if ready else None
        if self._waits and not ready:
            self._stuck = f"chunks {sorted(self._waits)} wait for ever (another chunk's thread left the region)"
        self._cv.notify_all()

    def _wait_for_turn(self, me):
        # (the bound is for a thread that runs on, never reached: a deadlock is seen at once)
        if not self._cv.wait_for(lambda: self._turn == me or self._stuck, timeout=THREAD_TIMEOUT):
            self._stuck = f"chunk {me} waited {THREAD_TIMEOUT} s for its turn"
        if self._stuck:
            raise RuntimeError(self._stuck)
        del self._waits[me]

    def _switch(self, condition):
        with self._cv:
            me = self._local.chunk
            self._waits[me] = condition
            self._dispatch()
            self._wait_for_turn(me)

    def handshake(self, sync_array, n_threads, max_spins):
        sync_array[sync.HANDSHAKE] += 1
        self._switch(lambda: sync_array[sync.HANDSHAKE] >= n_threads)
        return True

    def arrive(self, sync_array):
        sync_array[sync.ARRIVED_TOTAL] += 1
        self._switch(lambda: True)

    def wait_for_arrivals(self, sync_array, total):
        self._switch(lambda: sync_array[sync.ARRIVED_TOTAL] >= total)

    def barrier(self, sync_array, n_threads, generation):
        sync_array[sync.ARRIVALS] += 1
        if sync_array[sync.ARRIVALS] == n_threads:
            sync_array[sync.ARRIVALS] -= n_threads
            sync_array[sync.GENERATION] += 1
        self._switch(lambda: sync_array[sync.GENERATION] > generation)
        return generation + 1

    def run(self, calls):
        """{chunk: (function, args)} -> {chunk: result}, each chunk on its own thread."""
        results, errors = {}, {}

        def body(c, function, args):
            self._local.chunk = c
            try:
                with self._cv:
                    self._wait_for_turn(c)
                results[c] = function(*args)
            except Exception as error:  # reported below, by chunk
                errors[c] = error
            finally:
                with self._cv:
                    self._waits.pop(c, None)
                    if self._turn == c:
                        self._dispatch()

        threads = [threading.Thread(target=body, args=(c, *call), daemon=True) for c, call in calls.items()]
        with self._cv:
            self._waits = {c: (lambda: True) for c in calls}
        for thread in threads:
            thread.start()
        with self._cv:
            self._dispatch()
        for thread in threads:
            thread.join(THREAD_TIMEOUT)
            assert not thread.is_alive(), f"a chunk's thread still runs after {THREAD_TIMEOUT} s"
        assert not errors, f"region {self.regions}: " + "; ".join(f"chunk {c}: {e}" for c, e in sorted(errors.items()))
        self.regions += 1
        return results

    def driver(self):
        """``threaded.run_persistent`` with its chunks on this schedule's threads: the Python
        source of the numba drivers, calling the same compiled force and integration kernels."""
        chunk_steps = types.FunctionType(threaded.chunk_steps.py_func.__code__, {
            **vars(threaded), "handshake": self.handshake, "arrive": self.arrive,
            "wait_for_arrivals": self.wait_for_arrivals, "barrier": self.barrier})

        def steps_region(steps, particles, base, ff, fb, ref, law_ff, law_fb, settings, work, meeting, max_spins):
            first, n_max, step0 = steps
            lists, law = threaded.NeighbourLists(ff, fb, ref), threaded.Law(law_ff, law_fb)
            calls = {c: (chunk_steps, (c, first, n_max, step0, particles, base, lists, law, settings, work,
                                       meeting, max_spins))
                     for c in range(work.row_split.shape[0] - 1)}
            results = self.run(calls)
            assert len(set(results.values())) == 1, f"the chunks' threads decided differently: {results}"
            for c, (done, code) in results.items():
                meeting.done[c], meeting.code[c] = done, code

        return types.FunctionType(threaded.run_persistent.py_func.__code__, {
            **vars(threaded), "_steps_region": steps_region})


@two_threads
@pytest.mark.parametrize("pick", [min, max, random.Random(3).choice], ids=["lowest-first", "highest-first", "random"])
def test_threads_take_the_same_decisions_in_any_interleaving(monkeypatch, pick):
    """Every thread decides from the per-chunk values after the step's barrier (rebuild or go
    on). The lowest chunk's thread never waits at the split barrier, so it can finish the next
    step, and write that step's values, while another thread, descheduled just after the
    barrier, has yet to read this step's: the values are kept per step (even/odd slots), or
    the threads can decide differently and wait for each other for ever. Here the threads run
    one at a time in a chosen order ("lowest-first": chunk 0 always runs ahead as far as it
    can, the interleaving that broke one slot per chunk), with a tiny skin (a rebuild decision
    every few steps); the run must equal the two-regions driver's bit for bit (the same
    kernels on the same data in one process)."""
    rng = np.random.default_rng(0)
    box = (4.0, 3.5)
    gx, gy = np.meshgrid(np.arange(4) * box[0] / 4, np.arange(3) * box[1] / 3)
    xb = np.column_stack([gx.ravel(), gy.ravel(), rng.uniform(-0.3, 0.0, gx.size)])
    x = dem_random_packing(40, box, (0.6, 4.0), rng, min_distance=0.985, avoid=xb)
    kw = dict(velocities=rng.normal(size=(40, 3)) * 3.0, angular_velocities=rng.normal(size=(40, 3)) * 3.0,
              n_threads=2, skin=0.002)
    reference = DEMSystem(x, xb, box, (0.4, 0.0, -0.9), driver="regions", **kw)
    reference.run(STEPS)
    system = DEMSystem(x, xb, box, (0.4, 0.0, -0.9), driver="persistent", **kw)
    schedule = _OneAtATime(pick)
    monkeypatch.setattr(threaded, "run_persistent", schedule.driver())
    system.run(STEPS)
    assert system.driver == "persistent"
    assert schedule.regions > STEPS // 10  # a rebuild decided every few steps
    _states_equal(system, reference)


def _engine_dispatchers():
    """Every numba dispatcher of the engine modules and the coarse-graining kernels."""
    import dem_reference.coarse_graining.moments as moments
    from dem_reference import contact, kernels, partition
    for module in (contact, kernels, partition, sync, threaded, moments):
        for name, obj in vars(module).items():
            if isinstance(obj, numba.core.registry.CPUDispatcher):
                yield f"{module.__name__}.{name}", obj


def test_each_kernel_is_compiled_once_per_kind_of_argument():
    """Compiling costs minutes of every cold run (the suite's largest item): a kernel must not
    be compiled again for a literal integer, an unsigned prange index or a read-only copy of
    an argument it also gets as a typed, writable (or always read-only) array."""
    from dem_reference.coarse_graining import CoarseGraining

    x, xb, box, v = _lattice()
    for n_threads, driver in ((1, None), (2, "persistent"), (2, "regions")):
        if n_threads > numba.config.NUMBA_NUM_THREADS:
            continue
        system = DEMSystem(x, xb, box, (0.4, 0.0, -0.9), velocities=5.0 * v, n_threads=n_threads, driver=driver)
        system.run(30)
        system.energies()
        coarse_graining = CoarseGraining(box=box, z_min=-1.0, z_max=6.0, widths=(0.5,), n_threads=n_threads)
        coarse_graining.accumulate(system.snapshot())  # a copy
        coarse_graining.accumulate(system.snapshot_view())  # the no-copy view
        coarse_graining.fields(0.5)
    problems = []
    for name, dispatcher in _engine_dispatchers():
        signatures = dispatcher.signatures
        for signature in signatures:
            for position, arg in enumerate(signature):
                if isinstance(arg, numba.types.IntegerLiteral) or arg == numba.types.uint64:
                    problems.append(f"{name} argument {position}: {arg}")
        for position in range(len(signatures[0]) if signatures else 0):
            kinds = {s[position].mutable for s in signatures if isinstance(s[position], numba.types.Array)}
            if kinds == {True, False}:
                problems.append(f"{name} argument {position}: read-only and writable arrays")
    assert not problems, "; ".join(sorted(set(problems)))
