"""Short chute runs: statuses, restart = unbroken run, atomic checkpoints, progress, CLI.

Tiny systems (4 × 4 or 5 × 5 box, N ≤ 200) and, where the physics allows, a softer contact
(k_n = 2·10⁴, so Δt = t_c/50 is 3× larger) keep the whole file to a few seconds after JIT.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal

import h5py
import numba
import numpy as np
import pytest

from dem_reference.chute import (
    CHECKPOINT_NAME,
    ChuteParams,
    ChuteStatus,
    InitialConfiguration,
    make_initial_configuration,
    read_checkpoint,
    run_chute,
    write_checkpoint,
)
from dem_reference.lammps_io import write_data
from dem_reference.params import ContactParams
from dem_reference.system import DEMSystem, SimulationBlowUpError

SOFT = ContactParams(normal_stiffness=2e4, tangential_stiffness=2e4 * 2 / 7)

# Most runs here stop long before the detector's first window on purpose (they test the
# machinery); the warning that says so is tested in test_cli_errors.py.
pytestmark = pytest.mark.filterwarnings("ignore::dem_reference.chute.NeverSteadyWarning")


class PositionSum:
    """Trivial accumulator: sums positions and records snapshot times."""

    def __init__(self, on_snapshot=None):
        self.total = np.zeros(3)
        self.times: list[float] = []
        self.on_snapshot = on_snapshot

    def accumulate(self, snapshot):
        self.total += snapshot.positions.sum(axis=0)
        self.times.append(snapshot.time)
        if self.on_snapshot is not None:
            self.on_snapshot(len(self.times))

    def get_state(self):
        return {"total": self.total.copy(), "times": np.array(self.times, dtype=np.float64)}

    def set_state(self, state):
        self.total = np.array(state["total"], dtype=np.float64)
        self.times = [float(t) for t in state["times"]]


# A run that is declared steady quickly (very loose tolerance), so the averaging phase,
# snapshots and checkpoints of every phase are exercised in about 7 time units.
QUICK_STEADY = ChuteParams(
    theta_deg=24.0, n_flow=100, box=(5.0, 5.0), contact=SOFT, seed=2, max_time=20.0,
    steady_window=4.0, drift_tolerance=10.0, averaging_time=3.0, snapshot_interval=0.05, n_threads=1,
)


def _same_run(a, b, acc_a, acc_b):
    # Exact: a resumed run continues from a checkpoint that stores every float64 of the state
    # unchanged, and performs the unbroken run's operations in the same order, in this process.
    assert a.status == b.status and a.steady_time == b.steady_time and a.n_snapshots == b.n_snapshots
    for name in ("time", "kinetic_energy", "mean_velocity_x", "mean_height", "contacts_per_particle",
                 "final_positions", "final_velocities", "final_angular_velocities", "base_positions"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert np.array_equal(acc_a.total, acc_b.total) and acc_a.times == acc_b.times


@pytest.fixture(scope="module")
def unbroken():
    acc = PositionSum()
    result = run_chute(QUICK_STEADY, [acc], progress=False)
    return result, acc


def test_steady_run_feeds_every_snapshot_of_the_window(unbroken):
    result, acc = unbroken
    assert result.status == ChuteStatus.STEADY and result.is_steady
    t0, t1 = result.averaging_window
    assert t0 == result.steady_time and t0 >= QUICK_STEADY.steady_window - 1e-9
    assert result.n_snapshots == len(acc.times) == round(3.0 / 0.05)
    # Snapshots are evenly spaced inside (t_start, t_end]; the flow moves down-slope.
    assert t0 < acc.times[0] and acc.times[-1] == pytest.approx(t1)
    # (the interval is a whole number of time steps)
    dt = QUICK_STEADY.resolved_time_step
    np.testing.assert_allclose(np.diff(acc.times), QUICK_STEADY.steps(0.05) * dt, rtol=1e-9)
    assert result.mean_velocity_x[-1] > 0
    assert result.steps_per_second > 0 and result.wall_time > 0


def test_interrupt_writes_checkpoint_and_resume_equals_unbroken(unbroken, tmp_path):
    result, acc = unbroken

    def ctrl_c(count):
        if count == 20:
            signal.raise_signal(signal.SIGINT)

    with pytest.raises(KeyboardInterrupt):
        run_chute(QUICK_STEADY, [PositionSum(ctrl_c)], output=tmp_path, checkpoint_every=None, progress=False)
    stored = read_checkpoint(tmp_path / CHECKPOINT_NAME)
    assert stored["phase"] == "averaging" and len(stored["accumulators"][0]["times"]) == 20
    resumed_acc = PositionSum()
    resumed = run_chute(QUICK_STEADY, [resumed_acc], output=tmp_path, resume=True, progress=False)
    _same_run(result, resumed, acc, resumed_acc)
    # Resuming a finished run returns the stored result and restores the accumulator.
    again_acc = PositionSum()
    again = run_chute(QUICK_STEADY, [again_acc], output=tmp_path, resume=True, progress=False)
    _same_run(result, again, acc, again_acc)


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs two numba threads")
def test_two_thread_run_resumes_bit_identically(tmp_path):
    """Two threads renumber the particles by height every 5000 steps (several times in this
    run); the particle order and the chunk bounds go through the HDF5 checkpoint."""
    params = dataclasses.replace(QUICK_STEADY, n_threads=2)
    assert params.steps(params.max_time) > 3 * 5000
    acc = PositionSum()
    result = run_chute(params, [acc], progress=False)

    def ctrl_c(count):
        if count == 20:
            signal.raise_signal(signal.SIGINT)

    with pytest.raises(KeyboardInterrupt):
        run_chute(params, [PositionSum(ctrl_c)], output=tmp_path, checkpoint_every=None, progress=False)
    stored = read_checkpoint(tmp_path / CHECKPOINT_NAME)
    assert "particle_order" in stored["engine"]
    resumed_acc = PositionSum()
    resumed = run_chute(params, [resumed_acc], output=tmp_path, resume=True, progress=False)
    _same_run(result, resumed, acc, resumed_acc)


def test_a_kill_at_any_moment_leaves_a_resumable_checkpoint(unbroken, tmp_path):
    result, acc = unbroken
    killed = tmp_path / "killed"
    killed.mkdir()
    running = tmp_path / "running"

    def copy_checkpoint(count):
        # What a kill now would leave on disk: the last completed checkpoint.
        if count == 30:
            shutil.copy(running / CHECKPOINT_NAME, killed / CHECKPOINT_NAME)

    run_chute(QUICK_STEADY, [PositionSum(copy_checkpoint)], output=running, checkpoint_every=1.0, progress=False)
    stored = read_checkpoint(killed / CHECKPOINT_NAME)
    assert stored["phase"] == "averaging" and 0 < len(stored["accumulators"][0]["times"]) < 30
    resumed_acc = PositionSum()
    resumed = run_chute(QUICK_STEADY, [resumed_acc], output=killed, resume=True, progress=False)
    _same_run(result, resumed, acc, resumed_acc)
    assert not list(running.glob("*.tmp"))


def test_checkpoint_write_is_atomic(tmp_path):
    params = ChuteParams(n_flow=20, box=(4.0, 4.0), contact=SOFT, max_time=1.0, averaging_time=2.0, n_threads=1)
    run_chute(params, output=tmp_path, progress=False)
    path = tmp_path / CHECKPOINT_NAME
    before = path.read_bytes()
    good = read_checkpoint(path)
    broken = dict(good, engine={**good["engine"], "bad": object()})
    with pytest.raises(ValueError, match="cannot store 'bad'"):
        write_checkpoint(path, broken)
    assert path.read_bytes() == before
    assert not list(tmp_path.glob("*.tmp"))
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's private 0600
    with h5py.File(path) as handle:
        assert json.loads(handle.attrs["params"])["n_flow"] == 20


def test_resume_and_output_misuse_is_rejected(tmp_path):
    params = ChuteParams(n_flow=20, box=(4.0, 4.0), contact=SOFT, max_time=1.0, averaging_time=2.0, n_threads=1)
    run_chute(params, output=tmp_path, progress=False)
    with pytest.raises(ValueError, match="already exists"):
        run_chute(params, output=tmp_path, progress=False)
    other = ChuteParams(theta_deg=25.0, n_flow=20, box=(4.0, 4.0), contact=SOFT, max_time=1.0, averaging_time=2.0)
    with pytest.raises(ValueError, match=r"different parameters \(theta_deg\)"):
        run_chute(other, output=tmp_path, resume=True, progress=False)
    with pytest.raises(ValueError, match="holds accumulators"):
        run_chute(params, [PositionSum()], output=tmp_path, resume=True, progress=False)
    with pytest.raises(ValueError, match="needs an output directory"):
        run_chute(params, resume=True, progress=False)
    with pytest.raises(ValueError, match="has no accumulate"):
        run_chute(params, [object()], progress=False)
    with pytest.raises(ValueError, match="initial configuration has 5 flowing particles"):
        config = make_initial_configuration(ChuteParams(n_flow=5, box=(4.0, 4.0)))
        run_chute(params, initial=config, progress=False)


def _first_window_drifts(monkeypatch):
    """Make the first averaging window of every run fail its drift test (as a slow fluctuation
    of a small stationary flow can), the later windows be judged as they are."""
    from dem_reference.steady_state import SteadyStateDetector

    judged = SteadyStateDetector.classify_window
    calls = []

    def classify_window(self, t_start, t_end):
        calls.append((t_start, t_end))
        status, message, drifts = judged(self, t_start, t_end)
        if len(calls) == 1:
            return ChuteStatus.UNSTEADY, "drift above tolerance and noise (forced)", drifts
        return status, message, drifts

    monkeypatch.setattr(SteadyStateDetector, "classify_window", classify_window)
    return calls


def test_a_drifting_averaging_window_is_rejected_and_the_next_one_averaged(monkeypatch, tmp_path):
    calls = _first_window_drifts(monkeypatch)
    acc = PositionSum()
    result = run_chute(QUICK_STEADY, [acc], progress=False)
    assert result.status == ChuteStatus.STEADY and result.is_steady
    (rejected_start, rejected_end), second = calls[0], calls[1]
    rejected = result.drifts["rejected_windows"]
    assert [w["window"] for w in rejected] == [[pytest.approx(rejected_start), pytest.approx(rejected_end)]]
    assert "1 earlier averaging window rejected" in result.message
    # Only the second window is in the accumulators and in the result.
    t0, t1 = result.averaging_window
    assert t0 >= rejected_end and t0 == pytest.approx(second[0])
    assert result.n_snapshots == len(acc.times) == round(3.0 / 0.05)
    assert acc.times[0] > t0 and acc.times[-1] == pytest.approx(t1)

    # A checkpoint in the rejected window, and one in the next, resume to the same run.
    for stop_at in (20, 60 + 20):
        snapshots = iter(range(1, 1000))

        def ctrl_c(_, stop_at=stop_at, snapshots=snapshots):
            if next(snapshots) == stop_at:  # counted over both windows
                signal.raise_signal(signal.SIGINT)

        calls.clear()
        out = tmp_path / str(stop_at)
        with pytest.raises(KeyboardInterrupt):
            run_chute(QUICK_STEADY, [PositionSum(ctrl_c)], output=out, checkpoint_every=None, progress=False)
        stored = read_checkpoint(out / CHECKPOINT_NAME)
        assert stored["phase"] == "averaging" and "window_start_accumulators" in stored
        if stop_at > 60:
            calls.append(None)  # the rejection happened before the interrupt
        resumed_acc = PositionSum()
        resumed = run_chute(QUICK_STEADY, [resumed_acc], output=out, resume=True, progress=False)
        _same_run(result, resumed, acc, resumed_acc)
        assert resumed.drifts["rejected_windows"] == rejected


def test_a_drifting_window_that_ends_after_max_time_is_not_retried(unbroken, monkeypatch):
    _first_window_drifts(monkeypatch)
    # max_time inside the first window (3 time units long)
    params = dataclasses.replace(QUICK_STEADY, max_time=float(np.ceil(unbroken[0].steady_time)) + 1.0)
    acc = PositionSum()
    result = run_chute(params, [acc], progress=False)
    assert result.status == ChuteStatus.UNSTEADY and not result.is_steady
    assert "rejected_windows" not in result.drifts and result.averaging_window[1] > params.max_time


def test_arrested_run_stops_early_and_is_never_averaged():
    acc = PositionSum()
    params = ChuteParams(theta_deg=5.0, n_flow=60, box=(4.0, 4.0), contact=SOFT, max_time=100.0, n_threads=1)
    result = run_chute(params, [acc], progress=False)
    assert result.status == ChuteStatus.ARRESTED and not result.is_steady
    assert result.time[-1] < 50.0  # stopped as soon as the kinetic energy vanished
    assert result.kinetic_energy[-1] < params.arrest_kinetic_energy
    assert result.n_snapshots == 0 and acc.times == [] and result.averaging_window is None
    assert result.contacts_per_particle[-1] > 2.0  # a resting packing, not a gas


def test_accelerating_run_is_never_labelled_steady():
    acc = PositionSum()
    params = ChuteParams(theta_deg=40.0, n_flow=60, box=(4.0, 4.0), contact=SOFT, max_time=15.0,
                         steady_window=8.0, n_threads=1)
    result = run_chute(params, [acc], progress=False)
    assert result.status == ChuteStatus.ACCELERATING and not result.is_steady
    assert result.n_snapshots == 0 and acc.times == [] and result.steady_time is None
    assert result.drifts["kinetic_energy_drift"] > params.drift_tolerance
    assert result.time[-1] == pytest.approx(15.0, abs=0.01)


def test_flow_does_not_slip_on_the_rough_base():
    # Developed enough after 10 time units at 26° (above θ_stop ≈ 23° for h ≈ 7, Eq 2):
    # averaged over 10 more, the lowest layer moves much slower than the surface layer.
    params = ChuteParams(theta_deg=26.0, n_flow=200, box=(5.0, 5.0), contact=SOFT, n_threads=1)
    config = make_initial_configuration(params)
    system = DEMSystem(config.flow_positions, config.base_positions, box=params.box, gravity=params.gravity,
                       params=SOFT, n_threads=1)
    system.run(params.steps(10.0))
    layer = 25  # one layer of a 5 x 5 box
    bottom, surface = [], []
    for _ in range(10):  # average over t = 11..20
        system.run(params.steps(1.0))
        order = np.argsort(system.positions[:, 2])
        bottom.append(system.velocities[order[:layer], 0].mean())
        surface.append(system.velocities[order[-layer:], 0].mean())
    assert np.mean(surface) > 0.5
    assert abs(np.mean(bottom)) < 0.1 * np.mean(surface)


def test_particle_falling_through_a_sparse_base_is_reported():
    base = np.array([[0.5, 0.5, 0.0]])
    flow = np.array([[2.5, 2.5, 2.0], [2.5, 4.0, 3.5], [4.0, 2.5, 5.0]])
    params = ChuteParams(n_flow=3, box=(5.0, 5.0), contact=SOFT, max_time=20.0, n_threads=1)
    with pytest.raises(SimulationBlowUpError, match="fell through the base"):
        run_chute(params, initial={"base_positions": base, "flow_positions": flow}, progress=False)


def test_start_from_lammps_file_equals_start_from_arrays(tmp_path):
    params = ChuteParams(n_flow=40, box=(4.0, 4.0), contact=SOFT, max_time=2.0, insertion_velocity=0.2, n_threads=1)
    config = make_initial_configuration(params)
    path = write_data(tmp_path / "start.data", config.flow_positions, config.base_positions, params.box,
                      flow_velocities=config.flow_velocities)
    from_file = run_chute(params, initial=path, progress=False)
    from_arrays = run_chute(params, initial=config, progress=False)
    default = run_chute(params, progress=False)
    # exact: the LAMMPS file stores repr() of each float64 (read back bit for bit), then the
    # same operations run on the same numbers
    for other in (from_arrays, default):
        assert np.array_equal(from_file.final_positions, other.final_positions)
        assert np.array_equal(from_file.kinetic_energy, other.kinetic_energy)
    assert isinstance(InitialConfiguration.coerce(str(path)), InitialConfiguration)


def test_progress_bar_reports_time_and_steps_per_second(capsys):
    params = ChuteParams(n_flow=20, box=(4.0, 4.0), contact=SOFT, max_time=2.0, n_threads=1)
    run_chute(params, progress=True)
    err = capsys.readouterr().err
    assert "steps/s" in err and "t=2/2" in err


def test_cli_runs_and_writes_result_files(tmp_path, capsys):
    from solver.cli import main

    out = tmp_path / "run"
    code = main(["dem", "--theta-deg", "40", "--n-flow", "40", "--box", "4", "4", "--max-time", "2",
                 "--output", str(out), "--no-progress", "--threads", "1"])
    assert code == 1  # not steady
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "accelerating" and summary["n_snapshots"] == 0
    assert (out / "result.h5").exists() and (out / CHECKPOINT_NAME).exists()
    assert "status: accelerating" in capsys.readouterr().out
    assert main(["dem", "--theta-deg", "95", "--output", str(tmp_path / "bad"), "--no-progress"]) == 2
    assert "theta_deg must lie in (0, 90)" in capsys.readouterr().err
